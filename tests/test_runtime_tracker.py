"""quadnet.runtime.edge.tracker: epoch closing on the sensors' clocks, silent and returning sensors, drops by
reason, clock wraps and 60 Hz input. The tracker never runs a model: here its closed epochs go through a plain
linear function of the window (so that RDA and ARA must agree) and the navigator; the real ONNX models are
exercised in test_runtime_runner and test_runtime_zenoh."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from quadnet.contract.messages_pb2 import ImuSample, Vector3
from quadnet.runtime.core.windows import WindowSpec, epoch_outputs
from quadnet.runtime.edge.codec import Decoder
from quadnet.runtime.edge.navigation.navigator import Estimate, Navigator
from quadnet.runtime.edge.settings import DEFAULTS, TrackerSettings
from quadnet.runtime.edge.tracker import ClosedEpoch, Tracker

SPEC = WindowSpec(sample_rate_hz=120.0, window_samples=120)


def mean_acc_x(x: np.ndarray) -> np.ndarray:
    """A linear 'model': the window's mean acc_x, in metres."""
    return x[:, 0, :].mean(axis=1).astype(np.float32)


class LinearPipeline:
    """A tracker whose closed epochs go through ``mean_acc_x`` and a navigator at once."""

    def __init__(self, settings: TrackerSettings) -> None:
        self.out: list = []
        self.navigator = Navigator(settings, SPEC)
        self.counters = self.navigator.counters
        self.tracker = Tracker(settings, SPEC, self.out, self.navigator.add_truth, self.counters)

    def _estimates(self) -> list[Estimate]:
        closed = [c for c in self.out if isinstance(c, ClosedEpoch)]
        self.out.clear()
        return [
            self.navigator.finish(
                c, 0.0 if c.x is None else float(epoch_outputs(mean_acc_x(c.x), [len(c.x)])[0]), 0.0
            )
            for c in closed
        ]

    def add_imu(self, *sample: object) -> list[Estimate]:
        self.tracker.add_imu(*sample)  # type: ignore[arg-type]
        return self._estimates()

    def flush(self) -> list[Estimate]:
        self.tracker.flush()
        return self._estimates()


def tracker(mode: str = "rda", **changes: object) -> LinearPipeline:
    return LinearPipeline(replace(DEFAULTS.tracker, mode=mode, **changes))  # type: ignore[arg-type]


def sample(imu_id: int, j: int, rate_hz: float = 120.0, wrap_at_us: int = 0) -> tuple:
    """Sample j of a synthetic IMU: acc_x = imu_id + j/1000, the rest constant, yaw turning slowly."""
    t_us = (round(j * 1e6 / rate_hz) + wrap_at_us) % (1 << 32)
    return (imu_id, t_us, 10_000 + j, imu_id + j / 1000.0, 0.0, 9.8, 0.1, 0.0, 0.0, 30.0 * imu_id - j / 120.0)


def feed(t: LinearPipeline, samples: list[tuple]) -> list[Estimate]:
    out: list[Estimate] = []
    for s in samples:
        out.extend(t.add_imu(*s))
    return out


def round_robin(ids: tuple[int, ...], n: int, **kw: object) -> list[tuple]:
    return [sample(i, j, **kw) for j in range(n) for i in ids]  # type: ignore[arg-type]


def test_an_epoch_closes_on_the_last_imu_reaching_the_window_end() -> None:
    t = tracker()
    assert feed(t, [sample(3, 0)]) == []
    assert feed(t, round_robin((1, 2), 130)) == []
    assert feed(t, [sample(3, j) for j in range(1, 119)]) == []  # IMU 3 at 0.9833 s, the grid ends at 0.99167
    closed = feed(t, [sample(3, 119)])
    assert [e.epoch for e in closed] == [0]
    e = closed[0]
    assert e.imus_used == (1, 2, 3) and not e.degraded and e.valid
    # The linear model: mean over IMUs and samples of acc_x = mean id + mean j / 1000.
    assert e.delta_distance_m == pytest.approx(2.0 + 59.5 / 1000.0, rel=1e-6)
    assert e.window_end_ns == 10_000 + 119  # the largest stamp among the window's samples


def test_rda_and_ara_agree_for_a_linear_model_and_arrival_order_does_not_matter() -> None:
    stream = round_robin((1, 2, 3), 600)
    rda = feed(tracker("rda"), stream)
    ara = feed(tracker("ara"), stream)
    # Bursts per IMU (a BLE link delivering in packets) instead of round robin: same epochs, same numbers.
    bursty = [
        sample(i, j) for start in range(0, 600, 40) for i in (3, 1, 2) for j in range(start, start + 40)
    ]
    shuffled = feed(tracker("rda"), bursty)
    assert [e.epoch for e in rda] == [0, 1, 2, 3, 4] == [e.epoch for e in ara]
    for a, b, c in zip(rda, ara, shuffled, strict=True):
        assert a.delta_distance_m == pytest.approx(b.delta_distance_m, abs=1e-6)
        assert (a.delta_distance_m, a.north_m, a.east_m, a.heading_deg) == (
            c.delta_distance_m,
            c.north_m,
            c.east_m,
            c.heading_deg,
        )


def test_a_silent_imu_is_dropped_after_the_timeout_and_comes_back() -> None:
    t = tracker(silence_timeout_s=0.5)
    stream = [s for s in round_robin((1, 2, 3), 1200) if not (s[0] == 3 and 300 <= (s[1] // 8333) < 780)]
    out = feed(t, stream)
    by_epoch = {e.epoch: e for e in out}
    assert sorted(by_epoch) == list(range(10))
    assert all(by_epoch[k].imus_used == (1, 2, 3) for k in (0, 1))
    for k in (2, 3, 4, 5):  # IMU 3 silent from 2.5 s to 6.5 s
        assert by_epoch[k].imus_used == (1, 2) and by_epoch[k].degraded
        assert "imu 3 silent" in by_epoch[k].status
    assert (
        by_epoch[6].imus_used == (1, 2) and "imu 3 gap" in by_epoch[6].status
    )  # back at 6.5 s: half a window
    assert all(by_epoch[k].imus_used == (1, 2, 3) and not by_epoch[k].degraded for k in (7, 8, 9))
    assert t.counters.imus_left_out == 5


def test_epoch_2_waits_for_the_silence_timeout_but_later_epochs_do_not() -> None:
    t = tracker(silence_timeout_s=0.5)
    feed(t, round_robin((1, 2, 3), 300))  # all three up to 2.49 s
    late = [sample(i, j) for j in range(300, 420) for i in (1, 2)]
    closes = [(s[1] / 1e6, [e.epoch for e in t.add_imu(*s)]) for s in late]
    closed_at = [ts for ts, ep in closes if 2 in ep]
    assert closed_at and closed_at[0] == pytest.approx(2.0 + 119 / 120 + 0.5, abs=1 / 120 + 1e-9)
    more = [sample(i, j) for j in range(420, 600) for i in (1, 2)]
    closes = [(s[1] / 1e6, [e.epoch for e in t.add_imu(*s)]) for s in more]
    assert next(ts for ts, ep in closes if 3 in ep) == pytest.approx(3.0 + 119 / 120, abs=1e-6)  # no wait


def test_all_imus_silent_gives_no_estimate_and_says_why() -> None:
    t = tracker()
    stream = [s for s in round_robin((1, 2), 1000) if not (390 <= s[1] // 8333 < 760)]  # silent 3.25-6.33 s
    out = feed(t, stream)
    invalid = [e for e in out if not e.valid]
    assert [e.epoch for e in invalid] == [3, 4, 5, 6]
    assert all("no IMU covered" in e.status and e.imus_used == () for e in invalid)
    assert [e.epoch for e in out if e.valid] == [0, 1, 2, 7]
    assert t.counters.epochs_without_imu == 4 and t.counters.estimates == 4


def test_drops_are_counted_by_reason() -> None:
    t = tracker()
    feed(t, round_robin((1, 2), 10))
    c = t.counters
    t.add_imu(*sample(1, 9))  # same sensor time again
    t.add_imu(*sample(1, 5))  # older than the last one
    t.add_imu(*sample(0, 11))
    t.add_imu(*sample(DEFAULTS.tracker.max_imus + 1, 11))
    assert (c.duplicate, c.out_of_order, c.unknown_imu_id) == (1, 1, 2)
    decoder = Decoder(t.tracker)

    def imu(**fields: object) -> bytes:
        base = {
            "drone_id": "drone1",
            "imu_id": 2,
            "sensor_time_us": 999_999,
            "acc": Vector3(),
            "gyr": Vector3(),
        }
        return ImuSample(**{**base, **fields}).SerializeToString()  # type: ignore[arg-type]

    decoder.imu_payload(2, b"\xff\xff\xff\xff not protobuf")
    decoder.imu_payload(
        2, ImuSample(drone_id="drone1", imu_id=2, gyr=Vector3()).SerializeToString()
    )  # no acc
    decoder.imu_payload(3, imu())  # another IMU than its key
    decoder.imu_payload(None, imu())  # imu/abc
    decoder.imu_payload(2, imu(drone_id="drone2"))  # another drone than its key
    assert c.malformed == 5
    decoder.imu_payload(2, imu(acc=Vector3(x=math.nan)))
    decoder.imu_payload(2, imu(euler_deg=Vector3(z=math.inf)))
    assert c.non_finite == 2
    decoder.imu_payload(2, imu(acc=Vector3(x=1e30)))
    decoder.imu_payload(2, imu(gyr=Vector3(z=-3000.0)))
    decoder.imu_payload(2, imu(timestamp_ns=1 << 63))
    assert c.out_of_range == 3
    decoder.imu_payload(2, imu() + b"\x0a" + bytes([127]) + b"x" * 2000)  # past the payload limit
    assert c.oversize == 1
    assert c.imu_samples == 20


def test_the_sensor_clock_wrap_is_unwrapped() -> None:
    wrap = (1 << 32) - 1_500_000  # the counter wraps 1.5 s into the flight
    out = feed(tracker(), round_robin((1, 2), 500, wrap_at_us=wrap))
    plain = feed(tracker(), round_robin((1, 2), 500))
    assert [e.epoch for e in out] == [0, 1, 2, 3]
    assert [e.delta_distance_m for e in out] == [e.delta_distance_m for e in plain]


def test_60hz_input_is_resampled_onto_the_models_120hz_grid() -> None:
    out = feed(tracker(), round_robin((1, 2), 250, rate_hz=60.0))
    assert [e.epoch for e in out] == [0, 1, 2, 3]
    # acc_x = id + j/1000 at 60 Hz; interpolated at the 120 Hz grid times g/120, j = g/2.
    expected = 1.5 + (np.arange(120) / 120 * 60).mean() / 1000.0
    assert out[0].delta_distance_m == pytest.approx(expected, rel=1e-6)


def test_flush_closes_what_the_stream_covered() -> None:
    t = tracker()
    stream = round_robin((1, 2), 361)  # up to 3.0 s: epochs 0, 1, 2
    stream = [s for s in stream if not (s[0] == 2 and s[1] > 2_600_000)]  # IMU 2 ends early
    out = feed(t, stream)
    assert [e.epoch for e in out] == [0, 1]
    rest = t.flush()
    assert [e.epoch for e in rest] == [2] and rest[0].imus_used == (1,)


def test_settings_are_validated() -> None:
    from quadnet.runtime.core.errors import QuadnetError

    with pytest.raises(QuadnetError, match="mode"):
        TrackerSettings(mode="avg")
    with pytest.raises(QuadnetError, match="drone id"):
        TrackerSettings(drone_id="a/b")
    with pytest.raises(QuadnetError, match="silence_timeout_s"):
        TrackerSettings(silence_timeout_s=math.nan)
