"""quadnet.runtime.edge.runner: a flight log through the tracker offline equals the trainer's offline
evaluation, and the summary's labels are the trainer's."""

from __future__ import annotations

import numpy as np
import pytest
from _runtime_support import FLIGHTS, HORIZONTAL_04, need_flight, need_models

from quadnet.runtime.core.topics import TRUTH_TOPIC, imu_id_from_topic
from quadnet.runtime.edge.inference import load_models
from quadnet.runtime.edge.runner import OfflinePipeline, run_log_detailed, settings_for_log, summarize
from quadnet.runtime.edge.tracker import LookAhead
from quadnet.runtime.flightlog import iter_messages, read_flight, read_flight_meta


@pytest.mark.parametrize("mode", ["rda", "ara"])
def test_run_log_equals_the_trainers_offline_evaluation(mode: str) -> None:
    evaluate = pytest.importorskip("quadnet.trainer.evaluate")
    log = need_flight(HORIZONTAL_04)
    models = load_models(need_models(), "horizontal", model="distance")  # the trainer's scalar evaluation
    estimates = run_log_detailed(log, models, mode).estimates
    starts, pred = evaluate.predict_epochs(read_flight(log), models.models["distance"].session, mode)
    assert [e.epoch_start_s for e in estimates] == list(starts)
    assert np.max(np.abs(np.array([e.delta_distance_m for e in estimates]) - pred)) < 1e-4
    assert all(e.valid and e.imus_used == (1, 2, 3, 4) for e in estimates)


@pytest.mark.parametrize("mode", ["rda", "ara"])
@pytest.mark.parametrize("trajectory, flight", [("horizontal", 4), ("vertical", 9)])
def test_the_streaming_pairs_give_the_whole_models_estimates(trajectory: str, flight: int, mode: str) -> None:
    """With the manifest's streaming pairs every epoch of a real flight is finished by the close graphs
    (most of the inference ran one sample ahead), and the estimates are the whole models'."""
    log = need_flight(FLIGHTS / trajectory / f"path_{flight:02d}.mcap")
    streamed_models = load_models(need_models(), trajectory)
    if not streamed_models.streaming:
        pytest.skip("the models directory has no streaming pairs")
    streamed = run_log_detailed(log, streamed_models, mode)
    whole = run_log_detailed(log, load_models(need_models(), trajectory, streaming=False), mode)
    assert streamed.counters.streamed_epochs == streamed.counters.epochs == len(whole.estimates)
    assert whole.counters.streamed_epochs == 0
    for a, b in zip(streamed.estimates, whole.estimates, strict=True):
        assert abs(a.delta_distance_m - b.delta_distance_m) < 1e-5
        assert abs(a.delta_height_m - b.delta_height_m) < 1e-5


def test_vertical_flight_has_height_and_down() -> None:
    log = need_flight(FLIGHTS / "vertical" / "path_09.mcap")
    result = run_log_detailed(log, need_models(), "rda", heading="ahrs")
    summary = summarize(log, result)
    assert summary.height_rmse_m is not None and np.isfinite(summary.height_rmse_m)
    downs = np.array([e.down_m for e in result.estimates])
    heights = np.array([e.delta_height_m for e in result.estimates])
    assert np.allclose(
        np.diff(downs)[5:], -heights[1:][5:]
    )  # after the alignment reset: down -= height change


def test_summary_distance_rmse_uses_the_trainers_labels() -> None:
    labels = pytest.importorskip("quadnet.runtime.core.labels")
    log = need_flight(HORIZONTAL_04)
    result = run_log_detailed(log, need_models(), "rda")
    summary = summarize(log, result)
    lab = labels.epoch_labels(read_flight(log))
    pred = {round(e.epoch_start_s, 6): e.delta_distance_m for e in result.estimates}
    p = np.array([pred[round(s, 6)] for s in lab.start_s])
    rmse = float(np.sqrt(np.mean((p - lab.distance_m) ** 2)))
    assert summary.labelled_epochs == len(lab)
    assert summary.distance_rmse_m == pytest.approx(rmse, abs=1e-9)
    assert 0 < summary.final_error_pct < 100 and summary.distance_flown_m > 50
    assert summary.dropped == {k: 0 for k in summary.dropped}


def test_windows_built_ahead_or_at_the_close_give_the_same_estimates() -> None:
    """Look-ahead off (what a worker that is behind does): every window, heading and model call at the
    close; on: prefixes, heading sums and (without streaming) whole models. Bit for bit the same."""
    log = need_flight(FLIGHTS / "vertical" / "path_09.mcap")
    models = load_models(need_models(), "vertical", streaming=False)
    settings = settings_for_log(read_flight_meta(log), mode="rda")

    def run(ahead: bool) -> list:
        return run_log_detailed(log, models, "rda", settings=settings, look_ahead=LookAhead(ahead)).estimates

    ahead, at_close = run(True), run(False)
    assert len(ahead) == len(at_close) == 31
    for a, b in zip(ahead, at_close, strict=True):
        assert (a.delta_distance_m, a.delta_height_m) == (b.delta_distance_m, b.delta_height_m)
        # The heading from sums: the same to float rounding (summed in another order).
        assert (a.heading_deg, a.north_m, a.east_m, a.down_m) == pytest.approx(
            (b.heading_deg, b.north_m, b.east_m, b.down_m), abs=1e-9
        )


def test_an_imu_that_stops_after_its_prefix_falls_back_to_the_whole_models() -> None:
    """IMU 3 goes silent just after its window prefix was built (and comes back 1.5 s later): those
    epochs cannot use the prefix graphs' states (they were run on four IMUs' prefixes); the whole models
    run on the three IMUs left, and every estimate is the one the tracker gives without any look-ahead."""
    log = need_flight(HORIZONTAL_04)
    models = load_models(need_models(), "horizontal")
    if not models.streaming:
        pytest.skip("the models directory has no streaming pairs")
    settings = settings_for_log(read_flight_meta(log), mode="rda")
    messages = list(iter_messages(log))
    first_us = min(m.message.sensor_time_us for m in messages if imu_id_from_topic(m.topic))

    def kept(m) -> bool:  # IMU 3 silent from just past epoch 10's second-to-last grid time to 12.5 s
        t_s = (m.message.sensor_time_us - first_us) / 1e6
        return not (imu_id_from_topic(m.topic) == 3 and 10.9847 <= t_s < 12.5)

    def run(ahead: bool) -> tuple[list, OfflinePipeline]:
        pipeline = OfflinePipeline(settings, models, LookAhead(ahead))
        for m in messages:
            if m.topic == TRUTH_TOPIC:
                pipeline.decoder.truth_message(m.message)
            elif kept(m):
                pipeline.decoder.imu_message(imu_id_from_topic(m.topic), m.message, stamp_ns=m.log_time_ns)
            pipeline.drain()
        pipeline.flush()
        return pipeline.estimates, pipeline

    (ahead, pipeline), (at_close, _) = run(True), run(False)
    assert [e.imus_used for e in ahead] == [e.imus_used for e in at_close]
    assert ahead[10].imus_used == (1, 2, 4) and ahead[9].imus_used == ahead[13].imus_used == (1, 2, 3, 4)
    assert 0 < pipeline.counters.streamed_epochs < len(ahead) - 1  # epoch 10 (at least) fell back
    for a, b in zip(ahead, at_close, strict=True):
        assert a.delta_distance_m == pytest.approx(b.delta_distance_m, abs=1e-5)
        assert (a.north_m, a.east_m) == pytest.approx((b.north_m, b.east_m), abs=1e-4)
