"""Samples -> model windows: resampling onto the model's grid, and the IMUs combined (RDA / ARA).

This module is the single definition of what a window is. The trainer builds its training and evaluation
windows with it and the runtime builds its streaming windows with it, so that an offline evaluation and a
live run of the same model on the same flight give the same numbers. Times are seconds on the common time
base (``quadnet.runtime.core.timebase``).

Epoch k's window starts at k * window_s; an IMU contributes to an epoch iff its samples cover the window
(``imu_window``). RDA feeds the model one row, the per-axis mean of the contributing IMUs' windows (sorted
by id); ARA feeds one row per IMU and averages the outputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog, ImuArrays
from quadnet.runtime.core.timebase import imu_times_s

CHANNELS = ("acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z")
CHANNEL_UNITS = ("m/s^2", "m/s^2", "m/s^2", "deg/s", "deg/s", "deg/s")
MODES = ("rda", "ara")


@dataclass(frozen=True)
class WindowSpec:
    """What a model eats: ``window_samples`` samples at ``sample_rate_hz`` of the ``CHANNELS``."""

    sample_rate_hz: float = 120.0
    window_samples: int = 120
    # A window whose samples leave a hole longer than this is not built (the IMU is not healthy there).
    max_gap_s: float = 0.25

    def __post_init__(self) -> None:
        if not (self.sample_rate_hz > 0 and self.window_samples > 1 and self.max_gap_s > 0):
            raise QuadnetError(f"invalid window spec {self}: rate, window and max gap must be positive")

    @property
    def window_s(self) -> float:
        return self.window_samples / self.sample_rate_hz

    def grid_s(self, start_s: float) -> np.ndarray:
        """Sample times of the window that starts at ``start_s``; the last one is before start + window_s."""
        return start_s + np.arange(self.window_samples, dtype=np.float64) / self.sample_rate_hz


DEFAULT_WINDOW = WindowSpec()


def covers(t_s: np.ndarray, grid: np.ndarray, max_gap_s: float) -> bool:
    """True when the samples bracket every grid time and leave no hole longer than ``max_gap_s`` in it."""
    if t_s.size < 2 or t_s[0] > grid[0] or t_s[-1] < grid[-1]:
        return False
    lo = int(np.searchsorted(t_s, grid[0], side="right")) - 1
    hi = int(np.searchsorted(t_s, grid[-1], side="left"))
    inside = t_s[lo : hi + 1]
    return bool(inside.size < 2 or np.max(np.diff(inside)) <= max_gap_s)


def resample(t_s: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` [n, C] sampled at ``t_s`` onto ``grid``: returns [C, len(grid)].

    np.interp only looks at the two samples around each grid time, so a ring buffer holding any span that
    brackets the grid gives bit-identical windows to the whole flight's arrays.
    """
    out = np.empty((values.shape[1], grid.size), dtype=np.float64)
    for c in range(values.shape[1]):
        out[c] = np.interp(grid, t_s, values[:, c])
    return out


def imu_window(t_s: np.ndarray, values: np.ndarray, start_s: float, spec: WindowSpec = DEFAULT_WINDOW):
    """The [C, window_samples] float64 window of one IMU starting at ``start_s``, or None where the IMU's
    samples do not cover it (silent sensor, gap, end of data)."""
    grid = spec.grid_s(start_s)
    if not covers(t_s, grid, spec.max_gap_s):
        return None
    return resample(t_s, values, grid)


def average_windows(windows: list[np.ndarray]) -> np.ndarray:
    """RDA: the per-axis, per-sample mean over the given IMUs' windows (in the order given: callers pass
    them sorted by IMU id so that the float sum is the same offline and live)."""
    if not windows:
        raise QuadnetError("no IMU window to average")
    acc = np.zeros_like(windows[0])
    for w in windows:
        acc += w
    return acc / len(windows)


def to_model_input(windows: list[np.ndarray]) -> np.ndarray:
    """Stack windows [C, T] into the model's float32 input [N, C, T]."""
    return np.ascontiguousarray(np.stack(windows), dtype=np.float32)


def model_rows(windows: Sequence[np.ndarray], mode: str) -> list[np.ndarray]:
    """The model's input rows of one epoch from its IMUs' windows (sorted by id): RDA one row, their mean;
    ARA one row per IMU."""
    if mode == "rda":
        return [average_windows(list(windows))]
    if mode == "ara":
        return list(windows)
    raise QuadnetError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")


def epoch_outputs(outputs: np.ndarray, rows: Sequence[int]) -> np.ndarray:
    """Per-epoch results of a batch of ``model_rows``: the mean of each epoch's ``rows[k]`` outputs (RDA:
    the one output; ARA: the IMUs' mean). ``outputs`` [sum(rows), ...] -> [len(rows), ...] float64."""
    out = np.asarray(outputs, np.float64)
    if all(n == 1 for n in rows):
        return out
    bounds = np.cumsum([0, *rows])
    return np.stack([out[a:b].mean(0) for a, b in pairwise(bounds)])


def mixture(means: np.ndarray, log_vars: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The Gaussian mixture of equally weighted predictions along ``axis`` (an ensemble's members, ARA's
    IMUs): its mean (the mean of the means) and log-variance (of the mean of the variances plus the
    variance of the means)."""
    mu = np.mean(means, axis=axis)
    var = np.mean(np.exp(log_vars), axis=axis) + np.mean((means - np.expand_dims(mu, axis)) ** 2, axis=axis)
    return mu, np.log(var)


def epoch_mixtures(outputs: np.ndarray, rows: Sequence[int]) -> np.ndarray:
    """``epoch_outputs`` for a displacement model's [sum(rows), 2m] outputs (m means, then their
    log-variances): each epoch's rows combined as a ``mixture``. -> [len(rows), 2m] float64."""
    out = np.asarray(outputs, np.float64)
    if all(n == 1 for n in rows):
        return out
    m = out.shape[1] // 2
    bounds = np.cumsum([0, *rows])
    return np.stack([np.concatenate(mixture(out[a:b, :m], out[a:b, m:])) for a, b in pairwise(bounds)])


def channel_values(imu: ImuArrays) -> np.ndarray:
    """[n, 6] float64 in ``CHANNELS`` order (acc m/s^2, gyr deg/s)."""
    return np.concatenate([np.asarray(imu.acc, np.float64), np.asarray(imu.gyr, np.float64)], axis=1)


@dataclass(frozen=True)
class EpochWindows:
    """Every epoch of a flight where at least one of ``imu_ids`` covers the window."""

    start_s: np.ndarray  # [K]
    imu_ids: tuple[int, ...]
    windows: list[dict[int, np.ndarray]]  # per epoch: imu id -> [6, T] float64 (covering IMUs only)

    def inputs(
        self, mode: str, imu_ids: Sequence[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """(epoch indices, float32 model input [rows, 6, T], rows per epoch) over the epochs where one of
        ``imu_ids`` (default all) contributes, as the runtime feeds its models."""
        ids = sorted(self.imu_ids if imu_ids is None else imu_ids)
        keep, rows, counts = [], [], []
        for j, here in enumerate(self.windows):
            ws = [here[i] for i in ids if i in here]
            if ws:
                r = model_rows(ws, mode)
                keep.append(j)
                rows.extend(r)
                counts.append(len(r))
        if not rows:
            return np.zeros(0, np.int64), np.zeros((0, len(CHANNELS), 0), np.float32), []
        return np.asarray(keep, np.int64), to_model_input(rows), counts


def epoch_windows(
    flight: FlightLog, imu_ids: Sequence[int] | None = None, spec: WindowSpec = DEFAULT_WINDOW
) -> EpochWindows:
    """The windows of every epoch k (start k * window_s) that at least one of ``imu_ids`` (default all of
    the flight's) covers."""
    times = imu_times_s(flight)
    ids = tuple(sorted(times if imu_ids is None else imu_ids))
    missing = [i for i in ids if i not in times]
    if missing or not ids:
        raise QuadnetError(
            f"{flight.path}: IMU(s) {missing or list(ids)} not in the flight (has {sorted(times)})"
        )
    values = {i: channel_values(flight.imus[i]) for i in ids}
    end_s = max(float(times[i][-1]) for i in ids if times[i].size)
    starts, wins = [], []
    k = 0
    while k * spec.window_s <= end_s:
        start_s = k * spec.window_s
        here = {}
        for i in ids:
            w = imu_window(times[i], values[i], start_s, spec)
            if w is not None:
                here[i] = w
        if here:
            starts.append(start_s)
            wins.append(here)
        k += 1
    return EpochWindows(np.asarray(starts, np.float64), ids, wins)
