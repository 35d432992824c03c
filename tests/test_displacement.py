"""The displacement path: its labels and frame, the navigation filter that rotates them back, the shipped
model's manifest entry, and the runtime on it (offline and through its entry point over loopback Zenoh),
beside the scalar path that ``--model distance`` keeps."""

from __future__ import annotations

import json
import math
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from _runtime_support import FLIGHTS, HORIZONTAL_04, Proc, need_flight, need_models

from quadnet.contract.messages_pb2 import PositionEstimate
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.labels import DISPLACEMENT, DISPLACEMENT_FRAME, displacement_labels, truth_deltas
from quadnet.runtime.core.manifest import DISPLACEMENT_COLUMNS, read_manifest
from quadnet.runtime.core.timebase import truth_times_s
from quadnet.runtime.core.windows import DEFAULT_WINDOW
from quadnet.runtime.edge.codec import to_message
from quadnet.runtime.edge.inference import load_models
from quadnet.runtime.edge.navigation.displacement import vector_motion
from quadnet.runtime.edge.navigation.distance import distance_motion
from quadnet.runtime.edge.navigation.state import NavigationFilter
from quadnet.runtime.edge.runner import run_log_detailed, settings_for_log, summarize
from quadnet.runtime.edge.settings import DEFAULTS, NavigationSettings
from quadnet.runtime.flightlog import read_flight

VERTICAL_09 = FLIGHTS / "vertical" / "path_09.mcap"
VERTICAL_21 = FLIGHTS / "vertical" / "path_21.mcap"  # IMU 1 only


def need_displacement_models() -> Path:
    models = need_models()
    names = {e.name for e in read_manifest(models)}
    assert "any-displacement" in names, f"the shipped manifest has no displacement model ({names})"
    return models


@pytest.mark.parametrize("path", [HORIZONTAL_04, VERTICAL_21], ids=["H4", "V21"])
def test_the_labels_rotate_back_to_the_truth_displacements(path: Path) -> None:
    """forward - i left = D exp(-i (psi + c)): rotated back by the frame's own psi + c, the labels are the
    truth's north/east displacements, and the up axis is the height change."""
    log = read_flight(need_flight(path))
    starts = np.arange(0.0, 30.0, 1.0)
    labels = displacement_labels(log, starts)
    north, east, height = truth_deltas(log, starts, log.imu_to_truth_offset_s, DEFAULT_WINDOW.window_s)
    ok = np.isfinite(labels.forward_m)
    assert ok.sum() >= 25
    np.testing.assert_allclose(labels.ned()[ok], (north + 1j * east)[ok], atol=1e-9)
    np.testing.assert_allclose(labels.up_m[ok], height[ok], atol=1e-12)
    # "forward" is the nose: the planar norm is the distance label, and most of it lies on the forward axis
    # of a flight flown nose- or tail-first.
    np.testing.assert_allclose(np.hypot(labels.forward_m, labels.left_m)[ok], np.hypot(north, east)[ok])


def _perfect_run(log, vector: bool, fixes_s: float = 5.0) -> float:
    """Dead-reckon a flight with its own perfect labels (vectors, or their norms along the heading) through
    the navigation filter, the truth of the first ``fixes_s`` seconds fed as the tracker feeds it (on the IMU
    clock, exact fixes); returns the final planar error, m."""
    nav = NavigationFilter(replace(DEFAULTS.tracker.navigation, scale_prior_sigma=0.0))
    offset = log.imu_to_truth_offset_s
    truth, t_truth = log.truth, truth_times_s(log)
    fixes = [
        (float(t), float(n), float(e), float(d))
        for t, n, e, d in zip(t_truth + offset, truth.north_m, truth.east_m, truth.down_m, strict=True)
        if t - offset < fixes_s
    ]
    labels = displacement_labels(log, np.arange(int(t_truth[-1]), dtype=float))
    ok = np.isfinite(labels.forward_m)
    first, last = int(np.flatnonzero(ok)[0]), int(np.flatnonzero(ok)[-1])
    assert first <= 1 and ok[first : last + 1].all()  # epoch 0 may start before the truth (the offset)
    for k in range(first, last + 1):
        for fix in [f for f in fixes if f[0] <= k + 1.0]:
            nav.add_fix(*fix, 0.01, 0.01)
            fixes.remove(fix)
        f, left, up, psi = labels.forward_m[k], labels.left_m[k], labels.up_m[k], labels.heading_deg[k]
        if vector:
            motion = vector_motion(float(k), k + 1.0, f, left, up, (0.01, 0.01, 0.01), psi, 1.0)
        else:
            motion = distance_motion(float(k), k + 1.0, math.hypot(f, left), up, psi, NavigationSettings())
        snap = nav.step(motion, 0.0)
    end = last + 1.0 - offset  # the last epoch's end on the truth clock
    want_n, want_e = np.interp(end, t_truth, truth.north_m), np.interp(end, t_truth, truth.east_m)
    return math.hypot(snap.north_m - want_n, snap.east_m - want_e)


def test_perfect_vectors_end_on_the_truth_where_perfect_distances_cannot() -> None:
    """The design's floor (the study's section 1): perfect vectors in the label frame, rotated back by the
    runtime's navigation filter calibrated on the first 5 s of fixes, end on the truth; perfect scalar
    distances laid along the same heading do not (the nose is not the course)."""
    log = read_flight(need_flight(HORIZONTAL_04))
    vector = _perfect_run(log, vector=True)
    scalar = _perfect_run(log, vector=False)
    assert vector < 0.1  # measured 0.06 m (the last fix, moved to its epoch's end along a straight line)
    assert scalar > 10.0  # measured 15.7 m (12.7% of the 124 m flown)


def test_the_default_path_is_displacement_and_model_distance_keeps_the_scalar_one() -> None:
    models = need_displacement_models()
    h = load_models(models, "horizontal")
    assert h.vector and h.names == ("any-displacement",) and h.has_height and not h.up_offset
    v = load_models(models, "vertical")
    assert v.vector and set(v.names) == {"any-displacement", "vertical-height"} and v.up_offset
    assert load_models(models, None).names == ("any-displacement",)  # no trajectory needed
    s = load_models(models, "horizontal", model="distance")
    assert not s.vector and s.names == ("horizontal-distance",)
    with pytest.raises(QuadnetError, match="--trajectory"):
        load_models(models, None, model="distance")
    x = np.zeros((3, 6, h.spec.window_samples), np.float32)
    out = h.models[DISPLACEMENT](x)
    assert out.shape == (3, len(DISPLACEMENT_COLUMNS)) and np.all(np.isfinite(out))


def test_the_manifest_entry_says_its_frame_and_columns_and_a_wrong_one_is_refused(tmp_path: Path) -> None:
    models = tmp_path / "models"
    shutil.copytree(need_displacement_models(), models)
    blob = json.loads((models / "manifest.json").read_text())
    entry = next(e for e in blob["models"] if e["name"] == "any-displacement")
    assert entry["frame"] == DISPLACEMENT_FRAME and entry["trajectory"] == "any"
    assert entry["output"]["columns"] == list(DISPLACEMENT_COLUMNS) and entry["output"]["shape"] == ["N", 6]
    assert len(entry["sha256"]) == 64 and entry["streaming"]["prefix"]["file"].endswith("_prefix.onnx")
    entry["frame"] = "forward, left, up in the truth's compass frame"
    (models / "manifest.json").write_text(json.dumps(blob))
    with pytest.raises(QuadnetError, match="not the runtime's label frame"):
        read_manifest(models)
    entry["frame"] = DISPLACEMENT_FRAME
    entry["output"]["columns"] = list(reversed(DISPLACEMENT_COLUMNS))
    (models / "manifest.json").write_text(json.dumps(blob))
    with pytest.raises(QuadnetError, match="output columns"):
        read_manifest(models)


@pytest.fixture(scope="module")
def vertical_run():
    """V9 through the offline runner on the default path (streaming) and with the whole graphs."""
    models = need_displacement_models()
    log = need_flight(VERTICAL_09)
    stream = run_log_detailed(log, load_models(models, "vertical"), "rda")
    whole = run_log_detailed(log, load_models(models, "vertical", streaming=False), "rda")
    return log, stream, whole


def test_the_estimates_carry_the_vector_its_sigma_and_the_model_names(vertical_run) -> None:
    log, result, _ = vertical_run
    valid = [e for e in result.estimates if e.valid]
    assert len(valid) >= 25
    last = valid[-1]
    msg = PositionEstimate.FromString(to_message(last, 1).SerializeToString())
    assert msg.HasField("delta_forward_m") and msg.model == "any-displacement,vertical-height"
    assert msg.delta_forward_m == pytest.approx(last.delta_forward_m)
    assert msg.delta_distance_m == pytest.approx(math.hypot(last.delta_forward_m, last.delta_left_m))
    # The up axis comes from the height model; the position moves by it plus the filter's up-rate bias.
    assert msg.delta_up_m == pytest.approx(last.delta_up_m) and msg.delta_height_m != msg.delta_up_m
    assert min(msg.delta_sigma_m.x, msg.delta_sigma_m.y, msg.delta_sigma_m.z) > 0
    # The filter's fields: dead reckoning since the fixes of the first 5 s (a dataset replay's default).
    assert msg.source == "dead_reckoning" and msg.gnss_age_s > 20 and msg.gnss_rejected == 0
    assert 0.5 < msg.scale < 2 and -180 < msg.angle_deg <= 180 and msg.reset_counter == 0
    assert msg.position_cov_ne_m2 == pytest.approx(last.position_cov_ne_m2[1])
    assert msg.heading_deg == pytest.approx((last.heading_deg - msg.angle_deg + msg.angle_deg) % 360)
    # The position's uncertainty grows once the fixes stop.
    aligned = [e for e in valid if e.epoch_start_s >= 5.0]
    planar = [math.hypot(e.position_sigma_m[0], e.position_sigma_m[1]) for e in aligned]
    assert planar[-1] > planar[0] > 0 and aligned[-1].position_sigma_m[2] > aligned[0].position_sigma_m[2]
    s = summarize(log, result)
    assert s.within_1sigma is not None and all(0.0 <= w <= 1.0 for w in s.within_1sigma)
    assert s.final_sigma_m is not None and s.final_error_sigmas is not None


def test_the_streaming_pair_and_the_whole_graph_agree(vertical_run) -> None:
    _, stream, whole = vertical_run
    assert stream.counters.streamed_epochs > 0 and whole.counters.streamed_epochs == 0
    for a, b in zip(stream.estimates, whole.estimates, strict=True):
        assert a.north_m == pytest.approx(b.north_m, abs=1e-4)
        assert a.delta_sigma_m == pytest.approx(b.delta_sigma_m, abs=1e-4)


def test_the_scalar_path_carries_no_vector_but_the_filters_fields() -> None:
    log = need_flight(HORIZONTAL_04)
    result = run_log_detailed(log, need_displacement_models(), "rda", model="distance")
    msg = to_message(result.estimates[-1], 1)
    assert not msg.HasField("delta_forward_m") and msg.model == "horizontal-distance"
    assert summarize(log, result).within_1sigma is None
    assert msg.source == "dead_reckoning" and msg.HasField("scale") and msg.position_sigma_m.x > 0


def _summary(lines: list[str]) -> dict[str, float]:
    text = "\n".join(lines)
    final = re.search(r"final position error +([\d.]+) m +\(([\d.]+)% of ([\d.]+) m flown\)", text)
    down = re.search(r"final down error +(-?[\d.]+) m", text)
    assert final and down, text
    out = {"final_m": float(final.group(1)), "pct": float(final.group(2)), "down_m": float(down.group(1))}
    sigma = re.search(r"epochs within 1 sigma +forward (\d+)%, left (\d+)%, up (\d+)%", text)
    if sigma:
        out["within"] = [float(v) / 100 for v in sigma.groups()]
    return out


@pytest.mark.parametrize("model", [None, "distance"], ids=["default", "distance"])
def test_the_runtime_prints_the_paths_summary(model: str | None) -> None:
    """`runtime --replay` (replay and runtime over loopback Zenoh): the default prints the displacement
    path's summary with its calibration line; `--model distance` the scalar path's, as the offline runner
    computes them."""
    models, log = need_displacement_models(), need_flight(HORIZONTAL_04)
    args = ["--models", str(models), "--mode", "rda", "--replay", str(log), "--max"]
    proc = Proc([*args, "--model", model] if model else args)
    assert proc.wait(60) == 0, proc.output()
    got = _summary(proc.stdout)
    offline = summarize(log, run_log_detailed(log, models, "rda", model=model))
    assert got["final_m"] == pytest.approx(offline.final_error_m, abs=6e-3)
    assert got["pct"] == pytest.approx(offline.final_error_pct, abs=0.06)
    if model is None:
        assert got["within"] == pytest.approx(list(offline.within_1sigma), abs=0.006)
        assert any("+-" in line for line in proc.stdout if line.startswith("epoch"))
    else:
        assert "within" not in got


def test_settings_for_the_navigation_filter_come_with_the_tracker_settings() -> None:
    with pytest.raises(QuadnetError, match="scale_min"):
        NavigationSettings(scale_min=1.2)
    assert settings_for_log({}).navigation == NavigationSettings()
