"""The GNSS boundary: the autopilot's GPS_RAW_INT / GPS2_RAW -> a GroundTruth fix, or a drop by one reason.

Every field is checked (the link is hostile): the fix type (3D and better are fixes; a 2D fix, no fix, no
GPS are counted ``no_3d_fix`` and never published), latitude, longitude and altitude within the earth and
the flight, the receiver's clock (the same ``time_usec`` again: ``duplicate``; older: ``out_of_order``, unless
much older: the autopilot rebooted), the distance from home, and the accuracies (``h_acc``/``v_acc`` in mm,
else HDOP/VDOP times a range error). Home is the first good fix unless given. A fix is stamped with its
arrival (``timestamp_ns``) and carries no ``sensor_time_us``: the runtime places it on the IMU clock at the
latest IMU sample received before it, as any live fix. Roll, pitch and heading are the autopilot's own
attitude (its latest fresh ATTITUDE), 0 without one.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import Any

from quadnet.contract.messages_pb2 import GroundTruth
from quadnet.runtime.core.frames import GeodeticOrigin
from quadnet.runtime.mavlink.geodesy import ned_of
from quadnet.runtime.mavlink.settings import FixLimits

UINT16_UNKNOWN = 0xFFFF
FIX_REASONS = (
    "no_3d_fix",
    "out_of_range",
    "duplicate",
    "out_of_order",
    "standby_receiver",
    "attitude_out_of_range",
)
PRIMARY, SECONDARY = 1, 2  # GPS_RAW_INT, GPS2_RAW


@dataclass
class FixCounters:
    received: int = 0
    published: int = 0
    dropped: collections.Counter[str] = field(default_factory=collections.Counter)


@dataclass(frozen=True)
class _Attitude:
    roll_deg: float
    pitch_deg: float
    heading_deg: float
    at_ns: int


def _int(msg: Any, name: str, default: int = 0) -> int:
    """A field as pymavlink decoded it (an int for integer fields; a MAVLink 1 frame lacks extensions)."""
    value = getattr(msg, name, default)
    return value if isinstance(value, int) else default


class FixBoundary:
    """One per autopilot link; ``fix`` returns the GroundTruth to publish, or None (counted)."""

    def __init__(self, limits: FixLimits, home: GeodeticOrigin | None = None, attitude_fresh_s: float = 1.0):
        self.limits = limits
        self.home = home
        self.counters = FixCounters()
        self._attitude: _Attitude | None = None
        self._attitude_fresh_ns = int(attitude_fresh_s * 1e9)
        self._last_time_us: dict[int, int] = {}
        self._last_primary_ns: int | None = None

    def attitude(self, msg: Any, now_ns: int) -> None:
        """The autopilot's ATTITUDE (rad): kept for the fixes' roll, pitch and heading."""
        values = (
            getattr(msg, "roll", math.nan),
            getattr(msg, "pitch", math.nan),
            getattr(msg, "yaw", math.nan),
        )
        if not all(isinstance(v, float) and math.isfinite(v) and abs(v) <= 2 * math.pi for v in values):
            self.counters.dropped["attitude_out_of_range"] += 1
            return
        roll, pitch, yaw = (math.degrees(v) for v in values)
        self._attitude = _Attitude(roll, pitch, yaw % 360.0, now_ns)

    def fresh_attitude(self, now_ns: int) -> _Attitude | None:
        a = self._attitude
        return a if a is not None and now_ns - a.at_ns <= self._attitude_fresh_ns else None

    def fix(self, msg: Any, receiver: int, now_ns: int) -> GroundTruth | None:
        c, lim = self.counters, self.limits
        c.received += 1
        fix_type = _int(msg, "fix_type", -1)
        if fix_type > lim.max_fix_type or fix_type < 0:
            return self._drop("out_of_range")
        if fix_type < lim.min_fix_type:
            return self._drop("no_3d_fix")
        lat_e7, lon_e7, alt_mm = _int(msg, "lat"), _int(msg, "lon"), _int(msg, "alt")
        alt_m = alt_mm / 1000.0
        lo, hi = lim.altitude_range_m
        if not (abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000 and lo <= alt_m <= hi):
            return self._drop("out_of_range")
        if lat_e7 == 0 and lon_e7 == 0:  # a receiver's "no position" with a fix type it should not have
            return self._drop("out_of_range")
        time_us = _int(msg, "time_usec")
        last = self._last_time_us.get(receiver)
        if last is not None and time_us <= last:
            if time_us == last:
                return self._drop("duplicate")
            if last - time_us < lim.clock_restart_s * 1e6:
                return self._drop("out_of_order")
        if receiver == SECONDARY and self._last_primary_ns is not None:
            if now_ns - self._last_primary_ns < lim.failover_s * 1e9:
                self._last_time_us[receiver] = time_us
                return self._drop("standby_receiver")
        lat, lon = lat_e7 * 1e-7, lon_e7 * 1e-7
        home = self.home
        if home is None:
            if not -89.0 <= lat <= 89.0:
                return self._drop("out_of_range")  # no local frame at a pole (GeodeticOrigin's own rule)
            home = GeodeticOrigin(lat, lon, alt_m)
        n, e, d = ned_of(home, lat, lon, alt_m)
        if not (math.isfinite(n + e + d) and math.hypot(n, e, d) <= lim.max_distance_m):
            return self._drop("out_of_range")
        self.home = home
        self._last_time_us[receiver] = time_us
        if receiver == PRIMARY:
            self._last_primary_ns = now_ns
        truth = GroundTruth(
            timestamp_ns=now_ns,
            north_m=n,
            east_m=e,
            down_m=d,
            height_m=-d,
            latitude_deg=lat,
            longitude_deg=lon,
            altitude_msl_m=alt_m,
            source_time_ms=time_us // 1000,
        )
        vel = _int(msg, "vel", UINT16_UNKNOWN)
        if vel != UINT16_UNKNOWN:
            truth.speed_mps = vel / 100.0
        attitude = self.fresh_attitude(now_ns)
        if attitude is not None:
            truth.roll_deg, truth.pitch_deg, truth.heading_deg = (
                attitude.roll_deg,
                attitude.pitch_deg,
                attitude.heading_deg,
            )
        h_sigma, v_sigma = self._sigmas(msg)
        if h_sigma is not None:
            truth.horizontal_sigma_m = h_sigma
        if v_sigma is not None:
            truth.vertical_sigma_m = v_sigma
        c.published += 1
        return truth

    def _sigmas(self, msg: Any) -> tuple[float | None, float | None]:
        """1-sigma per horizontal axis and vertical, m: the receiver's own accuracy (h_acc, v_acc, mm; 0 is
        "not reported", as MAVLink 1 frames and older autopilots leave the extensions), else the DOPs (x100)
        times the range error. Absent when neither is known."""
        lim = self.limits
        out: list[float | None] = []
        for acc_name, dop_name, per_axis in (("h_acc", "eph", math.sqrt(0.5)), ("v_acc", "epv", 1.0)):
            acc_mm, dop = _int(msg, acc_name), _int(msg, dop_name, UINT16_UNKNOWN)
            sigma = None
            if 0 < acc_mm <= lim.max_sigma_m * 1000:
                sigma = acc_mm / 1000.0
            elif 0 < dop < UINT16_UNKNOWN:
                sigma = min(dop / 100.0 * lim.uere_m * per_axis, lim.max_sigma_m)
            out.append(sigma)
        return out[0], out[1]

    def _drop(self, reason: str) -> None:
        self.counters.dropped[reason] += 1
        return None
