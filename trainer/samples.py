"""Flight logs -> training windows and labels.

Windows come from ``quadnet.runtime.core.windows`` (the one definition of a window, shared with the live
runtime) on the common time base (``quadnet.runtime.core.timebase``). Training windows slide with a stride of
a few samples; the windows whose start is a whole number of window lengths are exactly the evaluation epochs.

Labels of a window [s, s + window_s] come from the ground truth at s - offset and s + window_s - offset,
where offset is the flight's IMU-to-truth time offset (positive: the IMU lags the truth). With
``correct_offset=False`` the labels use the truth at the window's own times, as the paper did.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog
from quadnet.runtime.core.labels import DISPLACEMENT, TASKS, displacement_labels, task_labels
from quadnet.runtime.core.timebase import imu_times_s
from quadnet.runtime.core.windows import DEFAULT_WINDOW, WindowSpec, channel_values, covers

FOLDERS = ("horizontal", "vertical", "straight")


@dataclass(frozen=True)
class SampleSettings:
    stride_samples: int = 10
    correct_offset: bool = True
    spec: WindowSpec = DEFAULT_WINDOW

    def __post_init__(self) -> None:
        if self.stride_samples < 1:
            raise QuadnetError(f"stride_samples must be >= 1, got {self.stride_samples}")

    def to_json(self) -> dict[str, Any]:
        """A run summary's ``samples`` and ``window`` items."""
        return {
            "samples": {"stride_samples": self.stride_samples, "correct_offset": self.correct_offset},
            "window": asdict(self.spec),
        }

    @classmethod
    def from_json(cls, samples: dict[str, Any], window: dict[str, Any]) -> SampleSettings:
        w = window
        return cls(
            int(samples["stride_samples"]),
            bool(samples["correct_offset"]),
            WindowSpec(float(w["sample_rate_hz"]), int(w["window_samples"]), float(w["max_gap_s"])),
        )


DEFAULT_SAMPLES = SampleSettings()


@dataclass(frozen=True)
class FlightWindows:
    """Every sliding window of one flight: all IMUs, health mask and labels per task."""

    flight: str
    imu_ids: tuple[int, ...]
    start_s: np.ndarray  # [M]
    windows: np.ndarray  # [M, K, 6, T] float32, zeros where not healthy
    healthy: np.ndarray  # [M, K] bool
    # task -> [M] ([M, 3] for displacement), NaN where truth misses
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    stride_samples: int = DEFAULT_SAMPLES.stride_samples
    spec: WindowSpec = DEFAULT_WINDOW

    @property
    def epoch_mask(self) -> np.ndarray:
        """Windows that are evaluation epochs (start = k * window_s)."""
        steps = np.rint(self.start_s * self.spec.sample_rate_hz).astype(np.int64)
        return steps % self.spec.window_samples == 0

    def select_imus(self, imu_ids: Sequence[int]) -> FlightWindows:
        keep = [i for i, k in enumerate(self.imu_ids) if k in set(imu_ids)]
        if not keep:
            raise QuadnetError(f"{self.flight}: none of IMUs {list(imu_ids)} present (has {self.imu_ids})")
        return FlightWindows(
            flight=self.flight,
            imu_ids=tuple(self.imu_ids[i] for i in keep),
            start_s=self.start_s,
            windows=self.windows[:, keep],
            healthy=self.healthy[:, keep],
            labels=self.labels,
            stride_samples=self.stride_samples,
            spec=self.spec,
        )


def imu_windows_at(t_s: np.ndarray, values: np.ndarray, starts: np.ndarray, spec: WindowSpec) -> tuple:
    """Windows of one IMU at many starts: ([M, 6, T] float32, healthy [M]).

    Same values as quadnet.runtime.core.windows.imu_window at each start: np.interp is pointwise, so one call
    over all grids gives the numbers of one call per grid.
    """
    grids = starts[:, None] + np.arange(spec.window_samples, dtype=np.float64)[None, :] / spec.sample_rate_hz
    healthy = np.array([covers(t_s, g, spec.max_gap_s) for g in grids], dtype=bool)
    out = np.zeros((starts.size, values.shape[1], spec.window_samples), np.float32)
    if healthy.any():
        flat = grids[healthy].ravel()
        for c in range(values.shape[1]):
            out[healthy, c, :] = np.interp(flat, t_s, values[:, c]).reshape(-1, spec.window_samples)
    return out, healthy


def flight_windows(
    log: FlightLog, settings: SampleSettings = DEFAULT_SAMPLES, tasks: Iterable[str] = TASKS
) -> FlightWindows:
    spec = settings.spec
    times = imu_times_s(log)
    end_s = max(float(t[-1]) for t in times.values() if t.size)
    span = (end_s - spec.window_s) * spec.sample_rate_hz / settings.stride_samples
    n_starts = int(np.floor(span + 1e-9)) + 2
    starts = np.arange(max(n_starts, 0), dtype=np.float64) * settings.stride_samples / spec.sample_rate_hz
    ids = tuple(sorted(times))
    wins, oks = [], []
    for imu_id in ids:
        w, ok = imu_windows_at(times[imu_id], channel_values(log.imus[imu_id]), starts, spec)
        wins.append(w)
        oks.append(ok)
    windows = np.stack(wins, axis=1)
    healthy = np.stack(oks, axis=1)
    labels = {task: _labels(log, starts, task, settings, spec) for task in tasks}
    keep = healthy.any(axis=1)
    return FlightWindows(
        flight=log.name,
        imu_ids=ids,
        start_s=starts[keep],
        windows=windows[keep],
        healthy=healthy[keep],
        labels={k: v[keep] for k, v in labels.items()},
        stride_samples=settings.stride_samples,
        spec=spec,
    )


def _labels(log: FlightLog, starts: np.ndarray, task: str, settings: SampleSettings, spec: WindowSpec):
    """[M] for a scalar task, [M, 3] (forward, left, up) for displacement."""
    if task == DISPLACEMENT:
        return displacement_labels(log, starts, settings.correct_offset, spec).values
    return task_labels(log, starts, task, settings.correct_offset, spec)


def flight_paths(flights_dir: Path, folder: str) -> dict[int, Path]:
    """path number -> log file of every flight in ``flights_dir/folder``."""
    if folder not in FOLDERS:
        raise QuadnetError(f"unknown flight folder {folder!r}; choose one of {FOLDERS}")
    d = Path(flights_dir) / folder
    files = sorted(d.glob("path_*.mcap"))
    if not files:
        raise QuadnetError(f"no flight logs in {d}: run `trainer import-dataset` first")
    return {int(f.stem.split("_")[1]): f for f in files}
