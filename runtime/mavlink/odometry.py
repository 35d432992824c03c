"""The estimate boundary and the mapping out: a PositionEstimate from Zenoh -> ODOMETRY (or
VISION_POSITION_ESTIMATE).

In (a hostile network, as every input): the payload's size, that it parses, its drone id, finite positions
within bounds, its age (an estimate whose window ended seconds ago is history), and its epoch order (the
same epoch again: ``duplicate``; an older one: ``out_of_order``, unless the runtime restarted (epoch back to
0), which is a reset of the position: the reset counter the autopilot sees is bumped).

Out, in the autopilot's local frame (MAV_FRAME_LOCAL_NED: x north, y east, z down, metres, from home):
``time_usec`` the epoch's window end (UNIX us, the time base this process answers TIMESYNC in), the pose
covariance's position block from the filter's (``position_sigma_m`` squared on the diagonal,
``position_cov_ne_m2`` north-east), attitude unknown (q NaN, its variances NaN: the autopilot has its own),
velocity unknown (child frame MAV_FRAME_BODY_FRD, NaN), ``reset_counter`` the estimate's re-anchors plus
this process's own resets, modulo 256, and ``quality`` 100 * reference / horizontal 1-sigma (1..100; 0:
the estimate has no uncertainty, as the scalar path).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

from google.protobuf.message import DecodeError

from quadnet.contract.messages_pb2 import PositionEstimate
from quadnet.runtime.mavlink.settings import EstimateLimits

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
ESTIMATE_REASONS = (
    "oversize",
    "malformed",
    "wrong_drone",
    "non_finite",
    "out_of_range",
    "stale",
    "duplicate",
    "out_of_order",
    "no_link",
)
NAN = math.nan
# Upper-right triangle of the 6x6 pose covariance (x, y, z, roll, pitch, yaw), row-major: the index of
# element (i, j), i <= j.
_URT = {(i, j): k for k, (i, j) in enumerate((i, j) for i in range(6) for j in range(i, 6))}


@dataclass
class EstimateCounters:
    received: int = 0
    sent: int = 0
    dropped: collections.Counter[str] = field(default_factory=collections.Counter)


@dataclass(frozen=True)
class Pose:
    """One estimate as the autopilot gets it (SI, NED, the URT covariance)."""

    time_usec: int
    north_m: float
    east_m: float
    down_m: float
    covariance: tuple[float, ...]  # 21 values; covariance[0] NaN: unknown
    quality: int
    reset_counter: int  # 0..255
    source: str  # the estimate's source ("gnss", "dead_reckoning", "initializing", "" before the filter)
    # The epoch's own 1-sigma (north/east from the planar, down from the up axis), m: what one more second
    # of dead reckoning adds at most; NaN without one (the scalar path).
    step_sigma_m: tuple[float, float] = (NAN, NAN)


def urt_index(i: int, j: int) -> int:
    return _URT[(min(i, j), max(i, j))]


def pose_covariance(msg: PositionEstimate) -> tuple[float, ...]:
    """The position block from the estimate; orientation unknown (NaN) and no cross terms with it."""
    cov = [0.0] * 21
    s = msg.position_sigma_m
    sigmas = (s.x, s.y, s.z)
    if not msg.HasField("position_sigma_m") or not all(math.isfinite(v) and v > 0 for v in sigmas):
        cov[0] = NAN  # MAVLink: unknown covariance
        return tuple(cov)
    for axis, sigma in enumerate(sigmas):
        cov[urt_index(axis, axis)] = sigma * sigma
    if msg.HasField("position_cov_ne_m2"):
        ne = msg.position_cov_ne_m2
        # A covariance is no covariance unless |rho| <= 1.
        if math.isfinite(ne) and abs(ne) <= s.x * s.y:
            cov[urt_index(0, 1)] = ne
    for axis in (3, 4, 5):
        cov[urt_index(axis, axis)] = NAN
    return tuple(cov)


def quality_of(covariance: tuple[float, ...], reference_m: float) -> int:
    """ODOMETRY.quality: 100 * reference / horizontal 1-sigma, within 1..100; 0 (unknown) without one."""
    nn, ee = covariance[urt_index(0, 0)], covariance[urt_index(1, 1)]
    if not (math.isfinite(nn) and math.isfinite(ee)):
        return 0
    sigma_h = math.sqrt((nn + ee) / 2.0)
    if sigma_h <= reference_m:
        return 100
    return max(1, min(100, round(100.0 * reference_m / sigma_h)))


class EstimateBoundary:
    """PositionEstimate payloads of one drone in, Poses out (or a drop, counted by one reason)."""

    def __init__(self, drone_id: str, limits: EstimateLimits, quality_reference_m: float) -> None:
        self.drone_id = drone_id
        self.limits = limits
        self.quality_reference_m = quality_reference_m
        self.counters = EstimateCounters()
        self._msg = PositionEstimate()
        self._last: tuple[int, int] | None = None  # (epoch, window_end_ns) of the last accepted
        self.local_resets = 0

    def pose(self, payload: bytes, now_ns: int) -> Pose | None:
        c, lim = self.counters, self.limits
        c.received += 1
        if len(payload) > lim.max_payload_bytes:
            return self._drop("oversize")
        msg = self._msg
        try:
            msg.ParseFromString(payload)
        except DecodeError:
            return self._drop("malformed")
        if not payload or not msg.drone_id:
            return self._drop("malformed")
        if msg.drone_id != self.drone_id:
            return self._drop("wrong_drone")
        n, e, d = msg.north_m, msg.east_m, msg.down_m
        if not math.isfinite(n + e + d):
            return self._drop("non_finite")
        bound = lim.max_position_m
        if not (abs(n) <= bound and abs(e) <= bound and abs(d) <= bound) or msg.window_end_ns >= 1 << 63:
            return self._drop("out_of_range")
        if (
            now_ns - msg.window_end_ns > lim.max_age_s * 1e9
            or msg.window_end_ns - now_ns > lim.max_age_s * 1e9
        ):
            return self._drop("stale")
        epoch, end_ns = msg.epoch, msg.window_end_ns
        if self._last is not None:
            last_epoch, last_end_ns = self._last
            if epoch == last_epoch and end_ns == last_end_ns:
                return self._drop("duplicate")
            if epoch <= last_epoch:
                if end_ns <= last_end_ns:
                    return self._drop("out_of_order")
                # Later in time, an epoch count started over: the runtime restarted from a new origin.
                self.local_resets += 1
        self._last = (epoch, end_ns)
        cov = pose_covariance(msg)
        ds = msg.delta_sigma_m
        step = (math.hypot(ds.x, ds.y), ds.z) if msg.HasField("delta_sigma_m") else (NAN, NAN)
        return Pose(
            time_usec=end_ns // 1000,
            north_m=n,
            east_m=e,
            down_m=d,
            covariance=cov,
            quality=quality_of(cov, self.quality_reference_m),
            reset_counter=(msg.reset_counter + self.local_resets) % 256,
            source=msg.source,
            step_sigma_m=step if all(math.isfinite(v) and 0 <= v < 1e3 for v in step) else (NAN, NAN),
        )

    def _drop(self, reason: str) -> None:
        self.counters.dropped[reason] += 1
        return None


class Propagator:
    """Poses between epochs, at the rate the autopilots' external-navigation fusion needs (PX4's EKF2 starts
    fusing only samples under 0.2 s apart and stops after 0.4 s without one; ArduPilot asks for 4 Hz and
    more): the last epoch's position moved on by its velocity over the last epoch, its variance grown by the
    epoch's own per-second variance. Only with a velocity (two epochs of one reset counter, under 2 s
    apart), and never past ``max_hold_s`` after the last epoch: a runtime that stopped is a silence the
    autopilot notices, not a trajectory made up."""

    def __init__(self, max_hold_s: float = 1.5, reference_m: float = 1.0) -> None:
        self.max_hold_s = max_hold_s
        self.reference_m = reference_m
        self._last: Pose | None = None
        self._velocity: tuple[float, float, float] | None = None

    @property
    def last(self) -> Pose | None:
        return self._last

    def update(self, pose: Pose) -> None:
        last, self._last = self._last, pose
        self._velocity = None
        if last is None or last.reset_counter != pose.reset_counter:
            return
        dt_s = (pose.time_usec - last.time_usec) / 1e6
        if 0.05 <= dt_s <= 2.0:
            self._velocity = (
                (pose.north_m - last.north_m) / dt_s,
                (pose.east_m - last.east_m) / dt_s,
                (pose.down_m - last.down_m) / dt_s,
            )

    def at(self, time_usec: int) -> Pose | None:
        last, v = self._last, self._velocity
        if last is None or v is None:
            return None
        dt_s = (time_usec - last.time_usec) / 1e6
        if not 0 < dt_s <= self.max_hold_s:
            return None
        cov = list(last.covariance)
        if math.isfinite(cov[0]):
            h, z = (0.0 if not math.isfinite(s) else (s * dt_s) ** 2 for s in last.step_sigma_m)
            cov[urt_index(0, 0)] += h
            cov[urt_index(1, 1)] += h
            cov[urt_index(2, 2)] += z
        return Pose(
            time_usec=time_usec,
            north_m=last.north_m + v[0] * dt_s,
            east_m=last.east_m + v[1] * dt_s,
            down_m=last.down_m + v[2] * dt_s,
            covariance=tuple(cov),
            quality=quality_of(tuple(cov), self.reference_m),
            reset_counter=last.reset_counter,
            source=last.source,
            step_sigma_m=last.step_sigma_m,
        )
