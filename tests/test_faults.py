"""The fault campaign, in-process: flight 4 through the runtime's own pipeline (decoder, tracker, the shipped
models, navigator), fed payload bytes as a live subscriber gets them, with one fault injected at flight time
10 s. Each case first broke the runtime (crash, blackout, corrupted positions, stalls); each now gives the
documented behaviour and counter, and the estimates of the clean flight wherever the fault allows.

The faults that need the network, memory or processes (floods, the status of silent drones, user input,
Zenoh configs) are in test_faults_live.py.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from _runtime_support import HORIZONTAL_04, need_flight, need_models

from quadnet.contract.messages_pb2 import GroundTruth, ImuSample
from quadnet.runtime.core.timebase import truth_sensor_time_us
from quadnet.runtime.core.topics import TRUTH_TOPIC, imu_id_from_topic
from quadnet.runtime.edge.inference import ModelSet, load_models
from quadnet.runtime.edge.navigation.navigator import Estimate
from quadnet.runtime.edge.runner import OfflinePipeline, settings_for_log
from quadnet.runtime.flightlog import iter_messages, read_flight_meta

DRONE = "drone1"
FAULT_S = 10.0


@dataclass(frozen=True)
class Message:
    topic: str
    t_s: float  # flight time (log time) in seconds
    payload: bytes


# (topic, t_s, payload) -> what to feed instead: a list of (topic, payload); None: the message as it is.
Fault = Callable[[str, float, bytes], list[tuple[str, bytes]] | None]


@pytest.fixture(scope="module")
def flight() -> list[Message]:
    """Flight 4 as a replay publishes it: drone id set, truth on the sensor clock."""
    path = need_flight(HORIZONTAL_04)
    offset_s = float(read_flight_meta(path)["imu_to_truth_offset_s"])
    out = []
    for m in iter_messages(path):
        if m.topic == TRUTH_TOPIC:
            msg = GroundTruth.FromString(m.message.SerializeToString())
            msg.sensor_time_us = truth_sensor_time_us(m.log_time_ns, offset_s)
            msg.timestamp_ns = m.log_time_ns + 1
        else:
            msg = ImuSample.FromString(m.message.SerializeToString())
            msg.drone_id = DRONE
            msg.timestamp_ns = m.log_time_ns + 1
        out.append(Message(m.topic, m.log_time_ns / 1e9, msg.SerializeToString()))
    return out


@pytest.fixture(scope="module")
def models() -> ModelSet:
    return load_models(need_models(), "horizontal")


@dataclass
class Run:
    estimates: list[Estimate]
    pipeline: OfflinePipeline

    @property
    def counters(self):
        return self.pipeline.counters

    @property
    def valid(self) -> list[Estimate]:
        return [e for e in self.estimates if e.valid]


def run(flight: list[Message], models: ModelSet, fault: Fault | None = None) -> Run:
    settings = settings_for_log(read_flight_meta(HORIZONTAL_04), drone_id=DRONE, mode="rda")
    pipe = OfflinePipeline(settings, models)
    decoder = pipe.decoder
    for m in flight:
        feed = fault(m.topic, m.t_s, m.payload) if fault is not None else None
        for topic, payload in [(m.topic, m.payload)] if feed is None else feed:
            if topic == TRUTH_TOPIC:
                decoder.truth_payload(payload)
            else:
                decoder.imu_payload(imu_id_from_topic(topic), payload)
            pipe.drain()
    pipe.flush()
    return Run(pipe.estimates, pipe)


@pytest.fixture(scope="module")
def clean(flight: list[Message], models: ModelSet) -> Run:
    return run(flight, models)


def once_at(topic: str, change: Callable[[bytes], list[tuple[str, bytes]]]) -> Fault:
    """A fault on the first message of ``topic`` at or after FAULT_S."""
    done: list[bool] = []

    def fault(t: str, t_s: float, payload: bytes) -> list[tuple[str, bytes]] | None:
        if t == topic and t_s >= FAULT_S and not done:
            done.append(True)
            return change(payload)
        return None

    return fault


def imu_with(payload: bytes, **changes: object) -> bytes:
    msg = ImuSample.FromString(payload)
    for name, value in changes.items():
        if name.startswith("acc_"):
            setattr(msg.acc, name[4:], value)
        else:
            setattr(msg, name, value)
    return msg.SerializeToString()


def same_estimates(a: Run, b: Run, tol_m: float = 1e-9) -> None:
    assert [e.epoch for e in a.estimates] == [e.epoch for e in b.estimates]
    for x, y in zip(a.estimates, b.estimates, strict=True):
        assert (x.valid, x.imus_used) == (y.valid, y.imus_used), (x, y)
        assert (x.north_m, x.east_m, x.down_m) == pytest.approx((y.north_m, y.east_m, y.down_m), abs=tol_m)


def close_estimates(a: Run, b: Run) -> None:
    """One sample fewer: the windows interpolate across it, the estimates move by millimetres."""
    assert [(e.epoch, e.valid, e.imus_used) for e in a.estimates] == [
        (e.epoch, e.valid, e.imus_used) for e in b.estimates
    ]
    for x, y in zip(a.valid, b.valid, strict=True):
        assert abs(x.delta_distance_m - y.delta_distance_m) < 0.05
        assert math.hypot(x.north_m - y.north_m, x.east_m - y.east_m) < 0.1


def final_error_m(r: Run, clean: Run) -> float:
    """Distance between the run's final position and the clean run's (the truth is the same)."""
    a, b = r.valid[-1], clean.valid[-1]
    return math.hypot(a.north_m - b.north_m, a.east_m - b.east_m)


def test_the_clean_flight(clean: Run) -> None:
    assert len(clean.valid) == 40 and all(e.imus_used == (1, 2, 3, 4) for e in clean.valid)
    assert sum(clean.counters.dropped().values()) == 0


def test_bug1_a_timestamp_past_2_63_is_dropped_not_a_crash(flight, models, clean) -> None:
    r = run(flight, models, once_at("imu/2", lambda p: [("imu/2", imu_with(p, timestamp_ns=(1 << 64) - 1))]))
    assert r.counters.out_of_range == 1
    close_estimates(r, clean)


@pytest.mark.parametrize("value", [1e30, 1e300, -1e12])
def test_bug2_an_absurd_acceleration_never_reaches_a_window(flight, models, clean, value: float) -> None:
    r = run(flight, models, once_at("imu/1", lambda p: [("imu/1", imu_with(p, acc_x=value))]))
    assert r.counters.out_of_range == 1
    close_estimates(r, clean)
    assert all(e.status == c.status for e, c in zip(r.valid, clean.valid, strict=True))


@pytest.mark.parametrize("jump_s", [20.0, 1000.0, -5.0])
def test_bug3_one_sample_with_a_jumped_clock_is_a_stray(flight, models, clean, jump_s: float) -> None:
    def jumped(p: bytes) -> list[tuple[str, bytes]]:
        t = ImuSample.FromString(p).sensor_time_us
        return [("imu/3", imu_with(p, sensor_time_us=int(t + jump_s * 1e6) % (1 << 32)))]

    r = run(flight, models, once_at("imu/3", jumped))
    assert r.counters.clock_jump == 1 and r.counters.clock_rebased == 0
    close_estimates(r, clean)


def shifted_clock(imu: str, shift_s: float, from_s: float = 0.0) -> Fault:
    """IMU ``imu``'s clock ``shift_s`` off from flight time ``from_s`` on (a sensor whose clock runs ahead,
    lags, or restarted)."""

    def fault(t: str, t_s: float, payload: bytes) -> list[tuple[str, bytes]] | None:
        if t != imu or t_s < from_s:
            return None
        raw = ImuSample.FromString(payload).sensor_time_us
        return [(t, imu_with(payload, sensor_time_us=int(raw + shift_s * 1e6) % (1 << 32)))]

    return fault


def test_bug6_an_imu_ahead_by_half_a_second_neither_evicts_the_others_nor_is_averaged_in(
    flight, models, clean
) -> None:
    r = run(flight, models, shifted_clock("imu/3", 0.5))
    assert len(r.valid) == 40
    assert not any("imu 4" in e.status or "imu 1" in e.status or "imu 2" in e.status for e in r.valid)
    left_out = [e for e in r.valid if 3 not in e.imus_used]
    assert len(left_out) >= 35 and all("imu 3 left out" in e.status or "imu 3" in e.status for e in left_out)
    assert final_error_m(r, clean) < 5.0  # three good IMUs: close to the clean four (31.8 m off before)


def test_bug6_an_imu_ahead_by_seconds_is_rebased_onto_the_others(flight, models, clean) -> None:
    r = run(flight, models, shifted_clock("imu/3", 3.0))
    assert r.counters.clock_rebased == 1
    assert len(r.valid) == 40 and sum(3 in e.imus_used for e in r.valid) >= 35
    assert final_error_m(r, clean) < 2.0


def test_bug6_a_lagging_imu_costs_the_timeout_once(flight, models) -> None:
    """IMU 2 lags 0.8 s from the start: once left out it is not waited for again (before: every epoch
    waited 0.5 s). The closes are counted in samples of the other IMUs after each epoch's end."""
    settings = settings_for_log(read_flight_meta(HORIZONTAL_04), drone_id=DRONE, mode="rda")
    pipe = OfflinePipeline(settings, models)
    fault = shifted_clock("imu/2", -0.8)
    closed_at: list[float] = []
    for m in flight:
        feed = fault(m.topic, m.t_s, m.payload) or [(m.topic, m.payload)]
        for topic, payload in feed:
            if topic == TRUTH_TOPIC:
                pipe.decoder.truth_payload(payload)
            else:
                pipe.decoder.imu_payload(imu_id_from_topic(topic), payload)
            before = len(pipe.estimates)
            pipe.drain()
            closed_at += [m.t_s] * (len(pipe.estimates) - before)
    late = [t - (k + 1) for k, t in enumerate(closed_at[:39])]  # seconds past each epoch's end
    assert max(late[1:]) < 0.1 and late[0] < 0.6  # the timeout once, at the first epoch
    assert sum(2 not in e.imus_used for e in pipe.estimates if e.valid) >= 38


def test_bug6_a_rebooted_sensor_is_resynchronised(flight, models, clean) -> None:
    """IMU 4's clock restarts at 0 at 10 s: it is re-based onto the others' clock and back in the epochs
    after (before: left out for good, every epoch waiting the timeout, the last one never closed)."""

    def reboot(t: str, t_s: float, payload: bytes) -> list[tuple[str, bytes]] | None:
        if t != "imu/4" or t_s < FAULT_S:
            return None
        return [(t, imu_with(payload, sensor_time_us=round((t_s - FAULT_S) * 1e6) + 1000))]

    r = run(flight, models, reboot)
    assert r.counters.clock_rebased == 1
    assert len(r.valid) == 40 and [e.epoch for e in r.estimates] == list(range(40))
    assert all(4 in e.imus_used for e in r.valid[12:])
    assert final_error_m(r, clean) < 2.0


def test_bug7_a_stray_sample_of_an_unconfigured_imu_degrades_nothing(flight, models, clean) -> None:
    r = run(flight, models, once_at("imu/1", lambda p: [("imu/1", p), ("imu/7", imu_with(p, imu_id=7))]))
    assert r.counters.unknown_imu_id == 1
    assert not any(e.degraded for e in r.valid)
    same_estimates(r, clean)


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", "malformed"),  # empty: proto3 would read it as a fix at the origin
        (ImuSample(drone_id=DRONE, imu_id=1, timestamp_ns=5).SerializeToString(), "malformed"),  # foreign
        (GroundTruth(timestamp_ns=5, north_m=1e300).SerializeToString(), "out_of_range"),
        (GroundTruth(timestamp_ns=5, east_m=math.nan).SerializeToString(), "non_finite"),
    ],
)
def test_bug8_a_bad_fix_is_not_a_fix(flight, models, clean, payload: bytes, reason: str) -> None:
    def bad_during_alignment(t: str, t_s: float, p: bytes) -> list[tuple[str, bytes]] | None:
        return [(t, p), (TRUTH_TOPIC, payload)] if t == TRUTH_TOPIC and abs(t_s - 2.0) < 1e-6 else None

    r = run(flight, models, bad_during_alignment)
    assert getattr(r.counters, reason) == 1
    same_estimates(r, clean)


def test_bug8_a_fix_that_arrives_2_s_late_is_placed_at_its_own_time(flight, models, clean) -> None:
    """Every fix reaches the runtime 2 s late (a slow GNSS link): each carries its time on the sensor clock,
    so it lands where it belongs (before the filter: 2 s late, without a word), moved to the epoch it is
    fused at by the model's displacement since its time: after the first two epochs every epoch fuses fixes
    2 s old ("gnss"), none is stale or rejected, and the track stays within its covariance of the clean
    run's."""
    late: list[tuple[float, bytes]] = []

    def delay(t: str, t_s: float, payload: bytes) -> list[tuple[str, bytes]] | None:
        due = [(TRUTH_TOPIC, p) for when, p in late if when <= t_s]
        late[:] = [(when, p) for when, p in late if when > t_s]
        if t == TRUTH_TOPIC:
            late.append((t_s + 2.0, payload))
            return due
        return [*due, (t, payload)] if due else None

    r = run(flight, models, delay)
    assert r.counters.truth_samples + len(late) == clean.counters.truth_samples  # the last 2 s never came
    assert [e.source for e in r.estimates[:2]] == ["initializing"] * 2
    assert {e.source for e in r.estimates[2:]} == {"gnss"} and {e.source for e in clean.estimates} == {"gnss"}
    assert r.estimates[-1].gnss_age_s == pytest.approx(2.0, abs=0.1) and clean.estimates[-1].gnss_age_s < 0.1
    assert r.counters.gnss_stale == r.counters.gnss_rejected == 0 and r.estimates[-1].reset_counter == 1
    for x, y in zip(r.estimates[6:], clean.estimates[6:], strict=True):
        off = math.hypot(x.north_m - y.north_m, x.east_m - y.east_m)
        assert off < 2.0 * math.hypot(x.position_sigma_m[0], x.position_sigma_m[1])  # measured <= 1.1


def test_bug11_a_misaligned_imu_is_left_out_flagged(flight, models, clean) -> None:
    r = run(flight, models, shifted_clock("imu/3", 0.3))
    flagged = [e for e in r.valid if "imu 3 left out" in e.status]
    assert len(flagged) >= 30 and all(3 not in e.imus_used and e.degraded for e in flagged)
    assert r.counters.imus_disagreeing == len(flagged)


def test_bug11_an_aliased_imu_is_left_out_flagged(flight, models, clean) -> None:
    """IMU 2 point-decimated to 60 Hz among 120 Hz ones (vibration aliases): left out by its rate."""
    kept: dict[str, int] = {}

    def decimate(t: str, t_s: float, payload: bytes) -> list[tuple[str, bytes]] | None:
        if t != "imu/2":
            return None
        kept[t] = kept.get(t, 0) + 1
        return None if kept[t] % 2 else []

    r = run(flight, models, decimate)
    flagged = [e for e in r.valid if "imu 2 left out: rate" in e.status]
    assert len(flagged) >= 38
    diff = [a.delta_distance_m - b.delta_distance_m for a, b in zip(r.valid, clean.valid, strict=True)]
    rmse_with = float(np.sqrt(np.mean(np.square(diff))))
    assert rmse_with < 0.2  # the three good IMUs' distances, close to the four's


# ------------------------------------------------------------------ the second campaign: recordings


def recording_taps(path):
    from quadnet.runtime.edge.recorder import Recorder
    from quadnet.runtime.edge.taps import Taps

    return Taps(Recorder(path, {"source": "test"}, {"mode": "rda"}), None, 1.0)


def test_c2_bug1_a_recording_takes_clocks_that_cross_zero(tmp_path) -> None:
    """Campaign 2, bug 1: imu/1 at sensor time 5 us then imu/2 at 2^32-1 (1 us before it, across the wrap),
    and a fix at 2^32-1: the recorder's own clock put them before zero, which an MCAP time cannot hold
    (before: `argument out of range`, the worker and the run dead). Now every message is recorded, its
    own fields as they came, its publish time clamped at 0."""
    from mcap.reader import make_reader

    from quadnet.runtime.flightlog import iter_messages as read

    out = tmp_path / "zero.mcap"
    taps = recording_taps(out)
    sample = dict(drone_id=DRONE, acc={"z": 9.8}, gyr={})
    taps.input("imu/1", ImuSample(imu_id=1, sensor_time_us=5, **sample))
    taps.input("imu/2", ImuSample(imu_id=2, sensor_time_us=(1 << 32) - 1, **sample))
    taps.input("truth", GroundTruth(timestamp_ns=1, sensor_time_us=(1 << 32) - 1))
    taps.input("imu/2", ImuSample(imu_id=2, sensor_time_us=(1 << 32) - 2_000_000_000, **sample))
    taps.close()
    got = {m.topic: m for m in read(out)}
    assert [m.topic for m in read(out)] == ["imu/1", "imu/2", "truth", "imu/2"]
    assert got["truth"].message.sensor_time_us == (1 << 32) - 1
    with out.open("rb") as f:
        reader = make_reader(f)
        publish_ns = [m.publish_time for _, c, m in reader.iter_messages() if not c.topic.startswith("fox")]
    assert publish_ns == [5000, 0, 0, 0]


def test_c2_bug1_a_flight_with_a_negative_truth_offset_is_recorded_whole(tmp_path) -> None:
    """The issue's reproduction: `runtime --models models --replay path_16.mcap --record x.mcap --max
    --quiet` (IMU-to-truth offset -0.2 s: the first fixes before the IMUs' clock zero) died after 4
    messages; now the whole flight is recorded and summarised, as without --record. With --gnss-window all
    every fix of the log is replayed (a dataset log's default is its first 5 s), so every one is recorded."""
    import quadnet.runtime.cli
    from quadnet.runtime.flightlog import message_counts

    log = need_flight(HORIZONTAL_04.parents[0] / "path_16.mcap")
    assert float(read_flight_meta(log)["imu_to_truth_offset_s"]) < 0
    out = tmp_path / "x.mcap"
    args = ["--models", str(need_models()), "--replay", str(log), "--record", str(out), "--max", "--quiet"]
    assert quadnet.runtime.cli.main([*args, "--gnss-window", "all"]) == 0
    counts = message_counts(out)
    source = message_counts(log)
    assert counts["truth"] == source["truth"] and counts["position"] == 32
    assert all(counts[f"imu/{k}"] == source[f"imu/{k}"] for k in range(1, 5))


# ------------------------------------------------------------- the second campaign: degraded, flagged


def every_sample(topic: str, **changes: object) -> Fault:
    def fault(t: str, t_s: float, payload: bytes) -> list[tuple[str, bytes]] | None:
        return [(t, imu_with(payload, **changes))] if t == topic else None

    return fault


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"drone_id": "not-its-key"}, "malformed"),  # the drone id is not its key's
        ({"quat": {"w": 0.0, "x": 0.0, "y": 0.0, "z": 0.0}, "euler_deg": None}, "out_of_range"),  # zero quat
    ],
)
def test_c2_an_imu_whose_every_sample_is_dropped_is_flagged_in_every_epoch(
    flight, models, clean, changes: dict, reason: str
) -> None:
    """Campaign 2, degraded: IMU 4's samples all dropped at the boundary while the epochs said "ok" on the
    other three (it looked merely absent). Now each epoch is degraded and says so, and it is counted."""
    fault = every_sample("imu/4", **{k: v for k, v in changes.items() if v is not None})
    if "euler_deg" in changes:  # a zero quaternion and no Euler: the orientation is the quaternion's

        def fault(t: str, t_s: float, payload: bytes) -> list[tuple[str, bytes]] | None:
            if t != "imu/4":
                return None
            msg = ImuSample.FromString(payload)
            msg.ClearField("euler_deg")
            msg.quat.w = msg.quat.x = msg.quat.y = msg.quat.z = 0.0
            return [(t, msg.SerializeToString())]

    r = run(flight, models, fault)
    assert getattr(r.counters, reason) == sum(m.topic == "imu/4" for m in flight)
    assert len(r.valid) == 40 and all(e.imus_used == (1, 2, 3) for e in r.valid)
    assert all(e.degraded and "imu 4 dropped: every sample invalid" in e.status for e in r.valid)
    assert r.counters.imus_left_out == 40


def test_c2_bug3_fixes_before_the_first_imu_sample_are_bounded(models) -> None:
    """Campaign 2, bug 3: truth fixes before the first IMU sample were kept without bound (1.8 M valid
    fixes in 20 s: RSS 130 -> 657 MB). Now the latest 256 are held, the rest counted; and fixes faster than
    any GNSS (closer than 10 ms on the IMU clock) are dropped, counted, afterwards too."""
    settings = settings_for_log(read_flight_meta(HORIZONTAL_04), drone_id=DRONE, mode="rda")
    pipe = OfflinePipeline(settings, models)
    for j in range(100_000):
        fix = GroundTruth(timestamp_ns=1, north_m=1.0, sensor_time_us=(j * 10_000) % (1 << 32))
        assert pipe.decoder.truth_message(fix)
    assert len(pipe.tracker._pending_truth) == 256
    c = pipe.counters
    assert (c.truth_samples, c.truth_excess) == (256, 100_000 - 256)
    used = sum(
        pipe.decoder.truth_message(GroundTruth(timestamp_ns=1, sensor_time_us=1_000_000_000 + j * 1000))
        for j in range(1000)  # 1 ms apart: no GNSS's
    )
    assert used == 100 and c.truth_samples == 256 and len(pipe.tracker._pending_truth) == 256


# ------------------------------------------------------------------ the second campaign: fleets


@pytest.fixture
def sessions():
    """Two real Zenoh sessions on 127.0.0.1: the runtime's, and a monitor's connected to it."""
    from quadnet.runtime.edge.settings import ZenohSettings
    from quadnet.runtime.edge.transport import free_port, open_session, plan_session

    port = free_port()
    with open_session(plan_session(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))) as rt:
        plan = plan_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), listen_when_alone=False))
        with open_session(plan) as monitor:
            yield rt, monitor


def fleet_of(session, models, **kwargs):
    from quadnet.runtime.edge.fleet import ANY_DRONE, Fleet

    settings = settings_for_log(read_flight_meta(HORIZONTAL_04), drone_id=DRONE, mode="rda")
    return Fleet(session, models, settings, ANY_DRONE, **kwargs)


def feed_drone(fleet, drone: str, flight: list[Message], until_s: float) -> int:
    """Flight 4's messages up to ``until_s`` on ``drone``'s keys, routed as the worker routes them; returns
    how many were refused (no slot)."""
    from quadnet.runtime.edge.fleet import Kind

    refused = 0
    for m in flight:
        if m.t_s > until_s:
            break
        kind, d, imu_id = fleet.route(f"quadnet/{drone}/{m.topic}")
        if d is None:
            refused += 1
            continue
        payload = m.payload
        if kind is Kind.IMU:
            d.decoder.imu_payload(imu_id, imu_with(payload, drone_id=drone))
        elif kind is Kind.TRUTH:
            d.decoder.truth_payload(payload)
    return refused


def test_c2_bug4_a_drone_is_never_evicted_with_an_epoch_under_way(sessions, flight, models) -> None:
    """Campaign 2, bug 4: `--drone-idle-s 0.001` on a 20-drone fleet killed the worker (`KeyError: 't00'`):
    the tick evicted a drone whose epoch was in the fleet's outbox, then the models' results had no drone.
    Now a drone with an epoch under way is evicted at a later tick, and its estimate is published."""
    import time

    from quadnet.runtime.edge.settings import ServiceSettings
    from quadnet.runtime.edge.transport import Inbound
    from quadnet.runtime.edge.worker import Worker

    rt, _ = sessions
    fleet = fleet_of(rt, models, drone_idle_s=0.001)
    inbound = Inbound(rt, "quadnet/*/**", "quadnet/_runtime/_runtime/wake", 64)
    worker = Worker(inbound, fleet, None, None, True, ServiceSettings(drone_idle_s=0.001))
    feed_drone(fleet, "t00", flight, until_s=1.2)  # epoch 0 closed: in the outbox, not yet through models
    assert any(item.drone_id == "t00" for item in fleet.outbox)
    time.sleep(0.01)
    worker._tick()  # the main thread's tick, between two samples of the batch
    assert "t00" in fleet.drones
    worker._models_and_emit()
    assert [e.epoch for e in worker.estimates if e.valid] == [0]
    worker._tick()
    assert "t00" not in fleet.drones and fleet.fleet_counters.drones_evicted == 1
    inbound.close()


def test_c2_squatters_cannot_lock_a_real_drone_out(sessions, flight, models) -> None:
    """Campaign 2, degraded: 128 ids sending one sample each (and again, to stay fresh) held every slot for
    as long as they kept sending, and the refused drone got no word. Now a refused id that keeps sending
    takes the slot of a drone that never closed an epoch (after its grace), is told why meanwhile (a
    DroneStatus, rate-limited), and once it estimates keeps its slot against any squatter."""
    import time

    from quadnet.contract.messages_pb2 import DroneStatus

    rt, monitor = sessions
    told: list[DroneStatus] = []
    sub = monitor.declare_subscriber(
        "quadnet/real/status", lambda s: told.append(DroneStatus.FromString(s.payload.to_bytes()))
    )
    time.sleep(0.3)  # the subscription known to the runtime's session
    fleet = fleet_of(rt, models, max_drones=128, admission_grace_s=0.5)
    one = flight[0]
    for j in range(128):
        assert feed_drone(fleet, f"squat{j}", [one], until_s=1.0) == 0
    assert feed_drone(fleet, "real", flight[:20], until_s=1.0) == 20  # refused: every slot young
    time.sleep(0.6)  # the squatters' grace is over
    for j in range(128):  # and they keep sending
        feed_drone(fleet, f"squat{j}", [one], until_s=1.0)
    refused = feed_drone(fleet, "real", flight, until_s=3.0)
    assert refused == fleet.admission_messages - 1 - 20  # the one that asks the 32nd time is in
    assert "real" in fleet.drones and fleet.fleet_counters.squatters_replaced == 1
    assert fleet.drones["real"].counters.epochs >= 1
    # The evicted squatter comes back and keeps asking: it may take another squatter's slot, never the
    # real drone's, which has estimated.
    for _ in range(3 * fleet.admission_messages):
        for j in range(128):
            feed_drone(fleet, f"squat{j}", [one], until_s=1.0)
        time.sleep(0.001)
    assert "real" in fleet.drones and len(fleet.drones) == 128
    deadline = time.monotonic() + 5
    while not told and time.monotonic() < deadline:
        time.sleep(0.02)
    sub.undeclare()
    assert told and "refused: this runtime serves 128 drones" in told[0].status
    assert len(told) <= 2  # rate-limited: at most one a second per id


@pytest.mark.parametrize("ppm", [3000.0, -3000.0])
def test_c2_an_imu_whose_clock_drifts_is_flagged(flight, models, clean, ppm: float) -> None:
    """Campaign 2, degraded: IMU 3's clock 3000 ppm fast (or slow) against the others was averaged in, "ok",
    until its windows had slid far enough for the agreement check. Now, once 10 s of its arrival stamps
    show it, every epoch says so (degraded, counted); the clean flights never are (57 of 57 offline)."""

    def drift(t: str, t_s: float, payload: bytes) -> list[tuple[str, bytes]] | None:
        if t != "imu/3":
            return None
        raw = ImuSample.FromString(payload).sensor_time_us
        return [(t, imu_with(payload, sensor_time_us=int(raw + t_s * ppm) % (1 << 32)))]

    r = run(flight, models, drift)
    flagged = [e for e in r.valid if "imu 3 clock drifts" in e.status]
    assert len(flagged) >= 25 and all(e.degraded for e in flagged)
    said = [float(e.status.split("imu 3 clock drifts ")[1].split(" ppm")[0]) for e in flagged]
    assert all(abs(x - ppm) < 0.05 * abs(ppm) for x in said), said  # the drift it has
    assert r.counters.imus_drifting == len(flagged) and clean.counters.imus_drifting == 0
    assert final_error_m(r, clean) < 3.0


def test_c2_repeated_diagnostics_are_rate_limited() -> None:
    """The one helper for repeated lines (quadnet.runtime.core.ratelimit): a burst, then a steady rate per
    key, and the next line let through says how many were left out; as a logging filter too."""
    import io
    import logging

    from quadnet.runtime.core.ratelimit import RateLimit, route_logger

    now = [0.0]
    limit = RateLimit(per_s=1.0, burst=3, clock=lambda: now[0])
    assert [limit.allow("a") for _ in range(10)] == [True] * 3 + [False] * 7
    assert limit.allow("b")  # another key, its own bucket
    now[0] = 1.0
    assert limit.allow("a") and limit.take_suppressed("a") == 7 and not limit.allow("a")
    out = io.StringIO()
    handler = route_logger("quadnet.test.flood", out, "runtime: test", RateLimit(per_s=0.5, burst=2))
    try:
        for j in range(1000):
            logging.getLogger("quadnet.test.flood.child").error("bad frame %d", j)
    finally:
        logging.getLogger("quadnet.test.flood").removeHandler(handler)
    lines = out.getvalue().splitlines()
    assert lines == ["runtime: test: bad frame 0", "runtime: test: bad frame 1"]
