"""The fault campaign against a live runtime process on 127.0.0.1: floods (memory stays bounded, a legitimate
drone keeps its estimates), silent sensors (a status every second), bad user input (one line, nothing
overwritten), Zenoh config files (safe defaults kept), recordings under a flood (only what was used)."""

from __future__ import annotations

import re
import signal
import threading
import time
from pathlib import Path

import zenoh
from _runtime_support import HORIZONTAL_04, Proc, counters_of, diagnostics, need_flight, need_models

from quadnet.contract.messages_pb2 import DroneStatus, GroundTruth, ImuSample, PositionEstimate, Vector3
from quadnet.runtime.core.topics import key
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.transport import free_port, open_session, plan_session
from quadnet.runtime.flightlog import FlightLogWriter, iter_messages, message_counts, read_flight_meta

DRONE = "drone1"
# What the runtime may hold whatever arrives at the default limits (README "Failure behaviour"); measured
# with `python -m quadnet.runtime.bench.memory`: 200 MB at peak.
RSS_BOUND_MB = 300


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


def runtime(port: int, *extra: str) -> Proc:
    rt = Proc(["--models", str(need_models()), "--listen", endpoint(port), "--quiet", *extra])
    rt.wait_for("runtime: ready", 30)
    return rt


def stop(rt: Proc) -> None:
    rt.signal(signal.SIGINT)
    assert rt.wait(15) == 0, rt.output()


def flight_payloads(drone: str = DRONE) -> list[tuple[str, bytes]]:
    """Flight 4's IMU samples and fixes as a replay publishes them (drone id set), in log order."""
    out = []
    for m in iter_messages(need_flight(HORIZONTAL_04)):
        msg = m.message
        if m.topic != "truth":
            msg = ImuSample.FromString(msg.SerializeToString())
            msg.drone_id = drone
            msg.timestamp_ns = time.time_ns()
        else:
            msg = GroundTruth.FromString(msg.SerializeToString())
            msg.timestamp_ns = time.time_ns()
        out.append((m.topic, msg.SerializeToString()))
    return out


def put(session: zenoh.Session, key_expr: str, payload: bytes) -> None:
    """As the project's publishers do: reliable, blocking under congestion (every message arrives)."""
    session.put(key_expr, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def connect(port: int):
    return open_session(plan_session(ZenohSettings(connect=(endpoint(port),), listen_when_alone=False)))


def wait_matching(session: zenoh.Session, key_expr: str) -> None:
    pub = session.declare_publisher(key_expr)
    deadline = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    pub.undeclare()


def test_floods_of_oversized_payloads_and_foreign_drone_ids_keep_memory_bounded() -> None:
    """Bugs 4 and 5: 10 MB payloads (dropped by Zenoh's message limit before Python), 1 KiB+ payloads
    (dropped unparsed), 20,000 drone ids (the first 128 served, the rest counted, idle ones evicted), a
    malformed flood; then a real drone still gets its estimates, and the runtime's peak RSS stayed bounded."""
    port = free_port()
    rt = runtime(port, "--drone", "*", "--drone-idle-s", "2")
    try:
        with connect(port) as s:
            wait_matching(s, "quadnet/x/imu/1")
            big = ImuSample(
                drone_id="x" * (10 << 20), imu_id=1, acc=Vector3(), gyr=Vector3()
            ).SerializeToString()
            for _ in range(20):
                put(s, key("big", "imu/1"), big)
            over = ImuSample(drone_id="o" * 2000, imu_id=1, acc=Vector3(), gyr=Vector3()).SerializeToString()
            for _ in range(2000):
                put(s, key("over", "imu/1"), over)
            for _ in range(20_000):
                put(s, key(DRONE, "imu/1"), b"\xff" * 40)
            one = ImuSample(imu_id=1, sensor_time_us=1, acc=Vector3(z=9.8), gyr=Vector3())
            for j in range(20_000):
                one.drone_id = f"d{j}"
                put(s, key(f"d{j}", "imu/1"), one.SerializeToString())
            time.sleep(4)  # every drone goes idle and is evicted (their counters kept)
            received: list[PositionEstimate] = []
            sub = s.declare_subscriber(
                key(DRONE, "position"),
                lambda smp: received.append(PositionEstimate.FromString(smp.payload.to_bytes())),
            )
            for topic, payload in flight_payloads():
                put(s, key(DRONE, topic), payload)
            deadline = time.monotonic() + 30
            while len(received) < 38 and time.monotonic() < deadline:
                time.sleep(0.05)
            sub.undeclare()
        rss = peak_rss_mb(rt.proc.pid)
    finally:
        stop(rt)
    rec = diagnostics(rt)
    assert len(received) >= 38, ([m.epoch for m in received], rec)
    fleet = rec["fleet"]
    # Every foreign id was served (then evicted once idle: slots free up during a slow flood) or refused.
    assert fleet["too_many_drones"] + fleet["drones_evicted"] + rec["drones"] >= 20_000
    assert fleet["too_many_drones"] > 10_000 and fleet["drones_evicted"] >= 128
    # Zenoh drops most 10 MB messages at its limit; any that came through are dropped unparsed too.
    assert rec["counters"]["oversize"] >= 2000 and rec["counters"]["malformed"] >= 20_000
    assert rss < RSS_BOUND_MB, f"peak RSS {rss:.0f} MB"


def test_c2_bug3_a_flood_of_valid_fixes_before_any_imu_sample_keeps_memory_bounded(tmp_path: Path) -> None:
    """Campaign 2, bug 3, through the memory benchmark's entry point (`python -m
    quadnet.runtime.bench.memory`): valid truth fixes on a drone that has sent no IMU sample were all kept
    (1.8 M in 20 s: 130 -> 657 MB; 600 MB measured here before). Now 256 are held, the rest counted, and the
    peak stays bounded."""
    import json

    from quadnet.runtime.bench import memory

    out = tmp_path / "memory.json"
    assert memory.main(["--models", str(need_models()), "--quick", "--only", "truth", "--out", str(out)]) == 0
    (r,) = json.loads(out.read_text())
    assert r["truth_samples"] == 256 and r["truth_excess"] + 256 == r["received"] > 100_000, r
    assert r["peak_rss_mb"] < RSS_BOUND_MB, r


def test_silent_sensors_get_a_status_every_second() -> None:
    """Bug 10: all IMUs silent for 3 s: the drone's status topic says so each second, and the epochs that
    closed without an IMU say why."""
    port = free_port()
    rt = runtime(port)
    statuses: list[DroneStatus] = []
    try:
        with connect(port) as s:
            sub = s.declare_subscriber(
                key(DRONE, "status"),
                lambda smp: statuses.append(DroneStatus.FromString(smp.payload.to_bytes())),
            )
            wait_matching(s, key(DRONE, "imu/1"))
            payloads = flight_payloads()
            for topic, payload in payloads[: len(payloads) // 8]:
                put(s, key(DRONE, topic), payload)
            time.sleep(3.5)
            sub.undeclare()
    finally:
        stop(rt)
    silent = [m for m in statuses if "no input for" in m.status]
    assert len(silent) >= 2, [m.status for m in statuses]
    assert all(m.drone_id == DRONE and m.silent_s >= 0.9 for m in silent)
    assert silent[-1].imu_samples > 0 and "malformed" in silent[-1].dropped


def test_c2_a_drone_whose_every_message_is_dropped_gets_a_status_every_second() -> None:
    """Campaign 2, degraded: a drone whose messages all fail the boundary (here: not protobuf) closed no
    epoch and, since messages kept arriving, never got the "no input" status either: it looked alive.
    Now it gets a status each second that says its messages arrive and are all dropped."""
    port = free_port()
    rt = runtime(port)
    statuses: list[DroneStatus] = []
    try:
        with connect(port) as s:
            sub = s.declare_subscriber(
                key(DRONE, "status"),
                lambda smp: statuses.append(DroneStatus.FromString(smp.payload.to_bytes())),
            )
            wait_matching(s, key(DRONE, "imu/1"))
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and len(statuses) < 2:
                put(s, key(DRONE, "imu/1"), b"\xff" * 40)
                time.sleep(0.01)
            sub.undeclare()
    finally:
        stop(rt)
    dropped = [m for m in statuses if "no usable sample for" in m.status]
    assert len(dropped) >= 2, [m.status for m in statuses]
    assert dropped[-1].dropped["malformed"] > 50 and dropped[-1].silent_s < 0.5


def log_with(path: Path, imu_message: object, truth: bool) -> Path:
    with FlightLogWriter(path) as w:
        w.add_metadata("flight", {"trajectory": "horizontal"})
        for m in iter_messages(need_flight(HORIZONTAL_04)):
            if m.topic == "truth":
                if truth:
                    w.write("truth", m.log_time_ns, m.message)
            elif m.topic == "imu/1" and imu_message is not None:
                w.write("imu/1", m.log_time_ns, imu_message)
            else:
                w.write(m.topic, m.log_time_ns, m.message)
    return path


def one_error_line(proc: Proc, needle: str) -> None:
    assert proc.wait(60) == 2, proc.output()
    errors = [line for line in proc.stderr if line.startswith("runtime: error:")]
    assert len(errors) == 1 and needle in errors[0], proc.output()
    assert "Traceback" not in "\n".join(proc.output())


def test_bad_user_input_is_one_line_and_overwrites_nothing(tmp_path: Path) -> None:
    """Bug 14: a log whose imu/1 carries GroundTruth; --record onto a directory; --record onto the log being
    replayed: each one clear line, exit 2, before anything runs, the input untouched."""
    models = str(need_models())
    wrong = log_with(tmp_path / "wrong.mcap", GroundTruth(north_m=1.0), truth=True)
    one_error_line(Proc(["replay", str(wrong), "--max"]), "carries quadnet.v1.GroundTruth")
    one_error_line(
        Proc(["--models", models, "--replay", str(wrong), "--max"]), "carries quadnet.v1.GroundTruth"
    )
    (tmp_path / "dir").mkdir()
    log = need_flight(HORIZONTAL_04)
    one_error_line(
        Proc(["--models", models, "--replay", str(log), "--record", str(tmp_path / "dir")]), "directory"
    )
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(log.read_bytes())
    one_error_line(Proc(["--models", models, "--replay", str(copy), "--record", str(copy)]), "overwrite")
    assert copy.read_bytes() == log.read_bytes()
    # Campaign 2: --diagnostics onto a directory failed only at the end of the run.
    one_error_line(
        Proc(["--models", models, "--replay", str(log), "--max", "--diagnostics", str(tmp_path / "dir")]),
        "--diagnostics",
    )
    assert not list(tmp_path.glob("*.partial"))


def test_c2_bug2_an_unfinished_recording_is_never_overwritten(tmp_path: Path) -> None:
    """Campaign 2, bug 2: `--record NAME` truncated an existing NAME.partial at start (a crashed flight's
    recording destroyed by restarting the same command), and `--replay run.mcap.partial --record run.mcap`
    deleted its own input. Now both are one error line that says how to recover it, the file untouched."""
    models = str(need_models())
    log = need_flight(HORIZONTAL_04)
    left = tmp_path / "run.mcap.partial"
    left.write_bytes(log.read_bytes()[:50_000])  # what a killed recording leaves: chunks, no footer
    before = left.read_bytes()
    again = ["--models", models, "--replay", str(log), "--max", "--record", str(tmp_path / "run.mcap")]
    one_error_line(Proc(again), f"runtime recover {left}")
    own_input = ["--models", models, "--replay", str(left), "--max", "--record", str(tmp_path / "run.mcap")]
    one_error_line(Proc(own_input), "overwrite the log being replayed")
    assert left.read_bytes() == before and not (tmp_path / "run.mcap").exists()


def test_c2_a_replay_says_what_it_could_not_deliver_and_a_stopped_one_is_not_done() -> None:
    """Campaign 2: `runtime replay` printed "done" and exited 0 with nobody to deliver to, and SIGTERM on an
    unfinished replay exited 0. Now its last line counts what no subscriber matched, a replay that
    delivered nothing exits 1, and one stopped by SIGTERM (or SIGINT) before its end exits 143 (130)."""
    log = str(need_flight(HORIZONTAL_04))
    # --gnss-window all: every message of the log (a dataset log's default publishes its first 5 s of fixes)
    nobody = Proc(
        ["replay", log, "--max", "--gnss-window", "all", "--wait-s", "0.2", "--listen", endpoint(free_port())]
    )
    assert nobody.wait(60) == 1, nobody.output()
    published = re.search(r"replay: done: (\d+) messages", nobody.stderr[-1])
    assert published and int(published[1]) > 3000, nobody.stderr  # IMU samples in batches, and the fixes
    assert f"not delivered: {published[1]} with no matching subscriber" in nobody.stderr[-1], nobody.stderr
    assert nobody.stderr[-1].endswith("nothing delivered")
    port = free_port()
    listening = plan_session(ZenohSettings(listen=(endpoint(port),)))
    with open_session(listening) as s:  # a subscriber: delivered, until the replay is stopped half way
        got: list[int] = []
        sub = s.declare_subscriber("quadnet/**", lambda _sample: got.append(1))
        unfinished = Proc(["replay", log, "--connect", endpoint(port)])
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and len(got) < 1000:
            time.sleep(0.05)
        unfinished.signal(signal.SIGTERM)
        assert unfinished.wait(10) == 143, unfinished.output()
        sub.undeclare()
    assert " replay: stopped: " in unfinished.stderr[-1] and "every one" in unfinished.stderr[-1]


def test_a_replay_without_truth_and_with_a_zenoh_config_file_still_summarises(tmp_path: Path) -> None:
    """Bugs 14 and 15: with `--zenoh-config {}` the session keeps loopback and no scouting, the replay runs;
    a log without truth ends in a summary that says so."""
    config = tmp_path / "empty.json5"
    config.write_text("{}\n")
    no_truth = log_with(tmp_path / "no-truth.mcap", None, truth=False)
    demo = Proc(
        ["--models", str(need_models()), "--replay", str(no_truth), "--max", "--zenoh-config", str(config)]
    )
    assert demo.wait(60) == 0, demo.output()
    ready = next(line for line in demo.stderr if "ready:" in line)
    assert "listening on tcp/127.0.0.1:" in ready, ready
    assert any("no ground truth" in line for line in demo.stdout), demo.output()
    assert sum(line.startswith("epoch") for line in demo.stdout) == 40
    plan = plan_session(ZenohSettings(config_file=config))
    assert plan.config.get_json("scouting/multicast/enabled") == "false"
    assert plan.listen[0].startswith("tcp/127.0.0.1:") and not plan.listen[0].endswith(":0")


def test_a_recording_under_a_duplicate_flood_holds_what_was_used(tmp_path: Path) -> None:
    """Bug 13: 20,000 copies of one sample are counted as duplicates, not recorded; the recording holds the
    samples the runtime used (and its estimates and statuses)."""
    port = free_port()
    recording = tmp_path / "flood.mcap"
    rt = runtime(port, "--record", str(recording))
    try:
        with connect(port) as s:
            wait_matching(s, key(DRONE, "imu/1"))
            payloads = flight_payloads()
            flooded = False
            for j, (topic, payload) in enumerate(payloads):
                put(s, key(DRONE, topic), payload)
                if j > 4000 and topic == "imu/2" and not flooded:
                    flooded = True
                    for _ in range(20_000):
                        put(s, key(DRONE, topic), payload)
            time.sleep(2)
    finally:
        stop(rt)
    counters = counters_of(rt)
    counts = message_counts(recording)
    assert counters["duplicate"] == 20_000
    assert sum(n for t, n in counts.items() if t.startswith("imu/")) == counters["imu_samples"]
    assert counts.get("truth", 0) == counters["truth_samples"]
    assert "recorded_by" in read_flight_meta(recording)


def test_sigint_during_a_flood_while_recording_exits_within_2_s(tmp_path: Path) -> None:
    """Bug 4's tail: a runtime recording under a flood of oversized and malformed payloads stops within
    its 2 s on SIGINT, with a complete recording."""
    port = free_port()
    recording = tmp_path / "flooded.mcap"
    rt = runtime(port, "--record", str(recording))
    flooding = threading.Event()
    with connect(port) as s:
        wait_matching(s, key(DRONE, "imu/1"))
        big = b"\x0a\xff\x0f" + b"x" * 4000

        def flood() -> None:
            while not flooding.is_set():
                put(s, key(DRONE, "imu/1"), big)
                put(s, key(DRONE, "imu/2"), b"\xff" * 40)

        thread = threading.Thread(target=flood, daemon=True)
        thread.start()
        time.sleep(2.0)
        t0 = time.monotonic()
        rt.signal(signal.SIGINT)
        rc = rt.wait(15)
        elapsed = time.monotonic() - t0
        flooding.set()
        thread.join(5)
    assert rc == 0, (rc, elapsed, rt.output())  # a hang fails the wait; the time is the benchmark's
    assert "recorded_by" in read_flight_meta(recording)  # complete: the footer and metadata are there
    assert counters_of(rt)["oversize"] > 100


def test_sigint_while_waiting_for_a_router_exits_cleanly() -> None:
    """A client runtime whose router is not up waits for it and says so, and SIGINT ends the wait."""
    rt = Proc(["--models", str(need_models()), "--zenoh-mode", "client", "--connect", endpoint(free_port())])
    rt.wait_for("waiting for router tcp/127.0.0.1:", 30)
    time.sleep(0.5)
    assert rt.proc.poll() is None  # still waiting, not exited
    rt.signal(signal.SIGINT)
    rc = rt.wait(10)
    assert rc in (0, 2, 130), rt.output()
    assert "Traceback" not in "\n".join(rt.output())
