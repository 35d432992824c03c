"""runtime mavlink as a process, against an emulated autopilot (pymavlink over UDP, TCP and a pty on
127.0.0.1) and real Zenoh: the closed loop with the runtime process and a replay of a shipped flight's IMU
samples (its truth played as GPS_RAW_INT around a fixed origin, with an outage, fixes of type 0, a jumping
fix and garbage on the port), the link down 5 s and back, the VISION_POSITION_ESTIMATE output and
ArduPilot's source switching, a serial port, and the command's errors.

The tests marked ``needs_filter`` check what the GNSS-aided navigation filter (issue 18) does with the fixes
(covariance through the outage, the re-anchor's reset_counter, the jumping fix gated); they run once the
runtime has it (``quadnet.runtime.edge.navigation``), and are skipped before."""

from __future__ import annotations

import importlib.util
import itertools
import math
import os
import signal
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
import zenoh
from _runtime_support import HORIZONTAL_04, Proc, need_flight, need_models

from quadnet.contract.messages_pb2 import MavlinkStatus, PositionEstimate, Vector3
from quadnet.runtime.core.topics import key
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.transport import free_port, open_session, plan_session
from quadnet.runtime.mavlink.emulation import EmulatedAutopilot, FixScript, flight_fixes, mavlink
from quadnet.runtime.mavlink.roundtrip import LoopRun, figure_lines, free_udp_port, latencies, run_loop
from quadnet.runtime.mavlink.roundtrip import main as roundtrip_main

DRONE = "drone1"
SPEED = 4.0
HAS_FILTER = importlib.util.find_spec("quadnet.runtime.edge.navigation") is not None
needs_filter = pytest.mark.skipif(
    not HAS_FILTER,
    reason="needs the GNSS-aided navigation filter (issue 18: quadnet.runtime.edge.navigation), not in this "
    "runtime yet",
)


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


# -- the closed loop with the runtime ---------------------------------------------------------------------


def _faults(autopilot: EmulatedAutopilot, udp_port: int, start_unix_s: float) -> dict[str, Any]:
    """Garbage on the port while the flight plays: from the autopilot's own socket and from a stranger's."""
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(7)
    sent = 0
    try:
        for k in range(4):
            while time.time() < start_unix_s + 1.5 + 2.0 * k:
                time.sleep(0.02)
            autopilot.garbage(300, seed=k)
            for _ in range(10):
                data = bytearray(rng.integers(0, 256, 80, dtype=np.uint8).tobytes())
                data[::9] = b"\xfd" * len(data[::9])
                stranger.sendto(bytes(data), ("127.0.0.1", udp_port))
                sent += 1
    finally:
        stranger.close()
    return {"stranger_datagrams": sent}


@pytest.fixture(scope="module")
def loop(tmp_path_factory: pytest.TempPathFactory) -> LoopRun:
    flight = need_flight(HORIZONTAL_04)
    end_s = flight_fixes(flight)[-1].flight_s
    script = FixScript(outage_s=(end_s / 2, 0.75 * end_s), no_fix_every=10, jump=(0.3 * end_s, 50.0))
    run = run_loop(flight, need_models(), SPEED, script, tmp_path_factory.mktemp("loop"), faults=_faults)
    for line in figure_lines(run):  # seen with pytest -s; the README's figures are taken at 1x
        print(line)
    return run


def test_the_loop_ends_cleanly(loop: LoopRun) -> None:
    assert loop.exit_codes == {"replay": 0, "mavlink": 0, "runtime": 0}, loop.outputs
    assert any("mavlink: stopped by SIGTERM: fixes" in line for line in loop.outputs["mavlink"])
    assert loop.statuses[-1].state == "stopped"


def test_every_fix_reaches_the_truth_topic_and_the_runtime(loop: LoopRun) -> None:
    sent = loop.fixes_sent
    flight = flight_fixes(need_flight(HORIZONTAL_04))
    end_s = flight[-1].flight_s
    assert len(sent) == sum(not (end_s / 2 <= f.flight_s < 0.75 * end_s) for f in flight) > 250
    truth = [g for _t, g in loop.truth]
    assert len(truth) == len(sent)  # every fix once, none of type 0
    first = sent[0][1]
    jumped = 0
    for (_t, fix, fields), g in zip(sent, truth, strict=True):
        assert g.source_time_ms == fields["time_usec"] // 1000  # in order, each its own
        north = g.north_m - (fix.north_m - first.north_m)
        jumped += abs(north - 50.0) < 0.02
        assert abs(north) < 0.012 or abs(north - 50.0) < 0.012
        assert g.east_m == pytest.approx(fix.east_m - first.east_m, abs=0.0095)
        assert g.down_m == pytest.approx(fix.down_m - first.down_m, abs=0.0011)
        assert (g.horizontal_sigma_m, g.vertical_sigma_m) == (0.3, 0.5)
        assert not g.HasField("sensor_time_us") and g.timestamp_ns > 0  # a live fix: placed by arrival
    assert jumped == 1
    assert loop.runtime_record["counters"]["truth_samples"] == len(sent)  # the runtime got every one
    final = loop.statuses[-1]
    assert final.fixes_published == len(sent) and final.fixes_received == len(sent) + loop.no_fix_sent
    assert dict(final.fixes_dropped) == {"no_3d_fix": loop.no_fix_sent} and loop.no_fix_sent > 20


def test_the_estimates_come_back_as_odometry_one_per_epoch_field_by_field(loop: LoopRun) -> None:
    positions = [p for _t, p in loop.positions]
    ends = {p.window_end_ns // 1000 for p in positions}
    odometry = [m for _t, m in loop.odometry if m.time_usec in ends]
    assert [p.epoch for p in positions] == list(range(len(positions))) and len(positions) >= 38
    assert len(odometry) == len(positions)  # one per epoch, in order (the poses between: the next test)
    f32 = lambda v: float(np.float32(v))  # noqa: E731  (MAVLink floats)
    for p, m in zip(positions, odometry, strict=True):
        assert m.get_srcSystem() == 1 and m.get_srcComponent() == 197
        assert m.time_usec == p.window_end_ns // 1000
        assert (m.frame_id, m.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
        assert (m.x, m.y, m.z) == (f32(p.north_m), f32(p.east_m), f32(p.down_m))  # NED metres, as sent
        assert all(math.isfinite(v) for v in (m.x, m.y, m.z))
        assert all(math.isnan(v) for v in (*m.q, m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed, m.yawspeed))
        s = p.position_sigma_m
        cov = m.pose_covariance
        assert (cov[0], cov[6], cov[11]) == (f32(s.x**2), f32(s.y**2), f32(s.z**2))
        assert all(math.isfinite(cov[i]) and cov[i] > 0 for i in (0, 6, 11))
        assert cov[1] == (f32(p.position_cov_ne_m2) if p.HasField("position_cov_ne_m2") else 0.0)
        assert [cov[i] for i in (2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 14, 16, 17, 19)] == [0.0] * 14
        assert all(math.isnan(cov[i]) for i in (15, 18, 20)) and math.isnan(m.velocity_covariance[0])
        assert m.reset_counter == p.reset_counter % 256
        assert m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VIO
        sigma_h = math.sqrt((s.x**2 + s.y**2) / 2)
        assert m.quality == (100 if sigma_h <= 1.0 else max(1, round(100 / sigma_h)))
    final = loop.statuses[-1]
    assert final.estimates_received == final.estimates_sent == len(positions)
    assert not final.estimates_dropped


def test_between_epochs_the_last_pose_moves_on_by_its_velocity(loop: LoopRun) -> None:
    """The autopilots fuse no external position slower than 4-5 Hz: between epochs (here 1/4 s apart at
    4x) the last epoch's position moved on by the last epoch's velocity, its variance grown."""
    positions = [p for _t, p in loop.positions]
    by_end = {p.window_end_ns // 1000: p for p in positions}
    between = [m for _t, m in loop.odometry if m.time_usec not in by_end]
    assert len(between) == loop.statuses[-1].poses_between_sent >= len(positions) // 2
    ends = sorted(by_end)
    checked = 0
    for m in between:
        k = int(np.searchsorted(ends, m.time_usec)) - 1
        assert k >= 1, "nothing is sent before two epochs give a velocity"
        a, b = by_end[ends[k - 1]], by_end[ends[k]]
        if a.reset_counter != b.reset_counter:
            continue
        dt_s = (m.time_usec - ends[k]) / 1e6
        assert 0 < dt_s <= 1.5
        span_s = (ends[k] - ends[k - 1]) / 1e6
        for got, pa, pb in (
            (m.x, a.north_m, b.north_m),
            (m.y, a.east_m, b.east_m),
            (m.z, a.down_m, b.down_m),
        ):
            assert got == pytest.approx(pb + (pb - pa) / span_s * dt_s, abs=2e-3)
        assert m.pose_covariance[0] >= float(np.float32(b.position_sigma_m.x**2))
        assert m.reset_counter == b.reset_counter % 256
        checked += 1
    assert checked >= len(between) - 2


def test_garbage_on_the_port_is_counted_and_costs_nothing(loop: LoopRun) -> None:
    final = loop.statuses[-1]
    assert loop.during["stranger_datagrams"] == 40
    assert final.bad_data >= 40 + 4 * 5  # every stranger's datagram, and the autopilot's own garbage
    assert final.foreign_messages < 3  # random bytes almost never frame a message at all


def test_the_link_speaks_mavlink_both_ways(loop: LoopRun) -> None:
    """Our heartbeats (a companion computer, active while estimates flow), TIMESYNC answered on the UNIX
    clock, GPS_RAW_INT asked for at 5 Hz."""
    beats = [m for _t, m in loop.autopilot_heartbeats]
    assert len(beats) >= 8
    assert all(m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER and m.get_srcComponent() == 197 for m in beats)
    assert mavlink.MAV_STATE_ACTIVE in {m.system_status for m in beats}
    assert loop.timesync and all(abs(t - m.tc1) < 1e9 for t, m in loop.timesync)
    asked = [c for c in loop.commands if c.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert asked and asked[0].param1 == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT and asked[0].param2 == 200_000
    final = loop.statuses[-1]
    assert (final.autopilot, final.autopilot_system_id, final.autopilot_component_id) == ("px4", 1, 1)
    assert final.home_latitude_deg == pytest.approx(32.7767, abs=1e-4) and final.output == "odometry"


def test_the_latency_of_each_leg_is_measured(loop: LoopRun) -> None:
    legs = latencies(loop)
    assert all(len(ms) > 30 and np.all(np.isfinite(ms)) and np.all(ms > 0) for ms in legs.values()), legs


def _outage_epochs(
    loop: LoopRun,
) -> tuple[list[PositionEstimate], list[PositionEstimate], list[PositionEstimate]]:
    """The estimates before, through and after the GNSS outage (by the fixes' arrival)."""
    sent = [t for t, _f, _fields in loop.fixes_sent]
    gaps = np.diff(sent)
    k = int(np.argmax(gaps))
    gap_from, gap_to = sent[k], sent[k + 1]
    positions = [p for _t, p in loop.positions]
    before = [p for p in positions if p.window_end_ns <= gap_from]
    through = [p for p in positions if gap_from + 1.5e9 / SPEED < p.window_end_ns <= gap_to]
    after = [p for p in positions if p.window_end_ns > gap_to + 2e9 / SPEED]
    return before, through, after


@needs_filter
def test_the_covariance_grows_through_the_outage(loop: LoopRun) -> None:
    _before, through, _after = _outage_epochs(loop)
    cov = {m.time_usec: m.pose_covariance[0] for _t, m in loop.odometry}
    variances = [cov[p.window_end_ns // 1000] for p in through]
    assert len(variances) >= 5 and all(b >= a for a, b in itertools.pairwise(variances))
    assert variances[-1] > 2 * variances[0]
    assert all(p.source == "dead_reckoning" for p in through)


@needs_filter
def test_a_fix_after_the_outage_reanchors_with_a_bumped_reset_counter(loop: LoopRun) -> None:
    before, _through, after = _outage_epochs(loop)
    resets = {m.time_usec: m.reset_counter for _t, m in loop.odometry}
    assert resets[after[-1].window_end_ns // 1000] > resets[before[-1].window_end_ns // 1000]
    # The fixes fused again after the return (the flight's last epoch may close after its last fix: a
    # replay's fixes end with the log, so that one may say dead_reckoning).
    sources = [p.source for p in after]
    assert sources and all(s == "gnss" for s in sources[:-1]), sources


@needs_filter
def test_the_jumping_fix_is_gated_by_the_filter(loop: LoopRun) -> None:
    positions = [p for _t, p in loop.positions]
    assert positions[-1].gnss_rejected >= 1
    steps = [math.hypot(b.north_m - a.north_m, b.east_m - a.east_m) for a, b in itertools.pairwise(positions)]
    assert max(steps) < 25.0  # the flight moves ~3-4 m an epoch; the jump was 50 m


def test_the_round_trip_command_prints_every_leg(capsys: pytest.CaptureFixture[str]) -> None:
    need_models()
    assert roundtrip_main(["--speed", "8", "--flight", str(need_flight(HORIZONTAL_04))]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("path_04.mcap at 8x: ") and len(out) == 5
    assert all(" p50 " in line and " max " in line for line in out[1:]), out


# -- the link alone: the test publishes estimates ----------------------------------------------------------


class Hub:
    """The test's Zenoh session (listening): publishes PositionEstimates, collects the link's statuses."""

    def __init__(self, session: zenoh.Session, port: int) -> None:
        self.session = session
        self.port = port
        self.statuses: list[MavlinkStatus] = []
        self.epoch = 0
        self._sub = session.declare_subscriber(key(DRONE, "mavlink/status"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.statuses.append(MavlinkStatus.FromString(sample.payload.to_bytes()))

    def estimate(self, source: str = "") -> None:
        msg = PositionEstimate(
            drone_id=DRONE,
            epoch=self.epoch,
            window_end_ns=time.time_ns() - 2_000_000,
            north_m=1.0 + self.epoch,
            east_m=-2.0,
            down_m=0.3,
            position_sigma_m=Vector3(x=1.0, y=2.0, z=0.5),
            source=source,
        )
        self.epoch += 1
        self.session.put(key(DRONE, "position"), msg.SerializeToString())

    def wait_state(self, state: str, timeout_s: float = 15.0) -> MavlinkStatus:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.statuses and self.statuses[-1].state == state:
                return self.statuses[-1]
            time.sleep(0.02)
        raise AssertionError(f"state {state!r} not seen: {[s.state for s in self.statuses[-5:]]}")


@contextmanager
def hub() -> Iterator[Hub]:
    port = free_port()
    with open_session(plan_session(ZenohSettings(listen=(endpoint(port),)))) as session:
        yield Hub(session, port)


def mavlink_proc(h: Hub, connection: str, *extra: str) -> Proc:
    p = Proc(
        [
            "mavlink",
            connection,
            "--drone",
            DRONE,
            "--link-timeout-s",
            "2",
            *extra,
            "--connect",
            endpoint(h.port),
        ]
    )
    p.wait_for("mavlink: ready")
    return p


def wait_until(condition: Any, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not condition():
        time.sleep(0.02)
    assert condition()


def stream_estimates(h: Hub, stop: threading.Event, period_s: float = 0.25) -> threading.Thread:
    def run() -> None:
        while not stop.wait(period_s):
            h.estimate()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


@pytest.mark.parametrize(("ours", "theirs"), [("udpin", "udpout"), ("tcp", "tcpin")])
def test_the_link_down_5_s_and_back(ours: str, theirs: str) -> None:
    """The autopilot's link closed 5 s (its socket gone; on UDP it comes back from a new port): the status
    says lost, estimates meanwhile are counted, not sent; then connected again and ODOMETRY resumes."""
    port = free_udp_port() if ours == "udpin" else free_port()
    with hub() as h:
        their_end = f"{theirs}:127.0.0.1:{port}"
        if ours == "tcp":
            autopilot = EmulatedAutopilot(their_end).__enter__()  # the server first
        proc = mavlink_proc(h, f"{ours}:127.0.0.1:{port}")
        if ours == "udpin":
            autopilot = EmulatedAutopilot(their_end).__enter__()
        stop = threading.Event()
        try:
            h.wait_state("connected")
            stream_estimates(h, stop)
            wait_until(lambda: len(autopilot.received.odometry) >= 3)
            autopilot.go_silent(5.0)
            lost = h.wait_state("lost", 5.0)
            assert lost.reconnects == 0 and "link lost" in lost.detail
            wait_until(lambda: h.statuses[-1].estimates_dropped["no_link"] >= 2, 3.0)
            again = h.wait_state("connected", 12.0)
            assert again.reconnects == 1
            n = len(autopilot.received.odometry)
            wait_until(lambda: len(autopilot.received.odometry) >= n + 3)
        finally:
            stop.set()
            autopilot.__exit__(None, None, None)
            proc.signal(signal.SIGINT)
            rc = proc.wait(10)
            proc.kill()
        assert rc == 0, proc.output()
        assert h.statuses[-1].state == "stopped"
        lines = proc.output()
        assert any("link lost" in line for line in lines) and any(
            "connected to px4" in line for line in lines
        )


def test_vision_position_estimate_and_ardupilot_source_switching() -> None:
    """--output vision for older ArduPilot (the autopilot's own attitude echoed); --source-switch asks
    ArduPilot for EKF source set 2 when the estimates turn to dead reckoning, 1 when back on GNSS."""
    port = free_udp_port()
    with hub() as h:
        proc = mavlink_proc(
            h, f"udpin:127.0.0.1:{port}", "--output", "vision", "--source-switch", "--rate-hz", "0"
        )
        ap = EmulatedAutopilot(f"udpout:127.0.0.1:{port}", autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        with ap:
            h.wait_state("connected")
            for source in ("gnss", "gnss", "dead_reckoning", "dead_reckoning", "gnss"):
                h.estimate(source)
                time.sleep(0.1)
            wait_until(lambda: len(ap.received.vision) == 5)
            proc.signal(signal.SIGTERM)
            assert proc.wait(10) == 0
        v = ap.received.vision[0][1]
        assert (v.x, v.y, v.z) == (1.0, -2.0, pytest.approx(0.3)) and v.usec > 1.7e15
        assert (v.covariance[0], v.covariance[6], v.covariance[11]) == (1.0, 4.0, 0.25)
        switches = [c.param1 for c in ap.received.commands if c.command == mavlink.MAV_CMD_SET_EKF_SOURCE_SET]
        assert switches == [2.0, 1.0]
        assert h.statuses[-1].autopilot == "ardupilot" and h.statuses[-1].output == "vision_position_estimate"


def test_a_serial_autopilot_over_a_pty() -> None:
    """The serial path (pyserial) on a pseudo-terminal: the autopilot's end speaks MAVLink on the master."""
    master, slave = os.openpty()
    device = os.ttyname(slave)
    codec = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    with hub() as h:
        truths: list[bytes] = []
        sub = h.session.declare_subscriber(key(DRONE, "truth"), lambda s: truths.append(s.payload.to_bytes()))
        proc = mavlink_proc(h, f"{device},115200", "--gps-rate-hz", "0")
        got: list[Any] = []
        try:
            os.set_blocking(master, False)
            deadline = time.monotonic() + 15
            sent_fix = False
            while time.monotonic() < deadline and not any(m.get_type() == "ODOMETRY" for m in got):
                os.write(master, codec.heartbeat_encode(2, 12, 0, 0, 4).pack(codec))
                if h.statuses and h.statuses[-1].state == "connected":
                    if not sent_fix:
                        fix = codec.gps_raw_int_encode(1, 3, 327767000, 350231000, 245000, 80, 120, 0, 0, 12)
                        os.write(master, fix.pack(codec))
                        sent_fix = True
                    h.estimate()
                time.sleep(0.2)
                try:
                    got += parser.parse_buffer(os.read(master, 4096)) or []
                except BlockingIOError:
                    pass
        finally:
            proc.signal(signal.SIGTERM)
            rc = proc.wait(10)
            proc.kill()
            sub.undeclare()
            os.close(master)
            os.close(slave)
        assert rc == 0, proc.output()
        kinds = {m.get_type() for m in got}
        assert {"HEARTBEAT", "ODOMETRY"} <= kinds, kinds
        assert len(truths) == 1


def test_a_port_in_use_or_a_bad_connection_is_one_error_line() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        for args, needle in (
            (["mavlink", f"tcpin:127.0.0.1:{port}"], "cannot open tcpin:"),
            (["mavlink", "udpin:nowhere"], "expected udpin:HOST:PORT"),
            (["mavlink", "--system-id", "300"], "--system-id must be within 1..255"),
        ):
            p = Proc(args)
            assert p.wait(20) == 2
            errors = [line for line in p.stderr if "error" in line]
            assert len(errors) == 1 and errors[0].startswith("runtime: error: ") and needle in errors[0], (
                p.output()
            )
            assert not any("Traceback" in line for line in p.output())


def test_sigint_while_waiting_for_a_tcp_autopilot_exits_0_and_closes_the_session() -> None:
    with hub() as h:
        proc = mavlink_proc(h, f"tcp:127.0.0.1:{free_port()}")
        proc.wait_for("retrying")
        assert h.wait_state("waiting").state == "waiting"
        proc.signal(signal.SIGINT)
        assert proc.wait(5) == 0
        assert h.wait_state("stopped", 5).state == "stopped"
