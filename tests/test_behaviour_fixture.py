"""The demo flights' per-epoch estimates, stored before the restructure, stay the same (to float32
rounding): RDA and ARA, sensor and AHRS heading, streaming pair and whole model, through the offline runner
(the live tracker's code path), on both input kinds: one ImuSample per message and the replay's ImuBatches.
These are the scalar path's (``--model distance``): pinned here, since the
runtime's default became the displacement model (tests/test_displacement.py)."""

from __future__ import annotations

import json

import pytest
from _runtime_support import FLIGHTS, ROOT, need_flight, need_models

from runtime.core.batches import DEFAULT_BATCH
from runtime.edge.inference import load_models
from runtime.edge.runner import run_log_detailed

FIXTURE = ROOT / "tests" / "fixtures" / "estimates" / "demo_estimates.json"
RUNS = json.loads(FIXTURE.read_text())["runs"]
FLIGHT_OF = {"horizontal": "horizontal/path_04.mcap", "vertical": "vertical/path_09.mcap"}


@pytest.mark.parametrize("batched", [False, True], ids=["single", "batched"])
@pytest.mark.parametrize("key", sorted(RUNS))
def test_estimates_equal_the_stored_ones(key: str, batched: bool) -> None:
    trajectory, mode, heading, how = key.split("/")
    log = need_flight(FLIGHTS / FLIGHT_OF[trajectory])
    models = load_models(need_models(), trajectory, streaming=how == "streaming", model="distance")
    batches = DEFAULT_BATCH if batched else None
    got = run_log_detailed(log, models, mode, heading=heading, batches=batches).estimates
    want = RUNS[key]
    assert [e.epoch for e in got] == [w["epoch"] for w in want]
    for e, w in zip(got, want, strict=True):
        assert e.epoch_start_s == pytest.approx(w["start_s"], abs=1e-9)
        assert list(e.imus_used) == w["imus"] and e.status == w["status"]
        for name, value in (
            ("distance_m", e.delta_distance_m),
            ("height_m", e.delta_height_m),
            ("north_m", e.north_m),
            ("east_m", e.east_m),
            ("down_m", e.down_m),
        ):
            assert value == pytest.approx(w[name], abs=1e-4), (key, e.epoch, name)
        assert abs((e.heading_deg - w["heading_deg"] + 180) % 360 - 180) < 1e-3
