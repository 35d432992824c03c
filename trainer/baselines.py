"""Baselines the networks must beat, on the same epochs (``quadnet.runtime.core.labels``): the constant
predictor and the model-based quadrotor dead reckoning (QDR). The straight-line INS lives in
``quadnet.trainer.strapdown``.

Model-based QDR follows the pedestrian-dead-reckoning idea the lab's QDR/QuadNet papers start from: the
quadrotor flies a periodic trajectory, the accelerometer magnitude peaks once per cycle, and the distance
of one peak-to-peak cycle is Weinberg's step length G * (a_max - a_min) ** (1/4), with the gain G
calibrated on training flights. Here:

- the signal is |acc| of the RDA window (per-axis mean of the chosen IMUs' windows, the
  ``quadnet.runtime.core.windows`` definition), epoch after epoch, smoothed by a centred moving average;
- peaks are local maxima at least ``min_height_mps2`` above the segment's mean, greedily thinned (highest
  first) to ``min_peak_distance_s`` apart; each pair of consecutive peaks is one cycle, its a_max - a_min
  taken on the smoothed signal between them;
- ``spread=True`` (default) spreads each cycle's Weinberg term uniformly over the cycle's samples, so an
  epoch gets the share of the cycles it overlaps (the cycles last 2-3 s, longer than an epoch);
  ``spread=False`` credits a whole cycle to the epoch holding its closing peak (the textbook step count);
- G = total training distance / total Weinberg sum (the classical calibration over a known distance), so
  the mean prediction on the training epochs equals their mean label; the detection settings are chosen by
  grid search on the training epochs' RMSE.
Peaks are found over the whole flight, so the baseline uses up to one cycle of future samples: it is an
offline reference, not a streaming estimator.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog
from quadnet.runtime.core.labels import EpochLabels, check_task, epoch_labels
from quadnet.runtime.core.scoring import Metrics, metrics
from quadnet.runtime.core.timebase import imu_times_s
from quadnet.runtime.core.windows import (
    DEFAULT_WINDOW,
    WindowSpec,
    average_windows,
    channel_values,
    imu_window,
)

WEINBERG_EXPONENT = 0.25


@dataclass(frozen=True)
class EpochPrediction:
    """One method's per-epoch predictions on one flight, with the labels and their metrics."""

    method: str
    flight: str
    task: str
    imu_ids: tuple[int, ...]
    start_s: np.ndarray
    pred_m: np.ndarray
    truth_m: np.ndarray
    metrics: Metrics


def constant_baseline(
    train_flights: Sequence[FlightLog],
    test_flight: FlightLog,
    task: str,
    offset_correction: bool = True,
    imu_ids: Sequence[int] | None = None,
) -> EpochPrediction:
    """The mean label of all training epochs (pooled, not a mean of flight means) for every test epoch."""
    check_task(task)
    if not train_flights:
        raise QuadnetError("the constant baseline needs at least one training flight")
    train = np.concatenate([epoch_labels(f, offset_correction).task(task) for f in train_flights])
    test = epoch_labels(test_flight, offset_correction, imu_ids)
    truth = test.task(task)
    pred = np.full_like(truth, float(np.mean(train)))
    ids = tuple(sorted(test_flight.imus)) if imu_ids is None else tuple(sorted(imu_ids))
    return EpochPrediction(
        "constant", test.flight, task, ids, test.start_s, pred, truth, metrics(pred, truth)
    )


@dataclass(frozen=True)
class QdrParams:
    """Peak detection settings of the model-based QDR."""

    smooth_s: float = 0.25
    min_peak_distance_s: float = 0.8
    min_height_mps2: float = 0.5
    spread: bool = True

    def __post_init__(self) -> None:
        if not (self.smooth_s >= 0 and self.min_peak_distance_s > 0 and self.min_height_mps2 >= 0):
            raise QuadnetError(
                f"invalid QDR settings {self}: widths must be positive, thresholds not negative"
            )


# Swept by qdr_calibrate; the cycles of these flights last 1.8-3.5 s (|acc| spectra peak at 0.3-0.6 Hz).
DEFAULT_QDR_GRID: dict[str, tuple[float, ...]] = {
    "smooth_s": (0.1, 0.25, 0.5),
    "min_peak_distance_s": (0.4, 0.8, 1.2, 1.6),
    "min_height_mps2": (0.0, 0.5, 1.0, 2.0),
}


@dataclass(frozen=True)
class QdrModel:
    """A calibrated QDR: detection settings and Weinberg gain for one trajectory type and IMU set."""

    trajectory: str
    imu_ids: tuple[int, ...]
    params: QdrParams
    gain_m: float  # metres per unit of (m/s^2) ** (1/4)
    train_rmse_m: float
    train_epochs: int
    train_flights: int
    offset_correction: bool


@dataclass(frozen=True)
class _Signal:
    """|acc| of the RDA windows of a flight's epochs, concatenated: ``samples`` [n_epochs * T]."""

    labels: EpochLabels
    samples: np.ndarray
    segment_starts: np.ndarray  # index of each run of consecutive epochs (0 first), in epochs


def _signal(
    flight: FlightLog, imu_ids: Sequence[int], offset_correction: bool, spec: WindowSpec = DEFAULT_WINDOW
) -> _Signal:
    labels = epoch_labels(flight, offset_correction, imu_ids, spec)
    times = imu_times_s(flight)
    values = {k: channel_values(flight.imus[k]) for k in imu_ids}
    rows = []
    for start in labels.start_s:
        windows = [
            w
            for k in sorted(imu_ids)
            if (w := imu_window(times[k], values[k], float(start), spec)) is not None
        ]
        rows.append(np.linalg.norm(average_windows(windows)[:3], axis=0))
    samples = np.concatenate(rows) if rows else np.zeros(0)
    breaks = np.flatnonzero(np.diff(labels.epoch) != 1) + 1
    return _Signal(labels, samples, np.concatenate([[0], breaks]).astype(np.int64))


def moving_average(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average, normalised by the samples present at the ends."""
    if width <= 1 or x.size == 0:
        return x.astype(np.float64, copy=True)
    kernel = np.ones(width)
    return np.convolve(x, kernel, "same") / np.convolve(np.ones_like(x, dtype=np.float64), kernel, "same")


def find_peaks(x: np.ndarray, min_distance: int, min_height: float) -> np.ndarray:
    """Sorted indices of local maxima at least ``min_height`` above mean(x), no two closer than
    ``min_distance`` samples (the higher one kept)."""
    if x.size < 3:
        return np.zeros(0, np.int64)
    cand = np.flatnonzero((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:])) + 1
    cand = cand[x[cand] >= np.mean(x) + min_height]
    kept: list[int] = []
    for i in cand[np.argsort(-x[cand], kind="stable")]:
        if all(abs(int(i) - j) >= min_distance for j in kept):
            kept.append(int(i))
    return np.array(sorted(kept), np.int64)


def weinberg_features(
    mag: np.ndarray, samples_per_epoch: int, params: QdrParams, rate_hz: float
) -> np.ndarray:
    """Per-epoch sum of Weinberg terms (a_max - a_min) ** (1/4) of one run of consecutive epochs."""
    n_epochs = mag.size // samples_per_epoch
    x = moving_average(mag, round(params.smooth_s * rate_hz) | 1)
    peaks = find_peaks(x, max(1, round(params.min_peak_distance_s * rate_hz)), params.min_height_mps2)
    if peaks.size < 2:
        return np.zeros(n_epochs)
    terms = np.array(
        [(x[a : b + 1].max() - x[a : b + 1].min()) ** WEINBERG_EXPONENT for a, b in itertools.pairwise(peaks)]
    )
    if not params.spread:
        out = np.zeros(n_epochs)
        np.add.at(out, np.minimum(peaks[1:] // samples_per_epoch, n_epochs - 1), terms)
        return out
    rate = np.empty(x.size)  # Weinberg term per sample; the ends borrow the rate of the nearest cycle
    lengths = np.diff(peaks)
    rate[: peaks[0]] = terms[0] / lengths[0]
    for (a, b), term, length in zip(itertools.pairwise(peaks), terms, lengths, strict=True):
        rate[a:b] = term / length
    rate[peaks[-1] :] = terms[-1] / lengths[-1]
    return rate[: n_epochs * samples_per_epoch].reshape(n_epochs, samples_per_epoch).sum(axis=1)


def _features(signal: _Signal, params: QdrParams, spec: WindowSpec) -> np.ndarray:
    T = spec.window_samples
    bounds = [*signal.segment_starts.tolist(), len(signal.labels)]
    parts = [
        weinberg_features(signal.samples[a * T : b * T], T, params, spec.sample_rate_hz)
        for a, b in itertools.pairwise(bounds)
    ]
    return np.concatenate(parts) if parts else np.zeros(0)


def _grid(grid: dict[str, tuple[float, ...]], spread: bool) -> list[QdrParams]:
    keys = sorted(grid)
    return [
        QdrParams(spread=spread, **dict(zip(keys, values, strict=True)))
        for values in itertools.product(*(grid[k] for k in keys))
    ]


def qdr_calibrate(
    train_flights: Sequence[FlightLog],
    imu_ids: Sequence[int] = (1,),
    grid: dict[str, tuple[float, ...]] = DEFAULT_QDR_GRID,
    spread: bool = True,
    offset_correction: bool = True,
    spec: WindowSpec = DEFAULT_WINDOW,
) -> QdrModel:
    """Grid-search the detection settings and fit the Weinberg gain on the training flights that hold every
    one of ``imu_ids`` (all of one trajectory type)."""
    ids = tuple(sorted(set(imu_ids)))
    usable = [f for f in train_flights if all(k in f.imus for k in ids)]
    folders = {f.folder for f in usable}
    if not usable:
        raise QuadnetError(f"no training flight holds all of IMUs {list(ids)}")
    if len(folders) != 1:
        raise QuadnetError(f"calibrate QDR per trajectory type; got flights of {sorted(folders)}")
    trajectory = folders.pop()
    signals = [_signal(f, ids, offset_correction, spec) for f in usable]
    y = np.concatenate([s.labels.distance_m for s in signals])
    best: QdrModel | None = None
    for params in _grid(grid, spread):
        f = np.concatenate([_features(s, params, spec) for s in signals])
        if f.sum() <= 0:
            continue
        gain = float(y.sum() / f.sum())
        rmse = float(np.sqrt(np.mean((gain * f - y) ** 2)))
        if best is None or rmse < best.train_rmse_m:
            best = QdrModel(trajectory, ids, params, gain, rmse, y.size, len(usable), offset_correction)
    if best is None:
        raise QuadnetError(
            f"no QDR setting of the grid detected any cycle on the training flights (IMUs {list(ids)})"
        )
    return best


def qdr_predict(
    model: QdrModel,
    flight: FlightLog,
    imu_ids: Sequence[int] | None = None,
    spec: WindowSpec = DEFAULT_WINDOW,
) -> EpochPrediction:
    """Per-epoch distance of ``flight`` from the RDA of ``imu_ids`` (default: the model's IMUs)."""
    ids = model.imu_ids if imu_ids is None else tuple(sorted(set(imu_ids)))
    signal = _signal(flight, ids, model.offset_correction, spec)
    pred = model.gain_m * _features(signal, model.params, spec)
    truth = signal.labels.distance_m
    method = f"qdr-{'cycle' if model.params.spread else 'peak'}"
    return EpochPrediction(
        method,
        signal.labels.flight,
        "distance",
        ids,
        signal.labels.start_s,
        pred,
        truth,
        metrics(pred, truth),
    )


@dataclass(frozen=True)
class QdrRow:
    """QDR with n IMUs averaged (RDA) on one test flight: metrics averaged over every IMU combination."""

    n_imus: int
    combos: tuple[tuple[int, ...], ...]
    rmse_m: float
    max_error_m: float
    std_m: float
    per_combo: tuple[Metrics, ...]
    models: tuple[QdrModel, ...]


def qdr_table(
    train_flights: Sequence[FlightLog],
    test_flight: FlightLog,
    sizes: Sequence[int] = (1, 2, 3, 4),
    grid: dict[str, tuple[float, ...]] = DEFAULT_QDR_GRID,
    spread: bool = True,
    offset_correction: bool = True,
) -> list[QdrRow]:
    """The paper's table layout for the QDR baseline: for each n, calibrate and test every n-IMU combination
    of the test flight's IMUs, then average the metrics over the combinations."""
    rows = []
    ids = sorted(test_flight.imus)
    for n in sizes:
        combos = tuple(itertools.combinations(ids, n))
        if not combos:
            continue
        models = tuple(qdr_calibrate(train_flights, c, grid, spread, offset_correction) for c in combos)
        per = tuple(qdr_predict(m, test_flight).metrics for m in models)
        rows.append(
            QdrRow(
                n,
                combos,
                float(np.mean([m.rmse_m for m in per])),
                float(np.mean([m.max_error_m for m in per])),
                float(np.mean([m.std_m for m in per])),
                per,
                models,
            )
        )
    return rows
