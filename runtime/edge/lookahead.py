"""An IMU's window built one sample ahead (its prefix): everything but its last grid point, so that the
epoch's close, the latency-critical moment, only interpolates that point from the newest samples.

When an IMU's sample reaches the window's second-to-last grid time, the ring buffer already holds every sample
that the first T-1 grid points, the coverage check and the yaw inside the window depend on up to there
(``quadnet.runtime.core.windows.resample`` interpolates each grid point from the two samples around it only).
At the close the samples that came since (usually one) complete the window: the last gap checks, the last
point with ``np.interp``'s own formula (checked bit for bit against it in the tests), the stamps and yaws. The
result is exactly ``quadnet.runtime.core.windows.imu_window`` on the whole span.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadnet.runtime.core.windows import WindowSpec, covers, resample
from quadnet.runtime.edge.ringbuffer import ImuRing


@dataclass(frozen=True)
class WindowPrefix:
    epoch: int
    pushed: int  # the ring's pushed count when built: the samples after it are the ones that came since
    window: np.ndarray | None  # float64 [C, T-1]; None: the span does not cover the window (a gap)
    stamp_ns: int  # the largest timestamp_ns so far
    yaw_deg: np.ndarray  # yaws of the samples inside the window so far
    last_t_s: float  # the newest sample's time and values (the left end of the last interpolation)
    last_values: tuple[float, ...]


def build_prefix(
    ring: ImuRing, epoch: int, origin_us: int, grid: np.ndarray, spec: WindowSpec
) -> WindowPrefix | None:
    """The prefix of the window on ``grid``; None when it cannot be built (the caller does it all at the
    close). The ring's newest sample must be the first one at or after ``grid[-2]``."""
    start_s, last_s = float(grid[0]), float(grid[-1])
    span = ring.span(origin_us, start_s, float(grid[-2]))
    if span is None or len(span) < 2 or span.t_s[-1] != (ring.last_t_us - origin_us) / 1e6:
        return None  # (not the newest: a sample reached grid[-2] before this epoch was the current one)
    head = grid[:-1]
    ok = covers(span.t_s, head, spec.max_gap_s)
    inside = (span.t_s >= start_s) & (span.t_s <= last_s)
    return WindowPrefix(
        epoch=epoch,
        pushed=ring.pushed,
        window=resample(span.t_s, span.values, head) if ok else None,
        stamp_ns=int(span.stamp_ns.max()),
        yaw_deg=span.yaw_deg[inside],
        last_t_s=float(span.t_s[-1]),
        last_values=tuple(float(v) for v in span.values[-1]),
    )


def complete_window(
    prefix: WindowPrefix,
    staged_t_us: list[int],
    staged_stamp_ns: list[int],
    staged_values: list[tuple[float, ...]],
    origin_us: int,
    grid: np.ndarray,
    spec: WindowSpec,
) -> tuple[np.ndarray | None, int, list[float]] | None:
    """(window or None for a gap, largest stamp, the yaws inside the window of the samples since the
    prefix) from the prefix and the samples staged since it (values: 6 channels then yaw); None when they
    do not reach the window's end."""
    start_s, last_s = float(grid[0]), float(grid[-1])
    ok = prefix.window is not None
    stamp = prefix.stamp_ns
    prev_t, prev_v = prefix.last_t_s, prefix.last_values
    yaws: list[float] = []
    for t_us, stamp_ns, values in zip(staged_t_us, staged_stamp_ns, staged_values, strict=True):
        t = (t_us - origin_us) / 1e6
        if t - prev_t > spec.max_gap_s:
            ok = False
        stamp = max(stamp, stamp_ns)
        if start_s <= t <= last_s:
            yaws.append(values[6])
        if t >= last_s:
            break
        prev_t, prev_v = t, values
    else:
        return None
    if not ok:
        return None, stamp, yaws
    assert prefix.window is not None
    n = len(prefix.last_values)
    window = np.empty((n, prefix.window.shape[1] + 1))
    window[:, :-1] = prefix.window
    if t == last_s:
        window[:, -1] = values[:n]
    else:
        # np.interp's formula for a point strictly inside [prev_t, t]: slope * (x - x0) + y0.
        for c in range(n):
            slope = (values[c] - prev_v[c]) / (t - prev_t)
            window[c, -1] = slope * (last_s - prev_t) + prev_v[c]
    return window, stamp, yaws
