"""``python -m quadnet.runtime.mavlink.roundtrip``: the closed loop on this machine, end to end, and its
latency.

    emulated autopilot -GPS_RAW_INT/UDP-> runtime mavlink -truth/Zenoh-> runtime <-IMU/Zenoh- runtime replay
    emulated autopilot <-ODOMETRY/UDP-    runtime mavlink <-position/Zenoh- runtime

Real processes on 127.0.0.1 (the runtime with the shipped models, ``runtime mavlink``, ``runtime replay`` of
a shipped flight's IMU samples only), and in this process the emulated autopilot (pymavlink) playing the
flight's truth as GNSS around a fixed origin on the replay's schedule, and a Zenoh subscriber. Prints the
latencies: fix -> GroundTruth on Zenoh, estimate published -> ODOMETRY at the autopilot, the epoch's last
sample -> ODOMETRY at the autopilot, and a fix -> the first ODOMETRY whose window ends after it (which
waits for the epoch to close: up to 1 s / speed). The tests run the same loop, faster than real time.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.contract.messages_pb2 import GroundTruth, MavlinkStatus, PositionEstimate
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.topics import POSITION_TOPIC, TRUTH_TOPIC, imu_id_from_topic, key
from quadnet.runtime.edge.diagnostics import read_record
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.transport import free_port, open_session, plan_session
from quadnet.runtime.flightlog import FlightLogWriter, iter_messages, read_flight_meta
from quadnet.runtime.mavlink.emulation import EmulatedAutopilot, FixScript, TruthFix, flight_fixes
from quadnet.runtime.mavlink.service import MAVLINK_STATUS_TOPIC

ROOT = Path(__file__).resolve().parents[2]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Child:
    """``python -m quadnet.runtime.cli ARGS``, its output lines collected as they come."""

    def __init__(self, args: Sequence[str]) -> None:
        self.args = list(args)
        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-m", "quadnet.runtime.cli", *self.args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(text in line for line in list(self.lines)):
                return
            if self.proc.poll() is not None:
                time.sleep(0.2)
                if any(text in line for line in list(self.lines)):
                    return
                break
            time.sleep(0.02)
        raise QuadnetError(f"{text!r} not seen from runtime {' '.join(self.args)}:\n" + "\n".join(self.lines))

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 15.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait(5)
        self._reader.join(5)
        return rc


class Listener:
    """This process's Zenoh session: every truth fix, estimate and link status of the drone, with arrival."""

    def __init__(self, session: Any, drone: str) -> None:
        self.lock = threading.Lock()
        self.truth: list[tuple[int, GroundTruth]] = []
        self.positions: list[tuple[int, PositionEstimate]] = []
        self.statuses: list[MavlinkStatus] = []
        self._subs = [
            session.declare_subscriber(key(drone, TRUTH_TOPIC), self._on(GroundTruth, self.truth)),
            session.declare_subscriber(
                key(drone, POSITION_TOPIC), self._on(PositionEstimate, self.positions)
            ),
            session.declare_subscriber(key(drone, MAVLINK_STATUS_TOPIC), self._on_status),
        ]

    def _on(self, kind: type, sink: list) -> Callable[[Any], None]:
        def callback(sample: Any) -> None:
            msg = kind.FromString(sample.payload.to_bytes())
            with self.lock:
                sink.append((time.time_ns(), msg))

        return callback

    def _on_status(self, sample: Any) -> None:
        with self.lock:
            self.statuses.append(MavlinkStatus.FromString(sample.payload.to_bytes()))

    def wait(self, condition: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if condition():
                    return
            time.sleep(0.02)
        raise QuadnetError(f"timed out waiting for {what}")


def imu_only_log(flight: Path, out: Path) -> Path:
    """The flight's IMU samples and metadata, no truth: the GNSS comes from the autopilot."""
    meta = read_flight_meta(flight)
    with FlightLogWriter(out) as w:
        w.add_metadata("flight", {k: str(v) for k, v in meta.items()})
        for m in iter_messages(flight):
            if imu_id_from_topic(m.topic):
                w.write(m.topic, m.log_time_ns, m.message)
    return out


@dataclass
class LoopRun:
    fixes_sent: list[tuple[int, TruthFix, dict[str, int]]]
    no_fix_sent: int
    truth: list[tuple[int, GroundTruth]]
    positions: list[tuple[int, PositionEstimate]]
    odometry: list[tuple[int, Any]]
    vision: list[tuple[int, Any]]
    statuses: list[MavlinkStatus]
    commands: list[Any]
    timesync: list[tuple[int, Any]]
    autopilot_heartbeats: list[tuple[int, Any]]
    runtime_record: dict[str, Any]
    outputs: dict[str, list[str]]
    exit_codes: dict[str, int]
    during: dict[str, Any] = field(default_factory=dict)


def run_loop(
    flight: Path,
    models: Path,
    speed: float,
    script: FixScript,
    workdir: Path,
    drone: str = "drone1",
    mavlink_args: Sequence[str] = (),
    faults: Callable[[EmulatedAutopilot, int, float], dict[str, Any]] | None = None,
) -> LoopRun:
    """The whole loop once. ``faults(autopilot, udp_port, start_unix_s)`` runs while the flight plays and
    returns what it wants kept."""
    log = imu_only_log(flight, workdir / f"{flight.stem}-imu-only.mcap")
    fixes = flight_fixes(flight)
    hub, rt_port, udp = free_port(), free_port(), free_udp_port()
    diagnostics = workdir / "runtime-diagnostics.json"
    with open_session(plan_session(ZenohSettings(listen=(endpoint(hub),)))) as session:
        listener = Listener(session, drone)
        rt = Child(
            [
                "--models",
                str(models),
                "--drone",
                drone,
                "--quiet",
                "--diagnostics",
                str(diagnostics),
                "--listen",
                endpoint(rt_port),
                "--connect",
                endpoint(hub),
            ]
        )
        mav = Child(
            [
                "mavlink",
                f"udpin:127.0.0.1:{udp}",
                "--drone",
                drone,
                *mavlink_args,
                "--connect",
                endpoint(rt_port),
                "--connect",
                endpoint(hub),
            ]
        )
        replay: Child | None = None
        codes: dict[str, int] = {}
        during: dict[str, Any] = {}
        try:
            rt.wait_for("runtime: ready")
            mav.wait_for("mavlink: ready")
            with EmulatedAutopilot(f"udpout:127.0.0.1:{udp}") as autopilot:
                listener.wait(
                    lambda: any(s.state == "connected" for s in listener.statuses), 20, "the link to connect"
                )
                start = time.time() + 3.0  # the replay process's start-up, well within
                autopilot.play(fixes, script, start, speed)
                replay = Child(
                    [
                        "replay",
                        str(log),
                        "--drone",
                        drone,
                        "--speed",
                        str(speed),
                        "--start-at",
                        str(start),
                        "--connect",
                        endpoint(rt_port),
                    ]
                )
                if faults is not None:
                    during = faults(autopilot, udp, start)
                codes["replay"] = replay.proc.wait(120 + fixes[-1].flight_s / speed)
                deadline = time.monotonic() + 10
                while not autopilot.done() and time.monotonic() < deadline:
                    time.sleep(0.05)
                # Every estimate the runtime made, then its ODOMETRY, or 3 s of nothing new.
                last, quiet_since = (-1, -1), time.monotonic()
                while time.monotonic() - quiet_since < 3.0:
                    with listener.lock, autopilot.lock:
                        now = (len(listener.positions), len(autopilot.received.odometry))
                    if now != last:
                        last, quiet_since = now, time.monotonic()
                    elif now[0] and now[0] == now[1] and time.monotonic() - quiet_since > 1.0:
                        break
                    time.sleep(0.05)
                codes["mavlink"] = mav.stop(signal.SIGTERM)
                codes["runtime"] = rt.stop(signal.SIGINT)
                received = autopilot.received
        finally:
            for child in (replay, mav, rt):
                if child is not None and child.proc.poll() is None:
                    child.stop(signal.SIGKILL)
        record = read_record(diagnostics) if diagnostics.is_file() else {}
        with listener.lock:
            return LoopRun(
                fixes_sent=list(received.fixes_sent),
                no_fix_sent=received.no_fix_sent,
                truth=list(listener.truth),
                positions=list(listener.positions),
                odometry=list(received.odometry),
                vision=list(received.vision),
                statuses=list(listener.statuses),
                commands=list(received.commands),
                timesync=list(received.timesync),
                autopilot_heartbeats=list(received.heartbeats),
                runtime_record=record,
                outputs={"runtime": rt.lines, "mavlink": mav.lines, "replay": replay.lines if replay else []},
                exit_codes=codes,
                during=during,
            )


def latencies(run: LoopRun) -> dict[str, np.ndarray]:
    """Milliseconds, per message, of each leg of the loop."""
    sent_by_usec = {fields["time_usec"] // 1000: t for t, _f, fields in run.fixes_sent}
    fix_to_truth = [
        t - sent_by_usec[g.source_time_ms] for t, g in run.truth if g.source_time_ms in sent_by_usec
    ]
    # The epochs' own ODOMETRY (time_usec their window's end), not the poses sent between them.
    epochs = {p.window_end_ns // 1000 for _t, p in run.positions}
    odometry = [(t, m) for t, m in run.odometry if m.time_usec in epochs]
    odo_at = {m.time_usec: t for t, m in odometry}
    est_to_odo = [
        odo_at[p.window_end_ns // 1000] - p.published_ns
        for _t, p in run.positions
        if p.window_end_ns // 1000 in odo_at
    ]
    end_to_odo = [t - m.time_usec * 1000 for t, m in odometry]
    ends = np.array(sorted(m.time_usec * 1000 for _t, m in odometry), dtype=np.int64)
    arrivals = np.array([odo_at[e // 1000] for e in ends], dtype=np.int64)
    fix_to_odo = []
    for sent_ns, _f, _fields in run.fixes_sent:
        i = int(np.searchsorted(ends, sent_ns))
        if i < len(ends):
            fix_to_odo.append(arrivals[i] - sent_ns)
    return {
        "fix -> GroundTruth on Zenoh": np.array(fix_to_truth) / 1e6,
        "estimate published -> ODOMETRY at the autopilot": np.array(est_to_odo) / 1e6,
        "epoch's last sample -> ODOMETRY at the autopilot": np.array(end_to_odo) / 1e6,
        "fix -> first ODOMETRY whose window ends after it": np.array(fix_to_odo) / 1e6,
    }


def figure_lines(run: LoopRun) -> list[str]:
    lines = []
    for name, ms in latencies(run).items():
        if len(ms) == 0:
            lines.append(f"{name:50s}  none measured")
            continue
        p50, p90, p99 = np.percentile(ms, [50, 90, 99])
        lines.append(
            f"{name:50s}  p50 {p50:8.2f}  p90 {p90:8.2f}  p99 {p99:8.2f}  max {ms.max():8.2f} ms"
            f"  (n={len(ms)})"
        )
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m quadnet.runtime.mavlink.roundtrip", description=__doc__)
    parser.add_argument("--flight", type=Path, default=ROOT / "data/flights/horizontal/path_04.mcap")
    parser.add_argument("--models", type=Path, default=ROOT / "models")
    parser.add_argument("--speed", type=float, default=1.0, help="replay speed (default 1: real time)")
    args = parser.parse_args(argv)
    try:
        with tempfile.TemporaryDirectory(prefix="mavlink-roundtrip-") as tmp:
            run = run_loop(args.flight, args.models, args.speed, FixScript(), Path(tmp))
    except QuadnetError as exc:
        print(f"roundtrip: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"{args.flight.name} at {args.speed:g}x: {len(run.fixes_sent)} fixes sent, {len(run.truth)} on "
        f"Zenoh, {len(run.positions)} estimates, {len(run.odometry)} ODOMETRY at the autopilot "
        f"({os.cpu_count()} CPUs)"
    )
    for line in figure_lines(run):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
