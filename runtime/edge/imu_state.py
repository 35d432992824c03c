"""One IMU inside the tracker: its ring buffer, the samples staged since the last write to it, its window
prefix (built one sample ahead, ``quadnet.runtime.edge.lookahead``) and, at an epoch's close, its window.

Per sample only lists are appended (by the tracker); the staged samples go into the numpy ring in bulk when an
epoch needs them (``commit``): a few numpy calls per batch instead of nine scalar writes per sample, the hot
path of a fleet.
"""

from __future__ import annotations

import math

import numpy as np

from quadnet.runtime.core.heading import YawSums, yaw_sums
from quadnet.runtime.core.windows import WindowSpec, imu_window
from quadnet.runtime.edge.clocks import ImuClock
from quadnet.runtime.edge.lookahead import WindowPrefix, build_prefix, complete_window
from quadnet.runtime.edge.ringbuffer import ImuRing, Span

# Staged samples of one IMU are written to its ring at the latest when this many are waiting.
STAGE_LIMIT = 256

# (window or None for a gap, its largest stamp, its yaw sums, samples inside, the prefix it continued)
Window = tuple[np.ndarray | None, int, YawSums, int, WindowPrefix | None]


class ImuState:
    __slots__ = (
        "ahrs_done_s",
        "clock",
        "last_t_s",
        "prefix",
        "prefix_epoch",
        "ring",
        "silent",
        "staged_stamp",
        "staged_t",
        "staged_values",
        "yaw_sums",
    )

    def __init__(self, capacity: int) -> None:
        self.ring = ImuRing(capacity)
        self.clock = ImuClock()  # the tracker's Clocks gives the IMU's registered one
        self.last_t_s = -math.inf
        # Left out of an epoch it did not reach in time, and not waited for until it catches up.
        self.silent = False
        self.staged_t: list[int] = []
        self.staged_stamp: list[int] = []
        self.staged_values: list[tuple[float, ...]] = []  # acc xyz, gyr xyz, yaw
        self.prefix: WindowPrefix | None = None
        self.prefix_epoch = -1  # the epoch a prefix was tried for (prefix None: it could not be built)
        self.yaw_sums: YawSums | None = None  # the prefix's yaw sums
        self.ahrs_done_s = -math.inf  # AHRS heading: samples up to here were handed out

    def commit(self) -> ImuRing:
        """The ring with every staged sample written to it."""
        if self.staged_t:
            values = np.array(self.staged_values, np.float64)
            self.ring.extend(
                np.array(self.staged_t, np.int64),
                np.array(self.staged_stamp, np.int64),
                values[:, :6],
                values[:, 6],
            )
            self.staged_t.clear()
            self.staged_stamp.clear()
            self.staged_values.clear()
        return self.ring

    def build_prefix(self, epoch: int, origin_us: int, grid: np.ndarray, spec: WindowSpec) -> bool:
        """All of the epoch's window this IMU's samples give before its last grid point; True when built."""
        self.prefix_epoch = epoch
        self.prefix = build_prefix(self.commit(), epoch, origin_us, grid, spec)
        self.yaw_sums = None if self.prefix is None else yaw_sums(self.prefix.yaw_deg)
        return self.prefix is not None

    def ahrs_samples(self, origin_us: int, last_s: float) -> Span:
        """Every sample up to ``last_s`` not handed out yet (the AHRS advances over each sample once)."""
        new = self.commit().after(origin_us, self.ahrs_done_s, last_s)
        if len(new):
            self.ahrs_done_s = float(new.t_s[-1])
        return new

    def window(self, epoch: int, origin_us: int, grid: np.ndarray, spec: WindowSpec) -> Window | None:
        """The epoch's window of an IMU that reached its end, from its prefix and the samples since when
        nothing was written to the ring in between, else from the ring; None when the samples do not
        cover the window at all."""
        start_s, last_s = float(grid[0]), float(grid[-1])
        pre = self.prefix
        if pre is not None and self.prefix_epoch == epoch and pre.pushed == self.ring.pushed:
            got = complete_window(
                pre, self.staged_t, self.staged_stamp, self.staged_values, origin_us, grid, spec
            )
            if got is not None:
                window, stamp, new_yaws = got
                sums = self.yaw_sums.extend(new_yaws) if self.yaw_sums is not None else yaw_sums(new_yaws)
                return window, stamp, sums, pre.yaw_deg.size + len(new_yaws), pre
        span = self.commit().span(origin_us, start_s, last_s)
        if span is None:
            return None
        inside = (span.t_s >= start_s) & (span.t_s <= last_s)
        window = imu_window(span.t_s, span.values, start_s, spec)
        return window, int(span.stamp_ns.max()), yaw_sums(span.yaw_deg[inside]), int(inside.sum()), None
