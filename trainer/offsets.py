"""IMU-to-truth time offset of a flight, from the attitude that both sides report (pure numpy).

The IMU files and the ground truth of a flight were cut from separate logs, and their clocks differ by a
constant per recording session (DATA.md: up to 0.66 s). The IMUs' own filter and the drone report the
same roll and pitch, so the offset is the lag that best lines the two attitude signals up.

Convention: positive offset = the IMU lags the truth, i.e. an event at truth time tau appears at IMU time
tau + offset, so ``imu(t + offset) ~ truth(t)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from quadnet.runtime.core.errors import QuadnetError

# Axis mapping, measured on the data (Horizontal path 4, zero lag): corr(GT roll, +Euler_X) = 0.97,
# corr(GT pitch, -Euler_Y) = 0.97, and every other pairing below 0.3. The sensor's pitch is the
# drone's with the sign flipped (the DOTs are strapped on so that their y axis points the other way).
IMU_ROLL_SIGN = 1.0  # GT roll = +Euler_X
IMU_PITCH_SIGN = -1.0  # GT pitch = -Euler_Y


@dataclass(frozen=True)
class OffsetSearch:
    max_lag_s: float = 1.0
    # The coarse search runs on the truth's own 10 Hz grid; the peak is refined below one step.
    step_s: float = 0.1

    def __post_init__(self) -> None:
        if not (self.max_lag_s > 0 and 0 < self.step_s <= self.max_lag_s):
            raise QuadnetError(f"invalid offset search {self}: need 0 < step_s <= max_lag_s")


DEFAULT_SEARCH = OffsetSearch()


@dataclass(frozen=True)
class OffsetEstimate:
    offset_s: float
    correlation: float  # normalised cross-correlation of (roll, pitch) at offset_s
    at_limit: bool  # the peak sits on the search limit: the true offset may lie outside it


def imu_attitude(euler_deg: np.ndarray) -> np.ndarray:
    """[n, 2] (roll, pitch) in the truth's convention from an IMU's Euler_X/Y/Z [n, 3] in degrees."""
    euler = np.asarray(euler_deg, dtype=np.float64)
    return np.stack([IMU_ROLL_SIGN * euler[:, 0], IMU_PITCH_SIGN * euler[:, 1]], axis=1)


def estimate_offset(
    truth_t_s: np.ndarray,
    truth_roll_pitch_deg: np.ndarray,
    imu_t_s: Sequence[np.ndarray],
    imu_roll_pitch_deg: Sequence[np.ndarray],
    search: OffsetSearch = DEFAULT_SEARCH,
) -> OffsetEstimate:
    """Offset of the IMUs (their mean attitude) against the truth, by cross-correlation.

    truth_roll_pitch_deg: [m, 2] at truth_t_s; imu_roll_pitch_deg[k]: [n_k, 2] at imu_t_s[k] (already in
    the truth's convention, see ``imu_attitude``). Each IMU is interpolated onto the truth grid shifted
    by the lag, the IMUs are averaged, and the normalised correlation over both channels is maximised
    over lags in +-max_lag_s: first on a step_s grid, then by two parabolic refinements (at step_s and
    at step_s / 10), so the result is not tied to the 10 Hz grid.
    """
    t_truth = np.asarray(truth_t_s, dtype=np.float64)
    g = np.asarray(truth_roll_pitch_deg, dtype=np.float64)
    if not imu_t_s or len(imu_t_s) != len(imu_roll_pitch_deg):
        raise QuadnetError("offset estimate needs at least one IMU (times and attitude for each)")
    start = max(float(t[0]) for t in imu_t_s) + search.max_lag_s
    end = min(float(t[-1]) for t in imu_t_s) - search.max_lag_s
    keep = (t_truth >= start) & (t_truth <= end) & np.all(np.isfinite(g), axis=1)
    if np.count_nonzero(keep) < 20:
        raise QuadnetError(
            f"flight too short for an offset estimate: {np.count_nonzero(keep)} truth rows overlap the IMUs "
            f"with +-{search.max_lag_s} s to spare (need 20)"
        )
    grid = t_truth[keep]
    g = g[keep] - g[keep].mean(axis=0)
    g_norm = float(np.sqrt(np.sum(g * g)))
    imus = [
        (np.asarray(t, np.float64), np.asarray(v, np.float64))
        for t, v in zip(imu_t_s, imu_roll_pitch_deg, strict=True)
    ]

    def correlation(lag_s: float) -> float:
        x = np.zeros_like(g)
        for t, v in imus:
            x[:, 0] += np.interp(grid + lag_s, t, v[:, 0])
            x[:, 1] += np.interp(grid + lag_s, t, v[:, 1])
        x -= x.mean(axis=0)
        denom = float(np.sqrt(np.sum(x * x))) * g_norm
        return float(np.sum(x * g) / denom) if denom > 0 else 0.0

    k = round(search.max_lag_s / search.step_s)
    lags = np.arange(-k, k + 1) * search.step_s
    scores = np.array([correlation(float(lag)) for lag in lags])
    best = int(np.argmax(scores))
    at_limit = best in (0, len(lags) - 1)
    offset = float(lags[best])
    if not at_limit:
        offset = _parabolic_peak(offset, search.step_s, scores[best - 1], scores[best], scores[best + 1])
        fine = search.step_s / 10
        offset = _parabolic_peak(
            offset, fine, correlation(offset - fine), correlation(offset), correlation(offset + fine)
        )
        offset = float(np.clip(offset, -search.max_lag_s, search.max_lag_s))
    return OffsetEstimate(offset_s=offset, correlation=correlation(offset), at_limit=at_limit)


def _parabolic_peak(center: float, step: float, left: float, mid: float, right: float) -> float:
    """Vertex of the parabola through three equally spaced scores, kept within one step of the centre."""
    curvature = left - 2.0 * mid + right
    if curvature >= 0:  # not a peak: keep the sample
        return center
    shift = 0.5 * (left - right) / curvature
    return center + float(np.clip(shift, -1.0, 1.0)) * step
