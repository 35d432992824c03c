"""Evaluation epochs of a flight and their truth labels (what a model is trained and scored against).

Epoch k is the IMU window that starts at k * window_s on the flight's common time base (brief, "Time base and
epochs"): seconds from the earliest unwrapped sensor time of any IMU. An epoch exists when at least one of the
chosen IMUs covers its window (``quadnet.runtime.core.windows.covers``, the test ``imu_window`` makes) and the
truth covers both label times. Its labels come from the truth at s - offset and s + window_s - offset, where
offset is the flight's ``imu_to_truth_offset_s`` (positive: the IMU lags the truth):

- distance: planar distance between the two (north, east) positions, metres;
- height: height_m at the end minus height_m at the start, metres (up positive);
- displacement (``displacement_labels``): the planar displacement in the runtime's heading frame (forward,
  left) and the height change (up), metres (the frame is defined below, with its functions).

With ``offset_correction=False`` the truth is read at the window's own times, as the paper did. Epochs
whose label would need the truth outside its recorded span are left out rather than extrapolated, so a
flight with a large offset has one epoch fewer at its start (offset > 0) or its end (offset < 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog
from quadnet.runtime.core.heading import SensorHeading, YawSums, circular_mean_deg, imu_yaw_deg, yaw_sums
from quadnet.runtime.core.timebase import imu_times_s, truth_times_s
from quadnet.runtime.core.windows import DEFAULT_WINDOW, WindowSpec, covers

TASKS = ("distance", "height")
_EPS_S = 1e-9  # float slack when an epoch ends exactly on the last truth or IMU sample


@dataclass(frozen=True)
class EpochLabels:
    """The evaluation epochs of one flight: index, window start and both labels, one row per epoch."""

    flight: str  # FlightLog.name, e.g. "horizontal/path_04"
    epoch: np.ndarray  # int64 [n]: k
    start_s: np.ndarray  # float64 [n]: k * window_s on the common time base
    distance_m: np.ndarray  # float64 [n]
    height_m: np.ndarray  # float64 [n]: height change over the epoch
    offset_s: float  # the IMU-to-truth offset applied (0.0 without correction)

    def __len__(self) -> int:
        return int(self.epoch.size)

    def task(self, task: str) -> np.ndarray:
        """The label array of ``task`` ("distance" or "height")."""
        check_task(task)
        return self.distance_m if task == "distance" else self.height_m


def check_task(task: str) -> None:
    if task not in TASKS:
        raise QuadnetError(f"unknown task {task!r}; choose one of {TASKS}")


def select_imus(flight: FlightLog, imu_ids: Sequence[int] | None) -> tuple[int, ...]:
    """The requested IMU ids (all of the flight's when None); an id the flight lacks is an error."""
    ids = tuple(sorted(flight.imus)) if imu_ids is None else tuple(sorted(set(imu_ids)))
    missing = [k for k in ids if k not in flight.imus]
    if missing or not ids:
        raise QuadnetError(
            f"{flight.path}: IMU(s) {missing or list(ids)} not in the flight (has {sorted(flight.imus)})"
        )
    return ids


def healthy_epochs(
    flight: FlightLog, imu_ids: Sequence[int] | None = None, spec: WindowSpec = DEFAULT_WINDOW
) -> dict[int, np.ndarray]:
    """IMU id -> bool [K] over candidate epochs 0..K-1: does that IMU cover epoch k's window."""
    times = imu_times_s(flight)
    ids = select_imus(flight, imu_ids)
    end_s = max(float(times[k][-1]) for k in ids if times[k].size)
    last_offset_s = (spec.window_samples - 1) / spec.sample_rate_hz
    n_epochs = max(int(np.floor((end_s - last_offset_s) / spec.window_s + _EPS_S)) + 1, 0)
    return covering(times, ids, np.arange(n_epochs) * spec.window_s, spec)


def covering(
    times: dict[int, np.ndarray], ids: Sequence[int], start_s: np.ndarray, spec: WindowSpec
) -> dict[int, np.ndarray]:
    """IMU id -> bool [n]: do its samples (``times``) cover the window starting at each ``start_s``."""
    return {
        k: np.array([covers(times[k], spec.grid_s(float(s)), spec.max_gap_s) for s in start_s], dtype=bool)
        for k in ids
    }


def epoch_labels(
    flight: FlightLog,
    offset_correction: bool = True,
    imu_ids: Sequence[int] | None = None,
    spec: WindowSpec = DEFAULT_WINDOW,
) -> EpochLabels:
    """The flight's evaluation epochs (at least one of ``imu_ids`` healthy, default all) and their labels."""
    healthy = healthy_epochs(flight, imu_ids, spec)
    any_healthy = np.any(np.stack(list(healthy.values())), axis=0)
    epoch = np.flatnonzero(any_healthy).astype(np.int64)
    start_s = epoch * spec.window_s
    offset_s = float(flight.imu_to_truth_offset_s) if offset_correction else 0.0
    distance, height = labels_at(flight, start_s, offset_s, spec.window_s)
    keep = np.isfinite(distance) & np.isfinite(height)
    return EpochLabels(
        flight=flight.name,
        epoch=epoch[keep],
        start_s=start_s[keep],
        distance_m=distance[keep],
        height_m=height[keep],
        offset_s=offset_s,
    )


def task_labels(
    flight: FlightLog,
    start_s: np.ndarray,
    task: str,
    correct_offset: bool = True,
    spec: WindowSpec = DEFAULT_WINDOW,
) -> np.ndarray:
    """Label of ``task`` for each window starting at ``start_s``; NaN where the truth does not cover it."""
    check_task(task)
    offset_s = float(flight.imu_to_truth_offset_s) if correct_offset else 0.0
    distance, height = labels_at(flight, start_s, offset_s, spec.window_s)
    return distance if task == "distance" else height


def labels_at(
    flight: FlightLog, start_s: np.ndarray, offset_s: float, window_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """(distance, height change) of the windows starting at ``start_s``; NaN where the truth misses."""
    north, east, height = truth_deltas(flight, start_s, offset_s, window_s)
    return np.hypot(north, east), height


def truth_deltas(
    flight: FlightLog, start_s: np.ndarray, offset_s: float, window_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(north, east, height) change of each window, the truth read at start - offset and start + window_s
    - offset; NaN where the truth does not cover both."""
    truth = flight.truth
    if truth is None:
        raise QuadnetError(f"{flight.path}: the flight log has no ground truth, cannot make labels")
    t0 = np.asarray(start_s, np.float64) - offset_s
    t1 = t0 + window_s
    cols = [np.asarray(c, np.float64) for c in (truth.north_m, truth.east_m, truth.height_m)]
    finite = np.all([np.isfinite(c) for c in cols], axis=0)
    if finite.sum() < 2:
        raise QuadnetError(f"{flight.path}: fewer than two finite truth rows, cannot make labels")
    tt = truth_times_s(flight)[finite]
    covered = (t0 >= tt[0] - _EPS_S) & (t1 <= tt[-1] + _EPS_S)
    north, east, height = (
        np.where(covered, np.interp(t1, tt, c[finite]) - np.interp(t0, tt, c[finite]), np.nan) for c in cols
    )
    return north, east, height


# ------------------------------------------------------------------------------------ displacement task
#
# The displacement model predicts each epoch's displacement in a gravity-aligned yaw frame: forward, left, up
# (metres). "Forward" is the runtime's own sensor heading psi (``quadnet.runtime.core.heading.SensorHeading``,
# fed each window's yaw sums exactly as the tracker feeds the navigator) plus one constant per flight, c: the
# circular mean over the flight's epochs of (truth compass heading - psi), so that forward is the nose. With D
# = north + i east the truth's planar displacement over the window,
#
#     forward - i left = D exp(-i (psi + c)),   up = the height change,
#
# and the runtime rotates a prediction back with exp(i (psi + g)), g its alignment on the first seconds of
# truth (``quadnet.runtime.edge.navigation``): with perfect labels g = c and the truth comes back exactly.

DISPLACEMENT = "displacement"
DISPLACEMENT_AXES = ("forward", "left", "up")
# What a displacement model's manifest entry says its output frame is; the runtime refuses another.
DISPLACEMENT_FRAME = (
    "forward, left, up (m) over the window: forward - i left = (north + i east) exp(-i (psi + c)), psi the "
    "runtime's sensor heading of the window (each sensor's start yaw removed, circular mean), c the flight's "
    "circular mean of (truth compass heading - psi); up = the height change"
)
_COMPASS_POINTS = 11  # the truth's compass heading is averaged over this many points of a window


@dataclass(frozen=True)
class DisplacementLabels:
    """Windows' displacements in the label frame (float64 [n] each; NaN where the truth or the heading
    misses)."""

    start_s: np.ndarray
    forward_m: np.ndarray
    left_m: np.ndarray
    up_m: np.ndarray
    heading_deg: np.ndarray  # psi of each window: the runtime's relative sensor heading (NED, deg)
    frame_offset_deg: float  # c: the flight's constant between psi and the nose (deg)
    offset_s: float  # the IMU-to-truth offset applied

    @property
    def values(self) -> np.ndarray:
        """[n, 3]: forward, left, up."""
        return np.stack([self.forward_m, self.left_m, self.up_m], axis=1)

    def ned(self) -> np.ndarray:
        """The labels rotated back by psi + c: [n] complex north + i east (the truth displacements)."""
        b = self.forward_m - 1j * self.left_m
        return b * np.exp(1j * np.radians(self.heading_deg + self.frame_offset_deg))


def window_yaw_sums(t_s: np.ndarray, yaw_deg: np.ndarray, start_s: float, spec: WindowSpec) -> YawSums:
    """One IMU's yaw sums of the window starting at ``start_s``: its samples from the start to the last
    grid time, as the tracker sums them (``quadnet.runtime.edge.imu_state``)."""
    grid = spec.grid_s(start_s)
    lo, hi = np.searchsorted(t_s, grid[0], side="left"), np.searchsorted(t_s, grid[-1], side="right")
    return yaw_sums(yaw_deg[lo:hi])


def sensor_headings(flight: FlightLog, start_s: np.ndarray, spec: WindowSpec = DEFAULT_WINDOW) -> np.ndarray:
    """psi (deg, NED, relative to the start) of windows starting at ``start_s``, as the runtime's sensor
    heading gives it: a ``SensorHeading`` first fed every epoch of the flight in order with the yaw sums of
    the IMUs covering it (so each sensor's start yaw is the runtime's), then each window the same way.
    NaN where no covering IMU carries an orientation."""
    times = imu_times_s(flight)
    yaw = {k: imu_yaw_deg(flight.imus[k]) for k in times}
    heading = SensorHeading()
    for epoch, ids in _epoch_imus(flight, spec):
        heading.epoch({k: window_yaw_sums(times[k], yaw[k], epoch * spec.window_s, spec) for k in ids})
    starts = np.asarray(start_s, np.float64)
    healthy = covering(times, sorted(times), starts, spec)
    out = np.full(starts.size, np.nan)
    for j, s in enumerate(starts):
        sums = {k: window_yaw_sums(times[k], yaw[k], float(s), spec) for k in healthy if healthy[k][j]}
        if sums:
            out[j] = heading.epoch(sums)
    return out


def _epoch_imus(flight: FlightLog, spec: WindowSpec) -> list[tuple[int, list[int]]]:
    """(k, the IMUs covering epoch k) for every epoch some IMU covers, in order."""
    healthy = healthy_epochs(flight, None, spec)
    n = len(next(iter(healthy.values())))
    out = []
    for e in range(n):
        ids = [k for k in sorted(healthy) if healthy[k][e]]
        if ids:
            out.append((e, ids))
    return out


def compass_deg(flight: FlightLog, t0_s: np.ndarray, window_s: float) -> np.ndarray:
    """The truth's compass heading (deg, clockwise from north) averaged over [t0, t0 + window_s] (truth
    times): the circular mean of ``_COMPASS_POINTS`` interpolated points."""
    truth = flight.truth
    assert truth is not None
    heading = np.radians(np.asarray(truth.heading_deg, np.float64))
    ok = np.isfinite(heading)
    if ok.sum() < 2:
        raise QuadnetError(
            f"{flight.path}: the truth carries no compass heading, cannot make displacement labels"
        )
    tt = truth_times_s(flight)[ok]
    grid = np.asarray(t0_s, np.float64)[:, None] + np.linspace(0.0, window_s, _COMPASS_POINTS)[None, :]
    s = np.interp(grid, tt, np.sin(heading[ok])).mean(axis=1)
    c = np.interp(grid, tt, np.cos(heading[ok])).mean(axis=1)
    return np.degrees(np.arctan2(s, c))


def displacement_labels(
    flight: FlightLog,
    start_s: np.ndarray,
    correct_offset: bool = True,
    spec: WindowSpec = DEFAULT_WINDOW,
) -> DisplacementLabels:
    """The label frame's (forward, left, up) of the windows starting at ``start_s``, truth at t - offset as
    the scalar labels; the frame constant c from the flight's own epochs."""
    offset_s = float(flight.imu_to_truth_offset_s) if correct_offset else 0.0
    epochs = np.array([e * spec.window_s for e, _ in _epoch_imus(flight, spec)], np.float64)
    starts = np.asarray(start_s, np.float64)
    both = np.concatenate([epochs, starts])
    psi = sensor_headings(flight, both, spec)
    north, east, up = truth_deltas(flight, both, offset_s, spec.window_s)
    compass = compass_deg(flight, both[: epochs.size] - offset_s, spec.window_s)
    ok = np.isfinite(north[: epochs.size]) & np.isfinite(psi[: epochs.size])
    if not np.any(ok):
        raise QuadnetError(
            f"{flight.path}: no epoch with both truth and heading, cannot make displacement labels"
        )
    c = circular_mean_deg(compass[ok] - psi[: epochs.size][ok])
    psi_w = psi[epochs.size :]
    d = (north + 1j * east)[epochs.size :] * np.exp(-1j * np.radians(psi_w + c))
    return DisplacementLabels(
        start_s=starts,
        forward_m=d.real,
        left_m=-d.imag,
        up_m=np.where(np.isfinite(psi_w), up[epochs.size :], np.nan),
        heading_deg=psi_w,
        frame_offset_deg=float(c),
        offset_s=offset_s,
    )
