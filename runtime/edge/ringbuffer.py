"""Per-IMU preallocated ring buffers of samples on the sensor's own (unwrapped) clock.

``extend`` writes batches of samples into preallocated arrays (no allocation per sample); ``span`` copies out,
once per epoch, the samples that bracket a window, which ``quadnet.runtime.core.windows.imu_window`` turns
into exactly the window it would build from the whole flight's arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadnet.runtime.core.errors import QuadnetError

N_VALUES = 6  # quadnet.runtime.core.windows.CHANNELS: acc x y z (m/s^2), gyr x y z (deg/s)
_TAIL = 256  # samples searched first by span(): two windows at 120 Hz


@dataclass(frozen=True)
class Span:
    """Samples of one IMU in time order. ``t_s`` on the common time base (seconds from the origin)."""

    t_s: np.ndarray  # float64 [n]
    stamp_ns: np.ndarray  # int64 [n]: timestamp_ns of each sample (publish wall clock, or log time)
    values: np.ndarray  # float64 [n, 6]
    yaw_deg: np.ndarray  # float64 [n]: the sensor's own ENU yaw, NaN where the sample had no orientation

    def __len__(self) -> int:
        return int(self.t_s.size)


class ImuRing:
    """Fixed-capacity history of one IMU; samples must be pushed with increasing ``t_us``."""

    def __init__(self, capacity: int) -> None:
        if capacity < 2:
            raise QuadnetError(f"ring buffer capacity must be >= 2, got {capacity}")
        self.capacity = capacity
        self._t_us = np.zeros(capacity, np.int64)
        self._stamp_ns = np.zeros(capacity, np.int64)
        self._values = np.zeros((capacity, N_VALUES), np.float64)
        self._yaw_deg = np.full(capacity, np.nan)
        self._head = 0  # next slot to write
        self.count = 0  # samples held (<= capacity)
        self.pushed = 0  # samples ever pushed
        self.last_t_us = 0  # valid when pushed > 0

    def extend(self, t_us: np.ndarray, stamp_ns: np.ndarray, values: np.ndarray, yaw_deg: np.ndarray) -> None:
        """Append n samples (arrays [n], [n], [n, 6], [n]) in increasing ``t_us``: the tracker stages samples
        in lists and writes them here in bulk, a few numpy calls per batch instead of nine scalar writes per
        sample."""
        n = int(t_us.size)
        if n == 0:
            return
        keep = min(n, self.capacity)
        start = (self._head + n - keep) % self.capacity
        first = min(keep, self.capacity - start)
        columns = (
            (self._t_us, t_us),
            (self._stamp_ns, stamp_ns),
            (self._values, values),
            (self._yaw_deg, yaw_deg),
        )
        for dst, src in columns:
            dst[start : start + first] = src[n - keep : n - keep + first]
            dst[: keep - first] = src[n - keep + first :]
        self._head = (self._head + n) % self.capacity
        self.count = min(self.count + n, self.capacity)
        self.pushed += n
        self.last_t_us = int(t_us[-1])

    def _order(self) -> np.ndarray:
        """Slot indices of the held samples, oldest first."""
        start = self._head - self.count
        return np.arange(start, start + self.count) % self.capacity

    def _newest(self, n: int) -> slice | np.ndarray:
        """Slots of the newest ``n`` held samples, oldest first: a slice where they do not wrap."""
        start = self._head - n
        if start >= 0:
            return slice(start, self._head)
        return np.arange(start, self._head) % self.capacity

    def span(self, origin_us: int, from_s: float, to_s: float) -> Span | None:
        """The samples from the last one at or before ``from_s`` to the first one at or after ``to_s``
        (times ``(t_us - origin_us) / 1e6``, as the offline windows compute them). None when the buffer
        does not reach back to ``from_s`` or forward to ``to_s``.

        The newest ``_TAIL`` samples are searched first (a window is at the end of the buffer), all of
        them only when those do not reach back to ``from_s``: the same samples, a fraction of the work."""
        if self.count == 0:
            return None
        n = min(self.count, _TAIL)
        while True:
            order = self._newest(n)
            t_s = (self._t_us[order] - origin_us) / 1e6
            lo = int(np.searchsorted(t_s, from_s, side="right")) - 1
            if lo >= 0 or n == self.count:
                break
            n = self.count
        hi = int(np.searchsorted(t_s, to_s, side="left"))
        if lo < 0 or hi >= t_s.size:
            return None
        if isinstance(order, slice):
            pick: slice | np.ndarray = slice(order.start + lo, order.start + hi + 1)
        else:
            pick = order[lo : hi + 1]
        return Span(
            t_s=t_s[lo : hi + 1],
            stamp_ns=self._stamp_ns[pick],
            values=self._values[pick],
            yaw_deg=self._yaw_deg[pick],
        )

    def after(self, origin_us: int, after_s: float, upto_s: float) -> Span:
        """Every held sample with ``after_s < t_s <= upto_s`` (the AHRS advances over each sample once)."""
        order = self._order()
        t_s = (self._t_us[order] - origin_us) / 1e6
        lo = int(np.searchsorted(t_s, after_s, side="right"))
        hi = int(np.searchsorted(t_s, upto_s, side="right"))
        pick = order[lo:hi]
        return Span(
            t_s=t_s[lo:hi],
            stamp_ns=self._stamp_ns[pick],
            values=self._values[pick],
            yaw_deg=self._yaw_deg[pick],
        )
