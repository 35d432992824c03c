"""The DOT protocol codec (quadnet.runtime.bridge.protocol) against the specification: payloads packed with
struct from known values, the message service's own example byte strings (XD0506P rev C 5.2-5.4, rev F 5.3),
the checksum rule, device control/info/report, and quaternion -> Euler against the sensors' own Euler output
in data/xsens."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from quadnet.runtime.bridge import protocol as P
from quadnet.runtime.core.errors import QuadnetError

ROOT = Path(__file__).resolve().parents[1]
XSENS = ROOT / "data" / "xsens" / "20220707_111109.mcap"

QUAT = (0.5, -0.5, 0.25, math.sqrt(1 - 0.25 - 0.25 - 0.0625))
ACC = (-0.875, 0.375, 9.8125)  # exact in float32
GYR = (12.5, -3.25, 0.0625)


def test_custom_mode_5_decodes_timestamp_quaternion_acc_gyr() -> None:
    data = struct.pack("<I10f", 4_000_000_123, *QUAT, *ACC, *GYR)
    assert len(data) == P.CUSTOM_MODE_5.size_bytes == 44
    t, q, acc, gyr = P.decode_custom5(data)
    assert t == 4_000_000_123
    assert q == pytest.approx(QUAT, abs=1e-7) and acc == ACC and gyr == GYR
    padded = data + bytes(63 - 44)  # 3.2: unused bytes of the 63-byte characteristic are 0x00
    assert P.decode_custom5(bytearray(padded)) == P.decode_custom5(data)
    with pytest.raises(P.Truncated, match="44 bytes, got 20"):
        P.decode_custom5(data[:20])  # what a link without an MTU exchange delivers


def test_rate_quantities_decode_acc_gyr() -> None:
    data = struct.pack("<I6f", 17, *ACC, *GYR)
    assert len(data) == P.RATE_QUANTITIES.size_bytes == 28
    assert P.decode_rate(data) == (17, ACC, GYR)
    assert P.decode_rate(data + bytes(12)) == (17, ACC, GYR)  # padded to the medium characteristic's 40
    with pytest.raises(P.Truncated):
        P.decode_rate(data[:27])


def test_payload_modes_characteristics_and_the_mtu_they_need() -> None:
    assert (P.CUSTOM_MODE_5.mode_id, P.CUSTOM_MODE_5.characteristic) == (26, P.LONG_PAYLOAD)
    assert (P.RATE_QUANTITIES.mode_id, P.RATE_QUANTITIES.characteristic) == (21, P.MEDIUM_PAYLOAD)
    assert P.uuid(P.LONG_PAYLOAD) == "15172002-4947-11e9-8646-d663bd873d93"
    assert P.payload_for_mtu(P.CUSTOM_MODE_5, 247) is P.CUSTOM_MODE_5
    assert P.payload_for_mtu(P.CUSTOM_MODE_5, 47) is P.CUSTOM_MODE_5
    assert P.payload_for_mtu(P.CUSTOM_MODE_5, 46) is P.RATE_QUANTITIES
    assert P.payload_for_mtu(P.CUSTOM_MODE_5, 31) is P.RATE_QUANTITIES
    assert P.payload_for_mtu(P.CUSTOM_MODE_5, 23) is None  # no mode of <= 20 bytes has acc and gyr
    assert P.measurement_control(True, 26) == b"\x01\x01\x1a"
    assert P.measurement_control(False, 26) == b"\x01\x00\x1a"
    assert P.parse_measurement_state(b"\x01\x01\x1a") == (True, 26)
    with pytest.raises(P.ProtocolError):
        P.parse_measurement_state(b"\x02\x01\x1a")


# The specification's own examples (rev C 5.2.1, 5.3.1, 5.4.1; rev F 5.3.1 for the other root MAC).
SPEC_MESSAGES = {
    "GetSyncStatus": "020108F5",
    "SyncStatus unsynced": "02025109A2",
    "SyncStatus synced": "02025104A7",
    "StartSync D4:22:CD:AA:BB:CC": "020701CCBBAACD22D402",
    "StartSync D4:CA:6E:F1:69:3D (rev F)": "0207013D69F16ECAD453",
    "Acknowledge success": "02020300F9",
    "StopSync": "020102FB",
    "StopSyncResult": "02025000AC",
    "recording GetState": "010102FC",
    "recording Acknowledge": "0103010602F3",
    "RevertToFactorySettings": "030104F8",
    "revert Acknowledge": "03080000000000000000F5",
}


@pytest.mark.parametrize("name", list(SPEC_MESSAGES))
def test_every_spec_message_checks_out(name: str) -> None:
    raw = bytes.fromhex(SPEC_MESSAGES[name])
    assert sum(raw) % 256 == 0  # 5.1: all bytes, the checksum included, sum to 0
    mid, data = P.parse_message(raw)
    assert P.frame(mid, data) == raw  # the builder makes the same bytes, checksum included
    assert P.checksum(raw[:-1]) == raw[-1]


def test_the_bridge_builds_the_spec_sync_commands() -> None:
    assert P.GET_SYNC_STATUS.hex().upper() == SPEC_MESSAGES["GetSyncStatus"]
    assert P.STOP_SYNC.hex().upper() == SPEC_MESSAGES["StopSync"]
    assert P.start_sync("D4:22:CD:AA:BB:CC").hex().upper() == SPEC_MESSAGES["StartSync D4:22:CD:AA:BB:CC"]
    assert (
        P.start_sync("d4:ca:6e:f1:69:3d").hex().upper()
        == SPEC_MESSAGES["StartSync D4:CA:6E:F1:69:3D (rev F)"]
    )


def test_sync_answers_parse() -> None:
    synced = P.parse_sync(bytes.fromhex(SPEC_MESSAGES["SyncStatus synced"]))
    unsynced = P.parse_sync(bytes.fromhex(SPEC_MESSAGES["SyncStatus unsynced"]))
    assert (synced.kind, synced.ok, unsynced.ok) == ("status", True, False)
    ack = P.parse_sync(bytes.fromhex(SPEC_MESSAGES["Acknowledge success"]) + bytes(155))  # a 160-byte read
    assert (ack.kind, ack.ok, ack.describe()) == ("ack", True, "success")
    stop = P.parse_sync(bytes.fromhex(SPEC_MESSAGES["StopSyncResult"]))
    assert (stop.kind, stop.ok) == ("stop_result", True)
    # Table 30's failures, in the example's short form and in 5.3.3's long form (result, control SyID+DATA).
    for result, name in (
        (0x05, "not enough samples"),
        (0x07, "skew too large"),
        (0x08, "starting timing error"),
        (0x09, "unstarted"),
    ):
        short = bytes((2, 2, 3, result, (-(2 + 2 + 3 + result)) & 0xFF))
        long = P.frame(2, bytes((3, result, 1)) + bytes.fromhex("CCBBAACD22D4"))
        for raw in (short, long):
            a = P.parse_sync(raw)
            assert (a.kind, a.ok, a.describe()) == ("ack", False, name)
    assert bytes((2, 2, 3, 7, 0xF2)) == P.frame(2, b"\x03\x07")


def test_a_corrupt_message_is_refused() -> None:
    raw = bytearray.fromhex(SPEC_MESSAGES["SyncStatus synced"])
    raw[3] ^= 1
    with pytest.raises(P.ProtocolError, match="checksum"):
        P.parse_sync(raw)
    with pytest.raises(P.ProtocolError):
        P.parse_message(b"\x02\x05\x01")  # LEN says more than there is
    with pytest.raises(P.ProtocolError):
        P.parse_sync(bytes.fromhex(SPEC_MESSAGES["recording GetState"]))  # not a sync message
    with pytest.raises(QuadnetError):
        P.start_sync("D4:22:CD:AA:BB")


def test_device_control_read_modify_write() -> None:
    raw = bytearray(32)
    raw[3], raw[5], raw[7] = 10, 30, 4
    raw[8:12] = b"DOT1"
    struct.pack_into("<H", raw, 24, 120)
    ctl = P.DeviceControl.parse(bytes(raw))
    assert (ctl.output_rate_hz, ctl.filter_profile, ctl.tag) == (120, 0, "DOT1")
    out = ctl.with_rate_and_filter(60, 1)
    assert out[0] == 0x10 | 0x20  # only the output-rate and filter bits: every other field is ignored
    assert struct.unpack_from("<H", out, 24)[0] == 60 and out[26] == 1
    assert out[1:24] == bytes(raw[1:24])  # everything else as read
    with pytest.raises(QuadnetError, match="live-streaming rate"):
        ctl.with_rate_and_filter(120, 0)  # 120 Hz is for recording only
    off = ctl.power_off()
    assert (off[0], off[2]) == (0x02, 0x01)
    with pytest.raises(P.ProtocolError):
        P.DeviceControl.parse(bytes(20))


def test_device_info_report_and_battery() -> None:
    mac = bytes.fromhex("D422CD003EBC")
    data = struct.pack("<6s3BH5BIQ6s", mac[::-1], 2, 6, 0, 2023, 7, 1, 12, 0, 0, 256, 42, b"XS-T02")
    assert len(data) == 34
    info = P.parse_device_info(data)
    assert (info.mac, info.firmware, info.serial, info.product_code) == (
        "D4:22:CD:00:3E:BC",
        "2.6.0",
        42,
        "XS-T02",
    )
    assert P.parse_device_report(bytes((1,)) + bytes(35)).kind == "power_off"
    assert P.parse_device_report(bytes((4,)) + bytes(35)).kind == "power_saving"
    click = P.parse_device_report(bytes((6, 4)) + struct.pack("<I", 123_456) + bytes(30))
    assert (click.kind, click.clicks, click.time_ms) == ("button", 2, 123_456)
    assert P.parse_battery(b"\x57\x01") == (87, True)
    assert P.parse_battery(b"\x05\x00") == (5, False)


def test_advertisement_filter() -> None:
    assert P.is_dot("Movella DOT", {}) and P.is_dot("xsens dot", {}) and P.is_dot(None, {0x0886: b""})
    assert not P.is_dot("Some Watch", {0x004C: b"\x01"})


def _quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Shepperd's method, a construction independent of the Euler formulas."""
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return np.array([w, x, y, z])


def _rotation_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    r, p, y = np.radians([roll, pitch, yaw])
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_quaternion_to_euler_against_the_sensors_own_euler() -> None:
    """The DOT outputs Euler as ZYX roll/pitch/yaw of its orientation quaternion: the bridge's conversion
    gives back the recorded Euler, from float64 quaternions exactly and from float32 ones (as a Custom mode 5
    payload carries them) within the float32 rounding."""
    if not XSENS.is_file():
        pytest.skip(f"{XSENS} is missing")
    from quadnet.runtime.bridge.emulation.world import quat_from_euler_deg
    from quadnet.runtime.flightlog import read_flight

    flight = read_flight(XSENS)
    worst64 = worst32 = 0.0
    for imu in flight.imus.values():
        euler = imu.euler_deg[::97]
        quats = quat_from_euler_deg(euler)  # what the fake DOTs send
        for e, q in zip(euler, quats, strict=True):
            ref = _quat_from_matrix(_rotation_zyx(*e))
            assert min(np.abs(ref - q).max(), np.abs(ref + q).max()) < 1e-12
            got = np.array(P.quat_to_euler_deg(*q))
            diff = (got - e + 180) % 360 - 180
            worst64 = max(worst64, float(np.abs(diff).max()))
            q32 = np.array(struct.unpack("<4f", struct.pack("<4f", *q)), np.float64)
            diff32 = (np.array(P.quat_to_euler_deg(*q32)) - e + 180) % 360 - 180
            worst32 = max(worst32, float(np.abs(diff32).max()))
    assert worst64 < 1e-9
    assert worst32 < 2e-3  # the recorded pitch stays far from +-90 deg, where yaw and roll lose precision
