"""The demo flights' per-epoch estimates, stored before the restructure, through the offline runner (the live
tracker's code path): RDA and ARA, sensor and AHRS heading, streaming pair and whole model, on both input
kinds (one ImuSample per message and the replay's ImuBatches). These are the scalar path's (``--model
distance``): pinned here, since the runtime's default became the displacement model
(tests/test_displacement.py).

What the navigation filter (issue 18) changed, deliberately, and how each part is still held:

- the models' outputs (distance, height), the epochs, their IMUs: to float32 rounding, as before;
- the relative heading (the sensors' heading the model's frame turns with): the published heading minus the
  filter's angle is the stored heading minus one constant per run (the stored run's 5 s alignment offset);
- the stored positions were the 5 s alignment's; the filter's differ. "Today's rule", the evaluation's
  baseline (``quadnet.trainer.protocols.todays_rule``), recomputes them from this run's published outputs and
  the flight's truth: to 1e-4 m, so the baseline the protocol tables compare against is the runtime before;
- the stored status said "aligning" for the first 5 s; the filter says that in ``source`` instead.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from _runtime_support import FLIGHTS, ROOT, need_flight, need_models

from quadnet.runtime.core.batches import DEFAULT_BATCH
from quadnet.runtime.edge.inference import load_models
from quadnet.runtime.edge.runner import run_log_detailed
from quadnet.runtime.flightlog import read_flight

FIXTURE = ROOT / "tests" / "fixtures" / "estimates" / "demo_estimates.json"
RUNS = json.loads(FIXTURE.read_text())["runs"]
FLIGHT_OF = {"horizontal": "horizontal/path_04.mcap", "vertical": "vertical/path_09.mcap"}
ALIGNMENT_S = 5.0  # the stored runs' truth window


@pytest.mark.parametrize("batched", [False, True], ids=["single", "batched"])
@pytest.mark.parametrize("key", sorted(RUNS))
def test_estimates_equal_the_stored_ones(key: str, batched: bool) -> None:
    from quadnet.trainer.protocols import Truth, epochs_of, todays_rule

    trajectory, mode, heading, how = key.split("/")
    log = need_flight(FLIGHTS / FLIGHT_OF[trajectory])
    models = load_models(need_models(), trajectory, streaming=how == "streaming", model="distance")
    batches = DEFAULT_BATCH if batched else None
    got = run_log_detailed(log, models, mode, heading=heading, batches=batches).estimates
    want = RUNS[key]
    assert [e.epoch for e in got] == [w["epoch"] for w in want]
    for e, w in zip(got, want, strict=True):
        assert e.epoch_start_s == pytest.approx(w["start_s"], abs=1e-9)
        assert list(e.imus_used) == w["imus"] and e.status == w["status"].replace("aligning", "ok")
        assert e.delta_distance_m == pytest.approx(w["distance_m"], abs=1e-4), (key, e.epoch)
        assert e.delta_height_m == pytest.approx(w["height_m"], abs=1e-4), (key, e.epoch)
    after = [(e, w) for e, w in zip(got, want, strict=True) if e.epoch_start_s >= ALIGNMENT_S - 1e-9]
    offsets = np.array([(e.heading_deg - e.angle_deg - w["heading_deg"] + 180) % 360 - 180 for e, w in after])
    assert np.ptp(offsets) < 1e-3, key
    ep = epochs_of(got, models.spec.window_s)
    anchor = int(np.flatnonzero(ep.end_s <= ALIGNMENT_S + 1e-9)[-1])
    north, east, down = todays_rule(ep, Truth.of(read_flight(log)), anchor, vertical=False, vector=False)
    stored = np.array([[w["north_m"], w["east_m"], w["down_m"]] for w in want[anchor + 1 :]])
    np.testing.assert_allclose(np.stack([north, east, down], 1), stored, atol=1e-4, err_msg=key)
    assert {e.source for e in got[:4]} == {"gnss"} and got[-1].source == "dead_reckoning"
