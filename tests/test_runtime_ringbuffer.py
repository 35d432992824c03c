"""quadnet.runtime.edge.ringbuffer: preallocated per-IMU history, and spans that give the offline windows
exactly."""

from __future__ import annotations

import numpy as np

from quadnet.runtime.core.windows import WindowSpec, imu_window
from quadnet.runtime.edge.ringbuffer import ImuRing


def fill(ring: ImuRing, n: int, start: int = 0, step_us: int = 8333) -> np.ndarray:
    """n samples in batches of 1, 2, 3, ... (so that batches straddle the ring's end in every way)."""
    t_us = np.arange(start, start + n, dtype=np.int64) * step_us
    v = np.arange(start, start + n, dtype=np.float64)
    values = np.stack([v, v + 0.1, v + 0.2, -v, 2 * v, np.full(n, 0.5)], axis=1)
    stamps = 1000 + np.arange(start, start + n, dtype=np.int64)
    i, size = 0, 1
    while i < n:
        ring.extend(t_us[i : i + size], stamps[i : i + size], values[i : i + size], v[i : i + size] % 360)
        i, size = i + size, size % 7 + 1
    return t_us


def test_the_ring_keeps_the_newest_samples_in_order_after_wrapping() -> None:
    ring = ImuRing(16)
    fill(ring, 40)
    assert ring.count == 16 and ring.pushed == 40 and ring.last_t_us == 39 * 8333
    span = ring.span(0, 0.0, 39 * 8333 / 1e6)
    assert span is None  # the oldest held sample is 24: the buffer no longer reaches back to t = 0
    span = ring.span(0, 25 * 8333 / 1e6, 30 * 8333 / 1e6)
    assert span is not None
    assert np.array_equal(span.values[:, 0], np.arange(25, 31, dtype=float))
    assert np.array_equal(span.stamp_ns, 1000 + np.arange(25, 31))


def test_span_brackets_the_window_and_gives_the_whole_flight_window() -> None:
    spec = WindowSpec(sample_rate_hz=120.0, window_samples=120)
    ring = ImuRing(512)
    t_us = fill(ring, 400, step_us=8333)
    t_all = t_us / 1e6
    values_all = np.stack(
        [np.arange(400.0) + c for c in (0, 0.1, 0.2)]
        + [-np.arange(400.0), 2 * np.arange(400.0), np.full(400, 0.5)],
        axis=1,
    )
    for start_s in (0.0, 1.0, 2.0):
        grid = spec.grid_s(start_s)
        span = ring.span(0, float(grid[0]), float(grid[-1]))
        assert span is not None
        assert span.t_s[0] <= grid[0] and span.t_s[-1] >= grid[-1]
        assert span.t_s[1] > grid[0] and span.t_s[-2] < grid[-1]  # just the bracketing samples, no more
        live = imu_window(span.t_s, span.values, start_s, spec)
        offline = imu_window(t_all, values_all, start_s, spec)
        assert live is not None and np.array_equal(live, offline)


def test_span_is_none_before_the_data_reaches_the_window_end() -> None:
    ring = ImuRing(256)
    fill(ring, 100)
    assert ring.span(0, 0.0, 100 * 8333 / 1e6) is None
    assert ring.span(0, 0.0, 99 * 8333 / 1e6) is not None


def test_after_returns_each_sample_once() -> None:
    ring = ImuRing(256)
    fill(ring, 50)
    first = ring.after(0, -1.0, 20 * 8333 / 1e6)
    second = ring.after(0, float(first.t_s[-1]), 49 * 8333 / 1e6)
    assert len(first) == 21 and len(second) == 29
    assert np.array_equal(np.concatenate([first.values[:, 0], second.values[:, 0]]), np.arange(50.0))
