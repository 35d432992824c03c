"""Straight-line strapdown INS baseline (the paper's Tables 1-2): integrate one IMU, or several averaged,
and compare the position with the truth.

Mechanization, in a local-level ENU frame (the Xsens DOT's own navigation frame; its body frame is x
forward, y left, z up, and its Euler angles compose as Rz(yaw) Ry(pitch) Rx(roll), body to navigation):
- the sensors are first aligned in time: in the StraightLine flights the four files are offset from each
  other by 4-13 samples, so each IMU's lag behind the lowest-id IMU is found by cross-correlating the
  gyro (all three axes) and its clock shifted by that lag, then the averaged IMU is the per-sample mean of
  the aligned acc and gyro;
- initial roll and pitch from the sensors' own Euler angles (mean over the IMUs; levelling from the
  accelerometers where a log has no Euler angles); initial yaw from the truth compass heading (the sensors
  are mounted along the drone's axes, but each one's own yaw reference is 30-60 deg off), or the first
  IMU's own yaw with ``yaw_source="sensor"``;
- initial position and velocity from the truth at the start (velocity by a 0.2 s central difference);
- attitude by integrating the gyro (first-order rotation-vector update per sample, Earth rate ignored:
  15 deg/h is far below these sensors' bias); velocity and position by trapezoidal integration of the
  rotated specific force plus gravity (normal gravity at the flights' latitude).
The truth is read at IMU time minus ``imu_to_truth_offset_s``, as the epoch labels are.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog, TruthArrays
from quadnet.runtime.core.labels import select_imus
from quadnet.runtime.core.timebase import imu_times_s, truth_times_s

# Somigliana normal gravity at 32.8 deg N (Haifa, where the flights were made), at ~10 m above sea level.
GRAVITY_MPS2 = 9.7955


@dataclass(frozen=True)
class InsSettings:
    gravity_mps2: float = GRAVITY_MPS2
    yaw_source: str = "truth"  # "truth" (compass heading at start) or "sensor" (the first IMU's own yaw)
    max_lag_samples: int = 30  # inter-IMU alignment search, +-0.25 s at 120 Hz
    velocity_window_s: float = 0.2  # (north, east) velocity at start: central difference of the truth
    vertical_window_s: float = 2.0  # the same for down where the truth has no velocity (0.1 m height steps)

    def __post_init__(self) -> None:
        if self.yaw_source not in ("truth", "sensor"):
            raise QuadnetError(f"yaw_source must be 'truth' or 'sensor', got {self.yaw_source!r}")
        if not (
            self.gravity_mps2 > 0
            and self.max_lag_samples >= 0
            and self.velocity_window_s > 0
            and self.vertical_window_s > 0
        ):
            raise QuadnetError(f"invalid INS settings {self}")


DEFAULT_INS = InsSettings()


@dataclass(frozen=True)
class InsResult:
    """An INS run against the truth: position in NED metres from the flight origin, at the IMU samples."""

    flight: str
    imu_ids: tuple[int, ...]
    lags_samples: dict[int, int]  # IMU id -> lag behind the lowest id (0 for that one)
    t_s: np.ndarray  # [n] common time base
    position_ned_m: np.ndarray  # [n, 3]
    truth_ned_m: np.ndarray  # [n, 3]
    error_m: np.ndarray  # [n] 3-D position error
    rmse_m: float  # RMS of the 3-D error over the samples
    rmse_horizontal_m: float
    final_error_m: float
    max_error_m: float

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])


def imu_lag_samples(
    t_ref: np.ndarray, gyr_ref: np.ndarray, t: np.ndarray, gyr: np.ndarray, max_lag: int, rate_hz: float
) -> int:
    """Lag (samples at ``rate_hz``) of one IMU behind the reference on the common time base: the shift L
    maximising the summed per-axis correlation of gyr(t + L / rate) with gyr_ref(t)."""
    keep = slice(max_lag, len(t_ref) - max_lag)
    ref = np.asarray(gyr_ref, np.float64)[keep]
    if len(ref) < 10:
        raise QuadnetError(f"too few samples ({len(t_ref)}) to align IMUs within +-{max_lag} samples")

    def score(lag: int) -> float:
        at = t_ref[keep] + lag / rate_hz
        return float(sum(np.corrcoef(ref[:, a], np.interp(at, t, gyr[:, a]))[0, 1] for a in range(3)))

    return max(range(-max_lag, max_lag + 1), key=score)


def _euler_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    r, p, y = np.radians([roll_deg, pitch_deg, yaw_deg])
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def _rotation_increments(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for each row of ``rotvec`` [n, 3] (rad): [n, 3, 3]."""
    theta = np.linalg.norm(rotvec, axis=1)
    k = np.zeros((len(rotvec), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -rotvec[:, 2], rotvec[:, 1], -rotvec[:, 0]
    k -= np.transpose(k, (0, 2, 1))
    small = theta < 1e-12
    s = np.where(small, 1.0, np.sin(theta) / np.where(small, 1.0, theta))
    c = np.where(small, 0.5, (1 - np.cos(theta)) / np.where(small, 1.0, theta) ** 2)
    return np.eye(3) + s[:, None, None] * k + c[:, None, None] * (k @ k)


def _ned_to_enu(v: np.ndarray) -> np.ndarray:
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


@dataclass(frozen=True)
class AlignedImus:
    """IMUs aligned on the lowest id's samples and averaged: acc, gyr and the sensors' own Euler angles."""

    t_s: np.ndarray  # [n]
    acc: np.ndarray  # [n, 3] m/s^2
    gyr: np.ndarray  # [n, 3] deg/s
    roll_pitch_deg: np.ndarray | None  # [n, 2] mean over the IMUs; None when a log has no Euler angles
    yaw_deg: np.ndarray | None  # [n] the lowest id's own yaw (raw yaws of different sensors never average)
    lags_samples: dict[int, int]


def align_imus(flight: FlightLog, imu_ids: Sequence[int], max_lag_samples: int) -> AlignedImus:
    """Shift every IMU by its gyro-correlation lag behind the lowest id and average them per sample."""
    ids = select_imus(flight, imu_ids)
    times = imu_times_s(flight)
    t = times[ids[0]]
    rate_hz = (len(t) - 1) / (t[-1] - t[0])
    gyr = {k: np.asarray(flight.imus[k].gyr, np.float64) for k in ids}
    lags = {k: imu_lag_samples(t, gyr[ids[0]], times[k], gyr[k], max_lag_samples, rate_hz) for k in ids[1:]}
    lags[ids[0]] = 0

    def mean_aligned(columns: dict[int, np.ndarray]) -> np.ndarray:
        return np.mean(
            [
                np.stack(
                    [np.interp(t, times[k] - lags[k] / rate_hz, v[:, a]) for a in range(v.shape[1])], axis=1
                )
                for k, v in columns.items()
            ],
            axis=0,
        )

    eulers = {k: flight.imus[k].euler_deg for k in ids}
    has_euler = all(e is not None for e in eulers.values())
    return AlignedImus(
        t_s=t,
        acc=mean_aligned({k: np.asarray(flight.imus[k].acc, np.float64) for k in ids}),
        gyr=mean_aligned(gyr),
        roll_pitch_deg=mean_aligned({k: np.asarray(e, np.float64)[:, :2] for k, e in eulers.items()})
        if has_euler
        else None,
        yaw_deg=np.asarray(eulers[ids[0]], np.float64)[:, 2] if has_euler else None,
        lags_samples=dict(sorted(lags.items())),
    )


def strapdown_ins(
    flight: FlightLog, imu_ids: Sequence[int] = (1,), settings: InsSettings = DEFAULT_INS
) -> InsResult:
    """Integrate ``imu_ids`` (aligned and averaged when several) over the flight's span of truth."""
    if flight.truth is None:
        raise QuadnetError(f"{flight.path}: the flight log has no ground truth to start and score the INS")
    imus = align_imus(flight, imu_ids, settings.max_lag_samples)
    t_truth = truth_times_s(flight)
    offset_s = flight.imu_to_truth_offset_s
    inside = np.flatnonzero((imus.t_s - offset_s >= t_truth[0]) & (imus.t_s - offset_s <= t_truth[-1]))
    if inside.size < 2:
        raise QuadnetError(f"{flight.path}: the truth does not overlap the IMU samples")
    t = imus.t_s[inside]
    tr = flight.truth
    truth_ned = np.stack(
        [np.interp(t - offset_s, t_truth, c) for c in (tr.north_m, tr.east_m, tr.down_m)], axis=1
    )
    roll, pitch, yaw = _initial_euler(imus, int(inside[0]), tr, t_truth, t[0] - offset_s, settings)
    v0_ned = _initial_velocity_ned(tr, t_truth, t[0] - offset_s, settings)
    position = _integrate(
        t,
        imus.acc[inside],
        np.radians(imus.gyr[inside]),
        _euler_matrix(roll, pitch, yaw),
        _ned_to_enu(v0_ned),
        _ned_to_enu(truth_ned[0]),
        settings.gravity_mps2,
    )
    position_ned = _ned_to_enu(position)  # the same axis swap maps ENU back to NED
    err = position_ned - truth_ned
    norm = np.linalg.norm(err, axis=1)
    return InsResult(
        flight=flight.name,
        imu_ids=tuple(imus.lags_samples),
        lags_samples=imus.lags_samples,
        t_s=t,
        position_ned_m=position_ned,
        truth_ned_m=truth_ned,
        error_m=norm,
        rmse_m=float(np.sqrt(np.mean(norm**2))),
        rmse_horizontal_m=float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1)))),
        final_error_m=float(norm[-1]),
        max_error_m=float(norm.max()),
    )


def _initial_euler(
    imus: AlignedImus, i: int, truth: TruthArrays, t_truth: np.ndarray, truth_s: float, settings: InsSettings
) -> tuple[float, float, float]:
    """(roll, pitch, ENU yaw) in degrees at IMU sample ``i`` (truth time ``truth_s``)."""
    if imus.roll_pitch_deg is not None:
        roll, pitch = (float(v) for v in imus.roll_pitch_deg[i])
    else:  # levelling: the mean specific force of the first 0.1 s is taken as gravity
        f = imus.acc[i : i + 12].mean(axis=0)
        roll, pitch = (
            float(np.degrees(np.arctan2(f[1], f[2]))),
            float(np.degrees(np.arctan2(-f[0], np.hypot(f[1], f[2])))),
        )
    if settings.yaw_source == "sensor":
        if imus.yaw_deg is None:
            raise QuadnetError("yaw_source='sensor' needs the IMUs' Euler angles, which this log lacks")
        return roll, pitch, float(imus.yaw_deg[i])
    heading = np.asarray(truth.heading_deg, np.float64)
    ok = np.isfinite(heading)
    if ok.sum() < 2:
        raise QuadnetError("yaw_source='truth' needs the truth compass heading, which this log lacks")
    return roll, pitch, 90.0 - float(np.interp(truth_s, t_truth[ok], heading[ok]))  # compass (NED) -> ENU


def _initial_velocity_ned(
    truth: TruthArrays, t_truth: np.ndarray, at_s: float, settings: InsSettings
) -> np.ndarray:
    """Truth velocity at ``at_s``: north and east by a central difference of the positions (one-sided
    at the ends of the truth), down from the truth's own velocity where it has one, since the height
    comes in 0.1 m steps that a short difference turns into metres per second."""

    def rate(values: np.ndarray, window_s: float) -> float:
        lo = max(at_s - window_s / 2, t_truth[0])
        hi = min(at_s + window_s / 2, t_truth[-1])
        return float((np.interp(hi, t_truth, values) - np.interp(lo, t_truth, values)) / (hi - lo))

    north = rate(np.asarray(truth.north_m, np.float64), settings.velocity_window_s)
    east = rate(np.asarray(truth.east_m, np.float64), settings.velocity_window_s)
    v_down = np.asarray(truth.velocity_ned_mps, np.float64)[:, 2]
    ok = np.isfinite(v_down)
    if ok.sum() >= 2:
        down = float(np.interp(at_s, t_truth[ok], v_down[ok]))
    else:
        down = rate(np.asarray(truth.down_m, np.float64), settings.vertical_window_s)
    return np.array([north, east, down])


def _integrate(
    t: np.ndarray,
    acc: np.ndarray,
    gyr_rad: np.ndarray,
    c_nb: np.ndarray,
    v0: np.ndarray,
    p0: np.ndarray,
    g: float,
) -> np.ndarray:
    """ENU position [n, 3] from body specific force and angular rate, trapezoidal in time."""
    dt = np.diff(t)
    increments = _rotation_increments(0.5 * (gyr_rad[1:] + gyr_rad[:-1]) * dt[:, None])
    gravity = np.array([0.0, 0.0, -g])
    f_nav = np.empty_like(acc)
    f_nav[0] = c_nb @ acc[0]
    for i, step in enumerate(increments):
        c_nb = c_nb @ step
        f_nav[i + 1] = c_nb @ acc[i + 1]
    a_nav = f_nav + gravity
    v = np.empty_like(acc)
    v[0] = v0
    v[1:] = v0 + np.cumsum(0.5 * (a_nav[1:] + a_nav[:-1]) * dt[:, None], axis=0)
    p = np.empty_like(acc)
    p[0] = p0
    p[1:] = p0 + np.cumsum(0.5 * (v[1:] + v[:-1]) * dt[:, None], axis=0)
    return p


@dataclass(frozen=True)
class InsRow:
    flight: str
    single_rmse_m: dict[int, float]  # IMU id -> RMSE integrating that IMU alone
    averaged_rmse_m: float  # all IMUs, aligned and averaged
    lags_samples: dict[int, int]
    duration_s: float


@dataclass(frozen=True)
class InsTable:
    rows: tuple[InsRow, ...]
    reference_imu: int  # the "one IMU" column of the paper

    @property
    def mean_single_m(self) -> float:
        """Mean over flights of the reference IMU's RMSE (the paper's one-IMU figure)."""
        return float(np.mean([r.single_rmse_m[self.reference_imu] for r in self.rows]))

    @property
    def mean_single_all_m(self) -> float:
        """Mean over flights and over every single IMU."""
        return float(np.mean([v for r in self.rows for v in r.single_rmse_m.values()]))

    @property
    def mean_averaged_m(self) -> float:
        return float(np.mean([r.averaged_rmse_m for r in self.rows]))


def ins_table(
    flights: Sequence[FlightLog], settings: InsSettings = DEFAULT_INS, reference_imu: int = 1
) -> InsTable:
    """Tables 1-2: every flight integrated with each IMU alone and with all its IMUs averaged."""
    rows = []
    for flight in flights:
        ids = tuple(sorted(flight.imus))
        single = {k: strapdown_ins(flight, (k,), settings).rmse_m for k in ids}
        avg = strapdown_ins(flight, ids, settings)
        rows.append(InsRow(flight.name, single, avg.rmse_m, avg.lags_samples, avg.duration_s))
    return InsTable(tuple(rows), reference_imu)
