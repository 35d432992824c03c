"""The runtime over real Zenoh on 127.0.0.1: replay process -> runtime process -> an independent subscriber,
faults, bad models, shutdown, recording. Real flights, real ONNX models; replays run at --max."""

from __future__ import annotations

import math
import shutil
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh
from _runtime_support import (
    EPOCH_TOL_M,
    HEADING_TOL_DEG,
    HORIZONTAL_04,
    POSITION_TOL_M,
    Proc,
    counters_of,
    manifest,
    need_flight,
    need_models,
)

from quadnet.contract.messages_pb2 import GroundTruth, ImuSample, PositionEstimate, Vector3
from quadnet.runtime.core.protocols import DATASET_GNSS_WINDOW_S
from quadnet.runtime.core.topics import imu_id_from_topic, key
from quadnet.runtime.edge.inference import load_models
from quadnet.runtime.edge.navigation.navigator import Estimate
from quadnet.runtime.edge.runner import run_log_detailed, settings_for_log
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.transport import encoding_of, free_port, open_session, plan_session
from quadnet.runtime.flightlog import iter_messages, message_counts, read_flight, read_flight_meta

DRONE = "drone1"


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class Positions:
    """The test's own Zenoh session: listens on a port, collects PositionEstimate messages."""

    def __init__(self, session: zenoh.Session, port: int, drone: str = DRONE) -> None:
        self.session = session
        self.port = port
        self.received: list[PositionEstimate] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key(drone, "position"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        msg = PositionEstimate()
        msg.ParseFromString(sample.payload.to_bytes())
        with self._lock:
            self.received.append(msg)

    def wait_count(self, n: int, timeout_s: float = 30.0, idle_s: float = 0.0) -> list[PositionEstimate]:
        deadline = time.monotonic() + timeout_s
        while len(self.received) < n and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(idle_s)  # anything beyond n would show up here
        with self._lock:
            return list(self.received)


@contextmanager
def positions_listener(drone: str = DRONE) -> Iterator[Positions]:
    port = free_port()
    with open_session(plan_session(ZenohSettings(listen=(endpoint(port),)))) as session:
        yield Positions(session, port, drone)


def offline(mode: str, flight: Path = HORIZONTAL_04) -> list[Estimate]:
    models = load_models(need_models(), "horizontal")
    settings = settings_for_log(read_flight_meta(flight), mode=mode)
    return run_log_detailed(flight, models, mode, settings=settings).estimates


def runtime_args(mode: str, listen: int | None, connect: int | None, *extra: str) -> list[str]:
    args = ["--models", str(need_models()), "--mode", mode, "--drone", DRONE]
    if listen:
        args += ["--listen", endpoint(listen)]
    if connect:
        args += ["--connect", endpoint(connect)]
    offset = read_flight_meta(HORIZONTAL_04)["imu_to_truth_offset_s"]
    return [*args, "--imu-to-truth-offset-s", str(offset), *extra]


@dataclass(frozen=True)
class Pipeline:
    received: list[PositionEstimate]
    runtime: Proc
    recording: Path | None


def run_pipeline(mode: str, tmp: Path, record: bool, intruder: bool, *replay_args: str) -> Pipeline:
    """replay process -> runtime process -> this process's subscriber, the whole flight at --max (the
    replay's default input, ImuBatch messages, unless ``replay_args`` say ``--single-samples``)."""
    flight = need_flight(HORIZONTAL_04)
    n_expected = len(offline(mode))
    runtime_port = free_port()
    recording = tmp / f"run-{mode}.mcap" if record else None
    with positions_listener() as positions:
        extra = ["--record", str(recording)] if recording else []
        rt = Proc(runtime_args(mode, runtime_port, positions.port, *extra))
        try:
            rt.wait_for("runtime: ready")
            others = []
            if intruder:  # another drone's replay at the same time must not reach this runtime
                others.append(
                    Proc(
                        [
                            "replay",
                            str(flight),
                            "--drone",
                            "intruder",
                            "--max",
                            "--wait-s",
                            "0",
                            "--connect",
                            endpoint(runtime_port),
                        ]
                    )
                )
            replay = Proc(["replay", str(flight), "--max", *replay_args, "--connect", endpoint(runtime_port)])
            assert replay.wait(60) == 0, replay.output()
            for other in others:  # nobody subscribes to the intruder's keys: it says so, exit 1
                assert other.wait(60) == 1, other.output()
                assert other.stderr[-1].endswith("nothing delivered"), other.output()
            received = positions.wait_count(n_expected, idle_s=0.3)
            rt.signal(signal.SIGINT)
            assert rt.wait(10) == 0, rt.output()
        finally:
            rt.kill()
    return Pipeline(received, rt, recording)


@pytest.fixture(scope="module")
def rda_run(tmp_path_factory: pytest.TempPathFactory) -> Pipeline:
    return run_pipeline("rda", tmp_path_factory.mktemp("rda"), record=True, intruder=True)


def check_against_offline(run: Pipeline, mode: str) -> None:
    """The runtime's default path (the displacement model; the scalar path's agreement with the trainer's
    evaluation is test_runtime_runner's) over Zenoh against the offline runner."""
    ref = offline(mode)
    got = run.received
    assert [m.epoch for m in got] == list(range(len(ref)))  # one estimate per epoch, in order
    assert (
        np.max(np.abs(np.array([m.delta_distance_m for m in got]) - [e.delta_distance_m for e in ref])) < 1e-4
    )
    # The positions too: the same tracker code, the same samples in the same order.
    for m, e in zip(got, ref, strict=True):
        assert (m.north_m, m.east_m, m.down_m) == pytest.approx(
            (e.north_m, e.east_m, e.down_m), abs=POSITION_TOL_M
        )
        assert m.model == e.model == "any-displacement" and m.HasField("delta_forward_m")
        assert (m.delta_forward_m, m.delta_left_m, m.position_sigma_m.x) == pytest.approx(
            (e.delta_forward_m, e.delta_left_m, e.position_sigma_m[0]), abs=POSITION_TOL_M
        )
        assert tuple(m.imus_used) == e.imus_used == (1, 2, 3, 4) and not m.degraded
        assert (
            m.mode == mode
            and m.drone_id == DRONE
            and m.window_end_ns > 0
            and m.published_ns >= m.window_end_ns
        )
    counters = counters_of(run.runtime)
    imu_messages = sum(n for t, n in message_counts(HORIZONTAL_04).items() if imu_id_from_topic(t))
    assert counters["imu_samples"] == imu_messages  # nothing lost, the intruder's samples never arrived
    assert all(counters[r] == 0 for r in ("malformed", "non_finite", "duplicate", "out_of_order"))


def test_replay_runtime_subscriber_rda(rda_run: Pipeline) -> None:
    check_against_offline(rda_run, "rda")


def test_replay_runtime_subscriber_ara_single_samples(tmp_path: Path) -> None:
    """The contract's other input kind, one ImuSample per message: the same estimates."""
    check_against_offline(run_pipeline("ara", tmp_path, False, False, "--single-samples"), "ara")


def as_estimate(msg: PositionEstimate) -> Estimate:
    """A received or recorded estimate as the navigator's dataclass, for comparisons."""
    return Estimate(
        drone_id=msg.drone_id,
        epoch=msg.epoch,
        epoch_start_s=msg.epoch_start_s,
        window_end_ns=msg.window_end_ns,
        north_m=msg.north_m,
        east_m=msg.east_m,
        down_m=msg.down_m,
        delta_distance_m=msg.delta_distance_m,
        delta_height_m=msg.delta_height_m,
        heading_deg=msg.heading_deg,
        mode=msg.mode,
        imus_used=tuple(msg.imus_used),
        degraded=msg.degraded,
        status=msg.status,
    )


def recorded_estimates(path: Path) -> list[Estimate]:
    return [as_estimate(m.message) for m in iter_messages(path, ["position"])]


def test_a_recorded_run_replayed_gives_the_same_estimates(rda_run: Pipeline, tmp_path: Path) -> None:
    assert rda_run.recording is not None
    recorded = read_flight(rda_run.recording)
    source = read_flight(HORIZONTAL_04)
    assert {k: len(v) for k, v in recorded.imus.items()} == {k: len(v) for k, v in source.imus.items()}
    # The fixes the replay published (a dataset log's: its first 5 s), which a replay of the recording
    # publishes all of (a recording's every fix): the runtime sees the same fixes again.
    assert recorded.truth is not None and source.truth is not None
    t0 = min(int(source.truth.log_time_ns[0]), *(int(i.log_time_ns[0]) for i in source.imus.values()))
    first_5_s = (source.truth.log_time_ns - t0) / 1e9 < DATASET_GNSS_WINDOW_S
    assert len(recorded.truth) == int(first_5_s.sum()) == 50
    first = recorded_estimates(rda_run.recording)
    assert [e.epoch for e in first] == [m.epoch for m in rda_run.received]
    again = tmp_path / "again.mcap"
    demo = Proc(
        [
            "--models",
            str(need_models()),
            "--mode",
            "rda",
            "--drone",
            DRONE,
            "--replay",
            str(rda_run.recording),
            "--max",
            "--record",
            str(again),
        ]
    )
    assert demo.wait(60) == 0, demo.output()
    second = recorded_estimates(again)
    assert len(second) == len(first)
    for a, b in zip(first, second, strict=True):
        assert a.epoch == b.epoch and a.imus_used == b.imus_used
        assert a.delta_distance_m == pytest.approx(b.delta_distance_m, abs=EPOCH_TOL_M)
        assert (a.north_m, a.east_m, a.down_m) == pytest.approx(
            (b.north_m, b.east_m, b.down_m), abs=POSITION_TOL_M
        )
        assert a.heading_deg == pytest.approx(b.heading_deg, abs=HEADING_TOL_DEG)


def publish_with_faults(session: zenoh.Session, cut_imu: int, cut_s: tuple[float, float]) -> dict[str, int]:
    """The flight published by this test: IMU ``cut_imu`` silent during ``cut_s``, and bad payloads."""
    pubs: dict[str, zenoh.Publisher] = {}

    def put(topic: str, payload: bytes, message_type: type = ImuSample) -> None:
        if topic not in pubs:
            pubs[topic] = session.declare_publisher(
                key(DRONE, topic),
                encoding=encoding_of(message_type),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        pubs[topic].put(payload)

    injected = {"malformed": 0, "non_finite": 0, "unknown_imu_id": 0, "duplicate": 0, "out_of_order": 0}
    previous: dict[str, bytes] = {}
    second_ago: bytes | None = None
    for m in iter_messages(HORIZONTAL_04):
        t_s = m.log_time_ns / 1e9
        if m.topic == "truth":
            put("truth", m.message.SerializeToString(), GroundTruth)
            continue
        if imu_id_from_topic(m.topic) == cut_imu and cut_s[0] <= t_s < cut_s[1]:
            continue
        m.message.drone_id = DRONE
        payload = m.message.SerializeToString()
        put(m.topic, payload)
        if m.topic == "imu/1" and abs(t_s - 4.0) < 1e-3:
            second_ago = payload
        if m.topic == "imu/1" and abs(t_s - 5.0) < 1e-3:
            assert second_ago is not None
            put("imu/2", b"\xff\xff\xff\xff\xff\xff")  # not protobuf
            put("imu/x", payload)  # no IMU id in the key
            put("imu/2", payload)  # the payload says IMU 1
            nan = ImuSample.FromString(payload)
            nan.acc.CopyFrom(Vector3(x=math.nan, y=0.0, z=9.8))
            nan.sensor_time_us += 1
            put("imu/1", nan.SerializeToString())
            unknown = ImuSample.FromString(payload)
            unknown.imu_id = 9
            put("imu/9", unknown.SerializeToString())
            put("imu/1", payload)  # the same sample again
            put("imu/1", second_ago)  # a sample from a second ago
            injected.update(malformed=3, non_finite=1, unknown_imu_id=1, duplicate=1, out_of_order=1)
        previous[m.topic] = payload
    for p in pubs.values():
        p.undeclare()
    return injected


def test_a_sensor_cut_off_and_restored_and_bad_payloads() -> None:
    need_flight(HORIZONTAL_04)
    n_expected = len(offline("rda"))
    with positions_listener() as positions:
        rt = Proc(runtime_args("rda", None, positions.port))
        try:
            rt.wait_for("runtime: ready")
            deadline = time.monotonic() + 10
            probe = positions.session.declare_publisher(key(DRONE, "imu/1"))
            while not probe.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            probe.undeclare()
            injected = publish_with_faults(positions.session, cut_imu=3, cut_s=(10.0, 20.0))
            received = positions.wait_count(n_expected, idle_s=0.3)
            rt.signal(signal.SIGTERM)
            assert rt.wait(10) == 0, rt.output()
        finally:
            rt.kill()
    by_epoch = {m.epoch: m for m in received}
    assert sorted(by_epoch) == list(range(n_expected))
    for k in range(10, 20):
        assert tuple(by_epoch[k].imus_used) == (1, 2, 4) and by_epoch[k].degraded, by_epoch[k]
        assert "imu 3" in by_epoch[k].status
    for k in [*range(0, 10), *range(21, n_expected)]:
        assert tuple(by_epoch[k].imus_used) == (1, 2, 3, 4) and not by_epoch[k].degraded, by_epoch[k]
    counters = counters_of(rt)
    assert {r: counters[r] for r in injected} == injected, counters


def bad_models(kind: str, tmp: Path) -> Path:
    if kind == "missing":
        return tmp / "no-such-models"
    dst = tmp / "models"
    shutil.copytree(need_models(), dst)
    data = manifest(dst)
    entry = next(e for e in data["models"] if e["trajectory"] == "horizontal" and e["task"] == "distance")
    if kind == "sha256":
        path = dst / entry["file"]
        path.write_bytes(path.read_bytes()[:-1] + bytes([path.read_bytes()[-1] ^ 1]))
    else:
        entry["input"]["shape"] = ["N", 6, entry["window"] // 2]
        (dst / "manifest.json").write_text(__import__("json").dumps(data))
    return dst


@pytest.mark.parametrize("kind", ["missing", "sha256", "shape"])
def test_a_bad_models_directory_fails_before_any_subscription(kind: str, tmp_path: Path) -> None:
    port = free_port()
    with open_session(plan_session(ZenohSettings(listen=(endpoint(port),)))) as session:
        publisher = session.declare_publisher(key(DRONE, "imu/1"))
        matched: list[bool] = []
        listener = publisher.declare_matching_listener(lambda status: matched.append(status.matching))
        rt = Proc(["--models", str(bad_models(kind, tmp_path)), "--connect", endpoint(port)])
        rc = rt.wait(20)
        time.sleep(0.2)
        listener.undeclare()
        assert rc == 2
        assert not matched and not publisher.matching_status.matching  # the runtime never subscribed
    errors = [line for line in rt.stderr if line.strip()]
    assert len(errors) == 1 and errors[0].startswith("runtime: error: "), errors
    assert "Traceback" not in "\n".join(rt.output())


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_clean_shutdown_within_2_s_with_a_complete_recording(sig: int, tmp_path: Path) -> None:
    need_flight(HORIZONTAL_04)
    recording = tmp_path / "shutdown.mcap"
    runtime_port = free_port()
    with positions_listener() as positions:
        rt = Proc(runtime_args("rda", runtime_port, positions.port, "--record", str(recording)))
        replay = None
        try:
            rt.wait_for("runtime: ready")
            replay = Proc(["replay", str(HORIZONTAL_04), "--speed", "4", "--connect", endpoint(runtime_port)])
            positions.wait_count(3, timeout_s=20)
            t0 = time.monotonic()
            rt.signal(sig)
            rc = rt.wait(10)
            elapsed = time.monotonic() - t0
            received = positions.wait_count(0, idle_s=0.2)
        finally:
            rt.kill()
            if replay is not None:
                replay.signal(signal.SIGTERM)
                assert replay.wait(10) == 143, replay.output()  # the replay, too, stops cleanly: unfinished
                replay.kill()
    assert rc == 0, (rc, elapsed, rt.output())  # a hang fails the wait; the time is the benchmark's
    assert any(f"stopped by {signal.Signals(sig).name}" in line for line in rt.stderr)
    log = read_flight(recording)  # complete: CRCs and footer check out
    counters = counters_of(rt)
    assert sum(len(v) for v in log.imus.values()) == counters["imu_samples"] > 0
    estimates = recorded_estimates(recording)
    assert len(estimates) == counters["estimates"] == len(received) >= 3
    assert not list(tmp_path.glob("*.partial"))
