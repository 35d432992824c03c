"""Heading per epoch, NED convention (degrees clockwise from north).

The sensors' yaw angles are ENU (counter-clockwise about up, DATA.md), and each Xsens DOT has its own
heading reference: their yaws differ by 30-60 deg. So each sensor's yaw is taken relative to its own yaw
at start, turned into a heading change (heading change = -(yaw change)), and the sensors are combined by a
circular mean: raw yaw angles are never averaged.

- ``SensorHeading``: the sensors' own orientation (``euler_deg`` yaw or ``quat``).
- ``AhrsHeading``: an imufusion AHRS per sensor on gyro + accelerometer (no magnetometer), same combination.

Both give a heading *relative to the start*; ``quadnet.runtime.edge.navigation`` aligns it to the truth's
course over the first seconds, or to ``reference_deg`` (the sensors' own magnetic heading at start) when there
is no truth.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from quadnet.runtime.core.flight import ImuArrays

GRAVITY_MPS2 = 9.80665


def wrap_deg(angle_deg: float) -> float:
    """Angle in [0, 360)."""
    wrapped = math.fmod(angle_deg, 360.0)
    return wrapped + 360.0 if wrapped < 0 else wrapped


def circular_mean_deg(angles_deg: np.ndarray | list[float]) -> float:
    """Mean direction of angles in degrees (NaNs ignored), in (-180, 180]; NaN when nothing is left or the
    angles cancel out."""
    a = np.radians(np.asarray(angles_deg, np.float64))
    a = a[np.isfinite(a)]
    if a.size == 0:
        return math.nan
    s, c = float(np.sin(a).sum()), float(np.cos(a).sum())  # the methods: np.sum's wrapper costs a third
    if math.hypot(s, c) < 1e-9 * a.size:
        return math.nan
    return math.degrees(math.atan2(s, c))


def yaw_from_quat_deg(w: float, x: float, y: float, z: float) -> float:
    """Yaw (rotation about the up axis, counter-clockwise) of a w-x-y-z quaternion, degrees."""
    return math.degrees(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def tilt_quaternion(acc: np.ndarray) -> np.ndarray:
    """w-x-y-z quaternion with the roll and pitch that make ``acc`` (specific force, z up when level) point
    up, and zero yaw."""
    ax, ay, az = (float(v) for v in acc)
    roll = math.atan2(ay, az)
    pitch = math.atan2(-ax, math.hypot(ay, az))
    cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    return np.array([cr * cp, sr * cp, cr * sp, -sr * sp])


@dataclass(frozen=True)
class YawSums:
    """One sensor's yaws in a window as circular sums of -yaw (radians): sum of sin, sum of cos, count, and
    the first finite yaw (deg). Built while the window fills, they give the window's heading without its
    yaws: the mean of (yaw0 - yaw) is yaw0 plus the mean of -yaw, whatever the sensor's start yaw0."""

    sin: float
    cos: float
    n: int
    first_deg: float  # NaN when the window has no finite yaw

    def extend(self, yaw_deg: Sequence[float]) -> YawSums:
        """These sums with a few more yaws (plain floats: cheaper than numpy for a few)."""
        s, c, n, first = self.sin, self.cos, self.n, self.first_deg
        for y in yaw_deg:
            if math.isfinite(y):
                r = math.radians(-y)
                s += math.sin(r)
                c += math.cos(r)
                n += 1
                if n == 1:
                    first = y
        return YawSums(s, c, n, first)


def yaw_sums(yaw_deg: np.ndarray) -> YawSums:
    """The ``YawSums`` of a window's yaws (NaN: no orientation in that sample)."""
    y = np.asarray(yaw_deg, np.float64)
    y = y[np.isfinite(y)]
    if y.size == 0:
        return YawSums(0.0, 0.0, 0, math.nan)
    a = np.radians(-y)
    return YawSums(float(np.sin(a).sum()), float(np.cos(a).sum()), int(y.size), float(y[0]))


def imu_yaw_deg(imu: ImuArrays) -> np.ndarray:
    """Each sample's ENU yaw (deg) as the runtime's decoder reads it (``quadnet.runtime.edge.codec``): the
    Euler angles' where the sample carries them, else its quaternion's, else NaN."""
    yaw = np.full(len(imu), np.nan)
    if imu.quat is not None:
        w, x, y, z = (np.asarray(imu.quat, np.float64)[:, i] for i in range(4))
        yaw = np.degrees(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
    if imu.euler_deg is not None:
        euler = np.asarray(imu.euler_deg, np.float64)
        yaw = np.where(np.all(np.isfinite(euler), axis=1), euler[:, 2], yaw)
    return yaw


def _mean_deg(s: float, c: float, n: int) -> float:
    return math.nan if math.hypot(s, c) < 1e-9 * n else math.degrees(math.atan2(s, c))


class SensorHeading:
    """Each sensor's yaw offset removed at its start, then a circular mean over the sensors."""

    def __init__(self) -> None:
        self._yaw0_deg: dict[int, float] = {}
        self.reference_deg: float = math.nan  # the sensors' own NED heading at start (90 - ENU yaw)

    def epoch(self, sums_by_imu: Mapping[int, YawSums]) -> float:
        """Relative heading (deg, NED, 0 = the heading at start) of one epoch from each used IMU's yaw sums;
        NaN when no used IMU carries an orientation. A sensor seen for the first time sets its start yaw."""
        per_imu: dict[int, float] = {}
        newcomers: list[int] = []
        for imu_id in sorted(sums_by_imu):
            sums = sums_by_imu[imu_id]
            if sums.n == 0:
                continue
            if imu_id not in self._yaw0_deg:
                newcomers.append(imu_id)
                continue
            per_imu[imu_id] = self._yaw0_deg[imu_id] + _mean_deg(sums.sin, sums.cos, sums.n)
        consensus = circular_mean_deg(list(per_imu.values())) if per_imu else math.nan
        if newcomers:
            first = not self._yaw0_deg
            for imu_id in newcomers:
                sums = sums_by_imu[imu_id]
                # A sensor that joins late starts at the others' current heading, not at zero.
                self._yaw0_deg[imu_id] = sums.first_deg + (consensus if math.isfinite(consensus) else 0.0)
                per_imu[imu_id] = self._yaw0_deg[imu_id] + _mean_deg(sums.sin, sums.cos, sums.n)
            if first:
                self.reference_deg = circular_mean_deg([90.0 - sums_by_imu[i].first_deg for i in newcomers])
        return circular_mean_deg(list(per_imu.values())) if per_imu else math.nan


class AhrsHeading:
    """One imufusion AHRS per sensor (gyro + accelerometer, no magnetometer); its yaw feeds a
    ``SensorHeading`` for the same offset removal and circular mean."""

    def __init__(self, sample_rate_hz: float) -> None:
        import imufusion  # the runtime's AHRS library; imported only where the AHRS heading is asked for

        self._imufusion = imufusion
        self._sample_rate_hz = sample_rate_hz
        self._filters: dict[int, object] = {}
        self._period_s: dict[int, float] = {}
        self._last_t_s: dict[int, float] = {}
        self.combiner = SensorHeading()

    def _filter(self, imu_id: int):
        ahrs = self._filters.get(imu_id)
        if ahrs is None:
            ahrs = self._imufusion.Ahrs()
            settings = self._imufusion.AhrsSettings(
                sample_rate=self._sample_rate_hz, convention=self._imufusion.CONVENTION_NWU, gain=0.5
            )
            ahrs.set_settings(settings)
            ahrs.set_sample_period(1.0 / self._sample_rate_hz)
            self._filters[imu_id] = ahrs
            self._period_s[imu_id] = 1.0 / self._sample_rate_hz
        return ahrs

    def advance(self, imu_id: int, t_s: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Feed new samples of one IMU (time order, each once); returns the AHRS yaw (deg, counter-clockwise
        about up) after each."""
        ahrs = self._filter(imu_id)
        yaw = np.empty(t_s.size)
        gyr = np.ascontiguousarray(values[:, 3:6])
        acc_g = np.ascontiguousarray(values[:, 0:3]) / GRAVITY_MPS2
        last = self._last_t_s.get(imu_id)
        if last is None and t_s.size:
            # Start level with gravity, not through imufusion's start-up phase, which holds the yaw still
            # for its first seconds and would lose the first epochs' turns.
            ahrs.set_quaternion(tilt_quaternion(acc_g[0]))
            ahrs.skip_startup()
        for j in range(t_s.size):
            if last is not None:
                # Irregular or missing samples: integrate over the real step, but not across a long silence.
                dt = min(max(float(t_s[j]) - last, 1e-4), 0.1)
                if abs(dt - self._period_s[imu_id]) > 1e-3 * self._period_s[imu_id]:
                    ahrs.set_sample_period(dt)
                    self._period_s[imu_id] = dt
            ahrs.update_no_magnetometer(gyr[j], acc_g[j])
            q = ahrs.get_quaternion()
            yaw[j] = yaw_from_quat_deg(float(q[0]), float(q[1]), float(q[2]), float(q[3]))
            last = float(t_s[j])
        if last is not None:
            self._last_t_s[imu_id] = last
        return yaw

    def epoch(self, yaw_by_imu: Mapping[int, np.ndarray]) -> float:
        """The relative heading of one epoch from each used IMU's AHRS yaws inside the window."""
        return self.combiner.epoch({i: yaw_sums(y) for i, y in yaw_by_imu.items()})
