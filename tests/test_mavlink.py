"""runtime mavlink, each stage alone: the GNSS boundary (every field of GPS_RAW_INT / GPS2_RAW checked), the
exact geodetic conversion against a shipped flight's truth, the estimate boundary and its mapping onto
ODOMETRY, the connection strings, MAVLink framing under hostile bytes, and the command line. The processes
and the loop with the runtime are test_mavlink_live's."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import pytest
from _runtime_support import HORIZONTAL_04, ROOT, need_flight
from hypothesis import given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from quadnet.contract.messages_pb2 import PositionEstimate, Vector3
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.frames import GeodeticOrigin
from quadnet.runtime.mavlink.emulation import ORIGIN, flight_fixes
from quadnet.runtime.mavlink.fixes import PRIMARY, SECONDARY, FixBoundary
from quadnet.runtime.mavlink.geodesy import geodetic_of, ned_of
from quadnet.runtime.mavlink.link import Link
from quadnet.runtime.mavlink.odometry import EstimateBoundary, pose_covariance, quality_of, urt_index
from quadnet.runtime.mavlink.settings import DEFAULTS, EstimateLimits, FixLimits, MavlinkSettings
from quadnet.runtime.mavlink.transport import parse_connection

ENC = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
DRONE = "drone1"
NOW_NS = 1_800_000_000_000_000_000


def gps(time_usec: int = 1_000_000, fix_type: int = 3, north_m: float = 0.0, **fields: int) -> object:
    lat, lon, alt = geodetic_of(ORIGIN, north_m, 0.0, 0.0)
    values = {
        "lat": round(lat * 1e7),
        "lon": round(lon * 1e7),
        "alt": round(alt * 1000),
        "eph": 80,
        "epv": 120,
        "vel": 350,
        "cog": 0xFFFF,
        "satellites_visible": 12,
        "h_acc": 300,
        "v_acc": 500,
        **fields,
    }
    msg = ENC.gps_raw_int_encode(time_usec, fix_type, **values)
    # Through the wire and back, as the link gets it.
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(ENC)))


def test_fix_types_below_3d_are_counted_and_never_published() -> None:
    b = FixBoundary(FixLimits())
    for t, fix_type in enumerate((0, 1, 2)):
        assert b.fix(gps(1000 + t, fix_type), PRIMARY, NOW_NS) is None
    assert b.counters.dropped["no_3d_fix"] == 3 and b.home is None
    for t, fix_type in enumerate((3, 4, 5, 6, 8)):
        assert b.fix(gps(2000 + t, fix_type), PRIMARY, NOW_NS) is not None
    assert b.fix(gps(3000, 9), PRIMARY, NOW_NS) is None  # no such GPS_FIX_TYPE
    assert b.counters.dropped["out_of_range"] == 1
    assert (b.counters.received, b.counters.published) == (9, 5)


def test_home_is_the_first_good_fix_and_ned_is_exact_along_a_shipped_flight() -> None:
    """The flight's truth around a fixed origin, quantized as GPS_RAW_INT carries it (1e-7 deg, 1 mm), comes
    back as NED from the first fix to the quantization: 1.1 cm north, 0.93 cm east, 1 mm down."""
    fixes = flight_fixes(need_flight(HORIZONTAL_04))
    b = FixBoundary(FixLimits())
    first = fixes[0]
    worst = [0.0, 0.0, 0.0]
    for k, f in enumerate(fixes):
        lat, lon, alt = geodetic_of(ORIGIN, f.north_m, f.east_m, f.down_m)
        msg = ENC.gps_raw_int_encode(
            1000 + k, 3, round(lat * 1e7), round(lon * 1e7), round(alt * 1000), 80, 120, 0, 0xFFFF, 12
        )
        g = b.fix(msg, PRIMARY, NOW_NS + k)
        assert g is not None and g.timestamp_ns == NOW_NS + k and not g.HasField("sensor_time_us")
        want = (f.north_m - first.north_m, f.east_m - first.east_m, f.down_m - first.down_m)
        for axis, (got, exp) in enumerate(zip((g.north_m, g.east_m, g.down_m), want, strict=True)):
            worst[axis] = max(worst[axis], abs(got - exp))
        assert g.height_m == -g.down_m
    assert b.home is not None and b.home.latitude_deg == pytest.approx(ORIGIN.latitude_deg, abs=1e-7)
    assert worst[0] < 0.0112 and worst[1] < 0.0094 and worst[2] < 0.0011, worst
    assert b.counters.published == len(fixes) > 300


def test_geodesy_is_exact_far_from_home() -> None:
    """pymap3d goes through ECEF: at 5 km the round trip is exact (a flat earth is metres off there)."""
    for n, e, d in ((5000.0, -3000.0, -120.0), (-20.0, 40_000.0, 30.0)):
        lat, lon, alt = geodetic_of(ORIGIN, n, e, d)
        assert ned_of(ORIGIN, lat, lon, alt) == pytest.approx((n, e, d), abs=1e-6)


def test_given_home_is_kept_and_a_fix_far_from_it_is_out_of_range() -> None:
    home = GeodeticOrigin(ORIGIN.latitude_deg, ORIGIN.longitude_deg, ORIGIN.altitude_m)
    b = FixBoundary(FixLimits(), home=home)
    g = b.fix(gps(north_m=250.0), PRIMARY, NOW_NS)
    assert g is not None and g.north_m == pytest.approx(250.0, abs=0.012)
    assert b.fix(gps(2_000_000, north_m=150_000.0), PRIMARY, NOW_NS) is None
    assert b.counters.dropped["out_of_range"] == 1 and b.home is home


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({"lat": 900_000_001}, "out_of_range"),
        ({"lon": -1_800_000_001}, "out_of_range"),
        ({"alt": 20_000_000}, "out_of_range"),  # 20 km MSL
        ({"alt": -600_000}, "out_of_range"),
        ({"lat": 0, "lon": 0}, "out_of_range"),
    ],
)
def test_hostile_fields_are_dropped_by_reason(fields: dict[str, int], reason: str) -> None:
    b = FixBoundary(FixLimits())
    assert b.fix(gps(**fields), PRIMARY, NOW_NS) is None
    assert b.counters.dropped == {reason: 1} and b.home is None


def test_the_receiver_clock_duplicates_old_fixes_and_a_reboot() -> None:
    b = FixBoundary(FixLimits())
    assert b.fix(gps(50_000_000), PRIMARY, NOW_NS) is not None
    assert b.fix(gps(50_000_000), PRIMARY, NOW_NS) is None  # the same message again
    assert b.fix(gps(49_000_000), PRIMARY, NOW_NS) is None  # older
    assert b.fix(gps(1_000), PRIMARY, NOW_NS) is not None  # 50 s back: the autopilot rebooted
    assert dict(b.counters.dropped) == {"duplicate": 1, "out_of_order": 1}


def test_sigmas_from_the_accuracies_else_the_dops_else_absent() -> None:
    b = FixBoundary(FixLimits(uere_m=5.0))
    g = b.fix(gps(1, h_acc=300, v_acc=500), PRIMARY, NOW_NS)
    assert (g.horizontal_sigma_m, g.vertical_sigma_m) == (0.3, 0.5)
    g = b.fix(gps(2, h_acc=0, v_acc=0, eph=120, epv=200), PRIMARY, NOW_NS)  # not reported: the DOPs
    assert g.horizontal_sigma_m == pytest.approx(1.2 * 5.0 / math.sqrt(2)) and g.vertical_sigma_m == 10.0
    g = b.fix(gps(3, h_acc=0, v_acc=0, eph=0xFFFF, epv=0xFFFF), PRIMARY, NOW_NS)
    assert not g.HasField("horizontal_sigma_m") and not g.HasField("vertical_sigma_m")
    g = b.fix(gps(4, h_acc=0xFFFFFFFF, v_acc=0, eph=0xFFFF, epv=0xFFFF), PRIMARY, NOW_NS)
    assert not g.HasField("horizontal_sigma_m")  # 4294 km is no accuracy


def test_a_mavlink1_frame_without_the_extensions_still_gives_a_fix() -> None:
    old = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = ENC.gps_raw_int_encode(7, 3, 327767000, 350231000, 245000, 90, 150, 0, 0xFFFF, 9).pack(
        old, force_mavlink1=True
    )
    msg = mavlink.MAVLink(None).decode(bytearray(frame))
    g = FixBoundary(FixLimits(uere_m=5.0)).fix(msg, PRIMARY, NOW_NS)
    assert g is not None and g.horizontal_sigma_m == pytest.approx(0.9 * 5.0 / math.sqrt(2))


def test_gps2_stands_by_while_gps1_fixes_and_takes_over_when_it_stops() -> None:
    b = FixBoundary(FixLimits(failover_s=1.5))
    assert b.fix(gps(1_000_000), PRIMARY, NOW_NS) is not None
    assert b.fix(gps(1_000_000, north_m=0.05), SECONDARY, NOW_NS + 200_000_000) is None
    assert b.counters.dropped["standby_receiver"] == 1
    g = b.fix(gps(3_000_000, north_m=1.0), SECONDARY, NOW_NS + 2_000_000_000)  # GPS1 silent 2 s
    assert g is not None and g.north_m == pytest.approx(1.0, abs=0.012)


def test_the_autopilot_attitude_fills_a_fix_while_fresh() -> None:
    b = FixBoundary(FixLimits(), attitude_fresh_s=1.0)
    att = ENC.attitude_encode(10, 0.1, -0.2, -math.pi / 2, 0, 0, 0)
    b.attitude(att, NOW_NS)
    g = b.fix(gps(1), PRIMARY, NOW_NS + 500_000_000)
    assert (g.roll_deg, g.pitch_deg, g.heading_deg) == pytest.approx((5.7296, -11.459, 270.0), abs=1e-3)
    g = b.fix(gps(2), PRIMARY, NOW_NS + 2_000_000_000)
    assert (g.roll_deg, g.heading_deg) == (0.0, 0.0)
    b.attitude(ENC.attitude_encode(11, math.nan, 0, 0, 0, 0, 0), NOW_NS)
    assert b.counters.dropped["attitude_out_of_range"] == 1


def estimate(epoch: int = 0, end_ns: int = NOW_NS, **fields: object) -> PositionEstimate:
    values: dict[str, object] = {
        "drone_id": DRONE,
        "epoch": epoch,
        "window_end_ns": end_ns,
        "north_m": 10.0,
        "east_m": -4.0,
        "down_m": 0.5,
        "position_sigma_m": Vector3(x=2.0, y=3.0, z=0.4),
        "position_cov_ne_m2": 1.5,
        "reset_counter": 2,
        **fields,
    }
    return PositionEstimate(**values)


def test_an_estimate_maps_onto_the_local_ned_pose_and_its_covariance() -> None:
    b = EstimateBoundary(DRONE, EstimateLimits(), quality_reference_m=1.0)
    pose = b.pose(estimate().SerializeToString(), NOW_NS + 3_000_000)
    assert pose is not None
    assert (pose.time_usec, pose.north_m, pose.east_m, pose.down_m) == (NOW_NS // 1000, 10.0, -4.0, 0.5)
    cov = pose.covariance
    assert (cov[0], cov[1], cov[6], cov[11]) == (4.0, 1.5, 9.0, pytest.approx(0.16))
    assert all(math.isnan(cov[urt_index(k, k)]) for k in (3, 4, 5))  # attitude unknown
    others = [v for i, v in enumerate(cov) if i not in (0, 1, 6, 11, 15, 18, 20)]
    assert others == [0.0] * 14
    assert pose.quality == round(100 / math.sqrt((4 + 9) / 2)) and pose.reset_counter == 2


def test_quality_and_an_estimate_without_uncertainty() -> None:
    assert quality_of(pose_covariance(estimate(position_sigma_m=Vector3(x=0.5, y=0.5, z=1))), 1.0) == 100
    assert quality_of(pose_covariance(estimate(position_sigma_m=Vector3(x=500, y=500, z=1))), 1.0) == 1
    scalar_path = PositionEstimate(drone_id=DRONE, window_end_ns=NOW_NS)  # no position_sigma_m
    cov = pose_covariance(scalar_path)
    assert math.isnan(cov[0]) and quality_of(cov, 1.0) == 0
    bad_ne = pose_covariance(estimate(position_cov_ne_m2=100.0))  # |rho| > 1: dropped, diagonal kept
    assert bad_ne[1] == 0.0 and bad_ne[0] == 4.0


def test_the_estimate_boundary_drops_by_reason_and_counts_a_runtime_restart_as_a_reset() -> None:
    b = EstimateBoundary(DRONE, EstimateLimits(max_payload_bytes=512, max_age_s=2.0), 1.0)
    at = NOW_NS + 1_000_000
    cases = [
        (b"\xff" * 600, "oversize"),
        (b"\x0a\xff\xff", "malformed"),
        (b"", "malformed"),
        (estimate(drone_id="other").SerializeToString(), "wrong_drone"),
        (estimate(north_m=math.nan).SerializeToString(), "non_finite"),
        (estimate(east_m=1e9).SerializeToString(), "out_of_range"),
        (estimate(end_ns=NOW_NS - 5_000_000_000).SerializeToString(), "stale"),
    ]
    for payload, reason in cases:
        assert b.pose(payload, at) is None, reason
        assert b.counters.dropped[reason] >= 1
    assert b.pose(estimate(5, NOW_NS).SerializeToString(), at) is not None
    assert b.pose(estimate(5, NOW_NS).SerializeToString(), at) is None
    assert b.pose(estimate(4, NOW_NS - 1000).SerializeToString(), at) is None
    assert (b.counters.dropped["duplicate"], b.counters.dropped["out_of_order"]) == (1, 1)
    restarted = b.pose(estimate(0, NOW_NS + 500_000).SerializeToString(), at)  # epoch 0, later: a restart
    assert restarted is not None and restarted.reset_counter == 3 and b.local_resets == 1
    wrapped = b.pose(estimate(1, NOW_NS + 600_000, reset_counter=255).SerializeToString(), at)
    assert wrapped is not None and wrapped.reset_counter == 0  # MAVLink's uint8


@pytest.mark.parametrize(
    ("text", "kind", "where"),
    [
        ("udpin:0.0.0.0:14540", "udpin", ("0.0.0.0", 14540)),
        ("udp:127.0.0.1:14550", "udpin", ("127.0.0.1", 14550)),
        ("127.0.0.1:14550", "udpin", ("127.0.0.1", 14550)),
        ("udpout:192.168.1.2:14555", "udpout", ("192.168.1.2", 14555)),
        ("tcp:127.0.0.1:5760", "tcp", ("127.0.0.1", 5760)),
        ("tcpin:0.0.0.0:5760", "tcpin", ("0.0.0.0", 5760)),
        ("/dev/ttyACM0,921600", "serial", ("/dev/ttyACM0", 921600)),
        ("/dev/ttyUSB0", "serial", ("/dev/ttyUSB0", 57600)),
    ],
)
def test_connection_strings_as_pymavlink_reads_them(text: str, kind: str, where: tuple) -> None:
    e = parse_connection(text, 57600)
    assert e.kind == kind
    assert ((e.device, e.baud) if kind == "serial" else (e.host, e.port)) == where


@pytest.mark.parametrize("text", ["udpin:14540", "tcp:host:99999", "udpbcast:1.2.3.4:5", "/dev/ttyS0,fast"])
def test_bad_connection_strings_say_what_is_expected(text: str) -> None:
    with pytest.raises(QuadnetError, match="connection"):
        parse_connection(text, 57600)


def test_settings_refuse_ids_out_of_range() -> None:
    with pytest.raises(QuadnetError, match="--system-id"):
        MavlinkSettings(system_id=0)
    with pytest.raises(QuadnetError, match="--output"):
        MavlinkSettings(output="mocap")
    assert DEFAULTS.output == "odometry" and DEFAULTS.component_id == 197


class _Datagrams:
    """A transport stand-in for the framing test: what ``read`` returns is what was queued."""

    def __init__(self) -> None:
        self.queue: list[tuple[bytes, object]] = []
        self.answered: object = None

    def read(self) -> list[tuple[bytes, object]]:
        out, self.queue = self.queue, []
        return out

    def answer(self, address: object) -> None:
        self.answered = address

    def write(self, data: bytes) -> bool:
        return True

    def filenos(self) -> list[int]:
        return []

    def close(self) -> None:
        pass


def _link() -> tuple[Link, _Datagrams]:
    link = Link(MavlinkSettings(connection="udpin:127.0.0.1:1", gps_rate_hz=0))
    fake = _Datagrams()
    link.transport = fake  # type: ignore[assignment]
    return link, fake


def frame(msg: object, system: int = 1, component: int = 1) -> bytes:
    return bytes(msg.pack(mavlink.MAVLink(None, srcSystem=system, srcComponent=component)))  # type: ignore[attr-defined]


HEARTBEAT = ENC.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=300), min_size=1, max_size=8))
def test_garbage_datagrams_never_raise_nor_swallow_the_next_frame(garbage: list[bytes]) -> None:
    """Each datagram parsed on its own: garbage (even an open frame header at its end) never costs the
    autopilot's next GPS_RAW_INT, and is counted."""
    link, fake = _link()
    fake.queue = [(frame(HEARTBEAT), ("127.0.0.1", 9))]
    link.receive()
    assert link.state == "connected"
    fix = frame(gps(5))
    fake.queue = [(g + b"\xfd\x20", ("10.0.0.9", 1)) for g in garbage] + [(fix, ("127.0.0.1", 9))]
    got = link.receive()
    assert [m.get_type() for m in got] == ["GPS_RAW_INT"]
    assert link.bad_data >= len(garbage)
    assert fake.answered == ("127.0.0.1", 9)  # replies go to the autopilot, never to the stranger


def test_the_link_locks_onto_the_first_flight_controller_and_counts_the_rest() -> None:
    link, fake = _link()
    gcs = ENC.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
    fake.queue = [(frame(gcs, 255, 190), None), (frame(HEARTBEAT, 7, 1), None), (frame(gps(1), 9, 1), None)]
    assert link.receive() == []
    assert link.autopilot == (7, 1) and link.autopilot_kind == "px4" and link.foreign == 2
    fake.queue = [(frame(gps(2), 7, 1), None), (frame(gps(3), 7, 2), None)]
    assert [m.get_srcSystem() for m in link.receive()] == [7] and link.foreign == 3


def test_help_through_the_entry_point_says_the_connection_strings() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "quadnet.runtime.cli", "mavlink", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    for needle in ("udpin:0.0.0.0:14540", "tcp:HOST:PORT", "/dev/ttyACM0,921600", "--output", "--system-id"):
        assert needle in result.stdout
    assert "``" not in result.stdout


def test_without_the_extra_it_says_which_one_in_one_line() -> None:
    code = (
        "import sys\nsys.modules['pymavlink'] = None\nfrom quadnet.runtime.cli import main\n"
        "sys.exit(main(['mavlink', 'udpin:127.0.0.1:14540']))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2
    assert result.stderr.splitlines() == [
        "runtime: error: runtime mavlink needs the mavlink extra (pymavlink is not installed): "
        "pip install '.[mavlink]'"
    ]
