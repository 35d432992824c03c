"""The Movella/Xsens DOT's BLE protocol: GATT layout, payload decoders, device control/info/report, battery,
heading reset, and the message service (synchronisation). Pure bytes in, values out: no BLE library here.

Source: Movella DOT BLE Service Specification, XD0506P rev C (July 2023), the only revision with Custom
mode 5; the older Xsens DOT BLE Services Specifications (XD0506P rev F, 2021) agree on everything else.
Section numbers below are rev C's. Every field is little-endian (1.3).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from quadnet.runtime.core.errors import QuadnetError

_BASE_UUID = "1517{:04x}-4947-11e9-8646-d663bd873d93"  # 1.1


def uuid(short: int) -> str:
    """The full 128-bit UUID of a DOT service or characteristic from its short id (e.g. 0x2002)."""
    return _BASE_UUID.format(short)


# Characteristics (Tables 2, 5, 12, 20, 22), with their lengths in bytes.
DEVICE_INFO = 0x1001  # 34, read
DEVICE_CONTROL = 0x1002  # 32, read/write
DEVICE_REPORT = 0x1004  # 36, notify
MEASUREMENT_CONTROL = 0x2001  # 3, read/write
LONG_PAYLOAD = 0x2002  # 63, notify: payload modes over 40 bytes
MEDIUM_PAYLOAD = 0x2003  # 40, notify: 21..40 bytes
SHORT_PAYLOAD = 0x2004  # 20, notify: up to 20 bytes
HEADING_CONTROL = 0x2006  # 2, read/write
HEADING_STATUS = 0x2007  # 1, read
BATTERY = 0x3001  # 2, read/notify
MESSAGE_CONTROL = 0x7001  # 160, write
MESSAGE_ACK = 0x7002  # 160, read
MESSAGE_NOTIFY = 0x7003  # 160, notify
PAYLOAD_CHARACTERISTIC_BYTES = {LONG_PAYLOAD: 63, MEDIUM_PAYLOAD: 40, SHORT_PAYLOAD: 20}

COMPANY_ID = 0x0886  # 1.2: Movella Technologies B.V., 2182
ADVERTISED_NAMES = ("Xsens DOT", "Movella DOT")  # Table 4: firmware <= 2.4.0, later
LIVE_RATES_HZ = (1, 4, 10, 12, 15, 20, 30, 60)  # Table 7; 120 Hz is for recording only
FILTER_PROFILES = {"general": 0, "dynamic": 1}  # Table 8
ATT_HEADER_BYTES = 3  # a notification carries at most ATT MTU - 3 bytes
DEFAULT_ATT_MTU = 23  # without an MTU exchange


class ProtocolError(QuadnetError):
    """Bytes from a DOT that do not have the specified layout."""


class Truncated(ProtocolError):
    """A notification shorter than its payload mode: the link's ATT MTU is too small for it."""


# ------------------------------------------------------------------------------------------- payloads


@dataclass(frozen=True)
class PayloadMode:
    """A measurement payload mode (3.1-3.4): id written to 2001, the characteristic it notifies on, size."""

    name: str
    mode_id: int
    characteristic: int
    size_bytes: int
    has_orientation: bool

    @property
    def min_att_mtu(self) -> int:
        return self.size_bytes + ATT_HEADER_BYTES


# The two modes the bridge decodes. Custom mode 5 (3.2, Table 14): timestamp, quaternion w,x,y,z,
# acceleration (specific force in the sensor frame, m/s^2), angular velocity (deg/s): "<I10f". Rate
# quantities (3.3, Table 15): timestamp, acceleration, angular velocity: "<I6f". No mode of 20 bytes or
# less carries acceleration and angular velocity (3.4), so a link without an MTU exchange cannot feed the
# runtime.
CUSTOM_MODE_5 = PayloadMode("custom5", 26, LONG_PAYLOAD, 44, True)
RATE_QUANTITIES = PayloadMode("rate", 21, MEDIUM_PAYLOAD, 28, False)
PAYLOADS = {m.name: m for m in (CUSTOM_MODE_5, RATE_QUANTITIES)}
_CUSTOM5 = struct.Struct("<I10f")
_RATE = struct.Struct("<I6f")

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def decode_custom5(data: bytes | bytearray) -> tuple[int, Quat, Vec3, Vec3]:
    """(SampleTimeFine us, quaternion w,x,y,z, acc m/s^2, gyr deg/s). Bytes past 44 (the zero padding up to
    the characteristic's 63 bytes that 3.2 allows) are ignored."""
    if len(data) < 44:
        raise Truncated(f"a Custom mode 5 notification needs 44 bytes, got {len(data)}")
    v = _CUSTOM5.unpack_from(data)
    return v[0], (v[1], v[2], v[3], v[4]), (v[5], v[6], v[7]), (v[8], v[9], v[10])


def decode_rate(data: bytes | bytearray) -> tuple[int, Vec3, Vec3]:
    """(SampleTimeFine us, acc m/s^2, gyr deg/s) of a rate-quantities notification (padding ignored)."""
    if len(data) < 28:
        raise Truncated(f"a rate-quantities notification needs 28 bytes, got {len(data)}")
    v = _RATE.unpack_from(data)
    return v[0], (v[1], v[2], v[3]), (v[4], v[5], v[6])


def payload_for_mtu(wanted: PayloadMode, att_mtu: int) -> PayloadMode | None:
    """The payload to stream over a link of this ATT MTU: ``wanted`` when it fits, else rate quantities
    when they fit, else None (no mode with acc and gyr fits)."""
    for mode in (wanted, RATE_QUANTITIES):
        if att_mtu >= mode.min_att_mtu:
            return mode
    return None


def measurement_control(start: bool, mode_id: int) -> bytes:
    """2001 (Table 13): type 1 (measurement), action 1 start / 0 stop, payload mode."""
    return bytes((1, 1 if start else 0, mode_id))


def parse_measurement_state(data: bytes | bytearray) -> tuple[bool, int]:
    """2001 read: (measuring, payload mode id)."""
    if len(data) < 3 or data[0] != 1:
        raise ProtocolError(f"measurement control reads {bytes(data).hex()}, expected 01 xx xx")
    return data[1] == 1, data[2]


def quat_to_euler_deg(w: float, x: float, y: float, z: float) -> Vec3:
    """Roll, pitch, yaw in degrees, the ZYX sequence of the DOT's own Euler output (yaw in the ENU frame)."""
    roll = math.degrees(math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)))
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x)))))
    yaw = math.degrees(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
    return roll, pitch, yaw


# ----------------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class DeviceControl:
    """1002 (Table 7), 32 bytes. Byte 0 is a bitmask of the fields a write applies; the others are ignored
    ("set the bit to 0 to ignore"). Rate and filter cannot change once a measurement or a sync started:
    such a write is silently ignored, so only a read-back tells."""

    raw: bytes

    IDENTIFY, POWER_OFF, POWER_SAVING, TAG, OUTPUT_RATE, FILTER = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20

    @classmethod
    def parse(cls, data: bytes | bytearray) -> DeviceControl:
        if len(data) < 32:
            raise ProtocolError(f"device control needs 32 bytes, got {len(data)}")
        return cls(bytes(data[:32]))

    @property
    def output_rate_hz(self) -> int:
        return struct.unpack_from("<H", self.raw, 24)[0]

    @property
    def filter_profile(self) -> int:
        return self.raw[26]

    @property
    def tag(self) -> str:
        return self.raw[8 : 8 + min(self.raw[7], 16)].decode("utf-8", "replace")

    def with_rate_and_filter(self, rate_hz: int, filter_profile: int) -> bytes:
        """Read-modify-write: every field as read, only the rate and filter bits set."""
        if rate_hz not in LIVE_RATES_HZ:
            raise QuadnetError(f"{rate_hz} Hz is not a DOT live-streaming rate {LIVE_RATES_HZ}")
        b = bytearray(self.raw)
        b[0] = self.OUTPUT_RATE | self.FILTER
        struct.pack_into("<H", b, 24, rate_hz)
        b[26] = filter_profile
        return bytes(b)

    def power_off(self) -> bytes:
        """The power-off command: bit b1 of byte 0 and b0 of byte 2 (which overrides byte 2's other bits)."""
        b = bytearray(self.raw)
        b[0], b[2] = self.POWER_OFF, 0x01
        return bytes(b)


@dataclass(frozen=True)
class DeviceInfo:
    mac: str  # "D4:22:CD:00:3E:BC"
    firmware: str  # "2.6.0"
    build: str
    serial: int
    product_code: str  # "XS-T01" (DOT v1) or "XS-T02" (v2)


_DEVICE_INFO = struct.Struct("<6s3BH5BIQ6s")  # Table 6, 34 bytes


def parse_device_info(data: bytes | bytearray) -> DeviceInfo:
    """1001. The MAC is stored little-endian (byte-reversed), like every field."""
    if len(data) < _DEVICE_INFO.size:
        raise ProtocolError(f"device info needs {_DEVICE_INFO.size} bytes, got {len(data)}")
    mac, major, minor, rev, year, month, day, hour, minute, second, _sd, serial, product = (
        _DEVICE_INFO.unpack_from(data)
    )
    return DeviceInfo(
        mac=format_mac(mac[::-1]),
        firmware=f"{major}.{minor}.{rev}",
        build=f"{year:04d}-{month:02d}-{day:02d}T{hour:02d}:{minute:02d}:{second:02d}",
        serial=serial,
        product_code=product.rstrip(b"\0").decode("ascii", "replace"),
    )


def format_mac(octets: bytes) -> str:
    return ":".join(f"{b:02X}" for b in octets)


def mac_octets(mac: str) -> bytes:
    """ "D4:22:CD:00:3E:BC" -> its six bytes, most significant first."""
    try:
        octets = bytes.fromhex(mac.replace(":", "").replace("-", ""))
    except ValueError:
        octets = b""
    if len(octets) != 6:
        raise QuadnetError(f"{mac!r} is not a Bluetooth MAC address like D4:22:CD:00:3E:BC")
    return octets


REPORT_POWER_OFF, REPORT_POWER_SAVING = 1, 4  # 2.3.1, 2.3.2
REPORT_CLICKS = {5: 1, 6: 2, 7: 3}  # 2.3.3: single, double, triple click


@dataclass(frozen=True)
class DeviceReport:
    kind: str  # "power_off" | "power_saving" | "button" | "unknown"
    clicks: int = 0
    time_ms: int = 0  # button: the sensor's local clock (not the synced one)
    code: int = 0


def parse_device_report(data: bytes | bytearray) -> DeviceReport:
    """1004. Power off is sent on a button press over 3 s, on the power-off command, and when the battery
    falls under 2 % (2.3.1): the spec has no separate low-battery report."""
    if not data:
        raise ProtocolError("empty device report")
    code = data[0]
    if code == REPORT_POWER_OFF:
        return DeviceReport("power_off", code=code)
    if code == REPORT_POWER_SAVING:
        return DeviceReport("power_saving", code=code)
    if code in REPORT_CLICKS and len(data) >= 6:
        n = min(data[1], 4)
        return DeviceReport("button", REPORT_CLICKS[code], int.from_bytes(data[2 : 2 + n], "little"), code)
    return DeviceReport("unknown", code=code)


def parse_battery(data: bytes | bytearray) -> tuple[int, bool]:
    """3001 (Table 21): (level %, charging)."""
    if len(data) < 2:
        raise ProtocolError(f"battery needs 2 bytes, got {len(data)}")
    return data[0], data[1] == 1


# 2006 (Table 18) u16: reset the heading, revert it; read: 1 reset, 7 default alignment, 8 default.
HEADING_RESET = struct.pack("<H", 0x0001)
HEADING_REVERT = struct.pack("<H", 0x0007)


# ------------------------------------------------------------------------------------ message service

MID_SYNC = 0x02  # Table 24 (0x01 recording, 0x03 configuration)
SY_START, SY_STOP, SY_ACK, SY_GET_STATUS, SY_STOP_RESULT, SY_STATUS = 0x01, 0x02, 0x03, 0x08, 0x50, 0x51
SYNC_RESULTS = {  # Table 30
    0x00: "success",
    0x05: "not enough samples",
    0x07: "skew too large",
    0x08: "starting timing error",
    0x09: "unstarted",
}
SYNCED, UNSYNCED = 0x04, 0x09  # 5.3.4.2


def checksum(body: bytes) -> int:
    """5.1: all bytes of a message, the checksum included, sum to 0 modulo 256."""
    return -sum(body) & 0xFF


def frame(mid: int, data: bytes) -> bytes:
    """MID LEN DATA CHECKSUM (5.1, Table 23); DATA is at most 157 bytes."""
    if len(data) > 157:
        raise ProtocolError(f"message data is {len(data)} bytes, at most 157")
    body = bytes((mid, len(data))) + data
    return body + bytes((checksum(body),))


def parse_message(buf: bytes | bytearray) -> tuple[int, bytes]:
    """(MID, DATA) of a framed message; bytes after it (a 160-byte acknowledge read) are ignored."""
    if len(buf) < 3 or len(buf) < buf[1] + 3:
        raise ProtocolError(f"short message {bytes(buf[:8]).hex()}")
    message = bytes(buf[: buf[1] + 3])
    if sum(message) & 0xFF:
        raise ProtocolError(f"bad checksum in message {message.hex()}")
    return message[0], message[2:-1]


def start_sync(root_mac: str) -> bytes:
    """StartSync (5.3.2.1): the root's MAC little-endian, i.e. byte-reversed. Any sensor may be the root."""
    return frame(MID_SYNC, bytes((SY_START,)) + mac_octets(root_mac)[::-1])


STOP_SYNC = frame(MID_SYNC, bytes((SY_STOP,)))  # 02 01 02 FB, valid only when synced
GET_SYNC_STATUS = frame(MID_SYNC, bytes((SY_GET_STATUS,)))  # 02 01 08 F5


@dataclass(frozen=True)
class SyncMessage:
    kind: str  # "ack" (7002 read), "status" or "stop_result" (7003 notifications), "other"
    code: int  # ack: the result (Table 30); status: 0x04 synced / 0x09 unsynced; stop_result: 0 ok

    @property
    def ok(self) -> bool:
        return self.code == (SYNCED if self.kind == "status" else 0)

    def describe(self) -> str:
        if self.kind == "ack":
            return SYNC_RESULTS.get(self.code, f"result 0x{self.code:02x}")
        if self.kind == "status":
            return "synced" if self.ok else "not synced"
        return f"{self.kind} 0x{self.code:02x}"


def parse_sync(buf: bytes | bytearray) -> SyncMessage:
    """A synchronisation message read from 7002 or notified on 7003. 5.3.3 says an acknowledge carries the
    control message's SyID and SyDATA after the result, yet the spec's own example is ``02 02 03 00 F9``:
    both forms parse (the result is DATA[1])."""
    mid, data = parse_message(buf)
    if mid != MID_SYNC or len(data) < 2:
        raise ProtocolError(f"not a synchronisation message: {bytes(buf[: len(data) + 3]).hex()}")
    kind = {SY_ACK: "ack", SY_STATUS: "status", SY_STOP_RESULT: "stop_result"}.get(data[0], "other")
    return SyncMessage(kind, data[1])


# ----------------------------------------------------------------------------------------- advertising


def is_dot(name: str | None, manufacturer_data: dict[int, bytes]) -> bool:
    """1.2: Movella's company id in the advertisement, or the DOT's advertised name."""
    lowered = (name or "").lower()
    return COMPANY_ID in manufacturer_data or any(lowered.startswith(n.lower()) for n in ADVERTISED_NAMES)
