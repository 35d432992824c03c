"""Which IMUs of an epoch disagree with the others, so that averaging them in would corrupt the estimate.

The four sensors are strapped to one airframe: their angular rates agree (gyro x correlation 0.996,
DATA.md) up to constant biases. So, with three IMUs at least:

- clock: each IMU's gyro window (its mean removed) against the per-sample median of the others'; its RMS
  difference over the others' own (a floor of 0.5 deg/s for hovering). Measured on the 39 four-IMU flights
  (4,488 windows): healthy p50 1.0, p99 2.5, p99.9 3.0; one IMU's clock 0.3 s off: p10 2.2, p50 6.3. The
  ratio is smoothed over epochs (half each), and an IMU past ``ratio`` is left out until it agrees again.
- rate: an IMU with a quarter fewer or more samples in the window than the others' median (a stream
  decimated to 60 Hz among 120 Hz ones aliases vibration: measured 0.88 m RMSE with it, 0.39 m without).

Assessing is apart from accepting, so that the tracker can assess an epoch on its prefixes, one sample
before the close (the latency-critical moment), and accept that verdict at the close when the same IMUs
arrived; the smoothing moves once per epoch either way. The medians over two or three IMUs are written
out: np.median and np.sort over such a short axis cost 100-300 us a call here, all of this about 30 us.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_GYR = slice(3, 6)
_FLOOR_DPS = 0.5
_RATE_TOLERANCE = 0.25
_OTHERS: dict[int, np.ndarray] = {}


def _others(n: int) -> np.ndarray:
    """[n, n-1]: row i the indices of every IMU but i."""
    got = _OTHERS.get(n)
    if got is None:
        got = _OTHERS[n] = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.intp)
    return got


def _median_of_rows(a: np.ndarray) -> np.ndarray:
    """The median over axis 1 of [n, m, ...]."""
    m = a.shape[1]
    if m == 2:
        return 0.5 * (a[:, 0] + a[:, 1])
    if m == 3:
        x, y, z = a[:, 0], a[:, 1], a[:, 2]
        return np.maximum(np.minimum(x, y), np.minimum(np.maximum(x, y), z))
    return np.median(a, axis=1)


def _median(values: list[float]) -> float:
    s = sorted(values)
    m = len(s) // 2
    return float(s[m]) if len(s) % 2 else 0.5 * (float(s[m - 1]) + float(s[m]))


@dataclass(frozen=True)
class Verdict:
    ids: tuple[int, ...]  # the IMUs assessed
    smoothed: dict[int, float]  # each one's ratio, smoothed, once accepted
    out: dict[int, str]  # IMU id -> why it is left out


class Agreement:
    def __init__(self, ratio: float) -> None:
        self.ratio = ratio
        self._smoothed: dict[int, float] = {}
        self.excluded: set[int] = set()  # left out at the last epoch (the heads leave them out too)

    def check(self, windows: dict[int, np.ndarray], counts: dict[int, int]) -> dict[int, str]:
        """IMU id -> why it is left out of this epoch (windows: [6, T] each, counts: samples inside)."""
        return self.accept(self.assess(windows, counts))

    def accept(self, verdict: Verdict) -> dict[int, str]:
        """The epoch's verdict taken: the smoothing moves on, and its IMUs left out are the excluded ones."""
        self._smoothed.update(verdict.smoothed)
        self.excluded = set(verdict.out)
        return verdict.out

    def assess(self, windows: dict[int, np.ndarray], counts: dict[int, int]) -> Verdict:
        """What ``check`` would decide, without changing anything (windows may lack their last column)."""
        ids = sorted(windows)
        n = len(ids)
        out: dict[int, str] = {}
        smoothed_now: dict[int, float] = {}
        if n < 3:
            return Verdict(tuple(ids), smoothed_now, out)
        median_count = _median([counts[i] for i in ids])
        for i in ids:
            if abs(counts[i] - median_count) > _RATE_TOLERANCE * median_count:
                out[i] = f"rate {counts[i]} samples vs {median_count:.0f}"
        gyr = np.stack([windows[i][_GYR] for i in ids])
        gyr -= gyr.mean(axis=2, keepdims=True)
        diff = gyr - _median_of_rows(gyr[_others(n)])
        errors = np.sqrt(np.einsum("ijk,ijk->i", diff, diff) / diff[0].size).tolist()
        for k, i in enumerate(ids):
            spread = max(_median([errors[j] for j in range(n) if j != k]), _FLOOR_DPS)
            ratio = errors[k] / spread
            previous = self._smoothed.get(i)
            smoothed = ratio if previous is None else 0.5 * (previous + ratio)
            smoothed_now[i] = smoothed
            if smoothed > self.ratio and i not in out:
                out[i] = f"gyro {smoothed:.1f}x the others' spread"
        if len(out) * 2 >= n:  # no majority to side with: keep everyone
            out = {}
        return Verdict(tuple(ids), smoothed_now, out)
