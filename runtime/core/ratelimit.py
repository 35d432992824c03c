"""Repeated diagnostics, rate-limited: what a hostile or broken peer can make a process say over and over (a
viewer sending garbage, a flood of refused drones, a sensor failing in a loop) must not fill a disk or bury
the one line that matters.

``RateLimit`` is a token bucket per key: ``burst`` events at once, then ``per_s`` a second; it counts what
it refused, so that the next line it lets through can say how many were left out. ``RateLimitFilter`` puts
one in front of a ``logging`` handler (the standard library's Filter protocol), keyed by logger and level,
so that any logger's output can go through it; ``limited`` does the same for a plain ``print`` to a stream.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Hashable
from typing import TextIO


class RateLimit:
    """``allow(key)``: True for at most ``burst`` calls at once and ``per_s`` a second after, per key. At
    most ``max_keys`` keys are remembered (the least recently used go), so memory is bounded whatever the
    keys are."""

    def __init__(
        self,
        per_s: float = 1.0,
        burst: int = 5,
        max_keys: int = 1024,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (per_s > 0 and burst >= 1 and max_keys >= 1):
            raise ValueError("RateLimit needs per_s > 0, burst >= 1 and max_keys >= 1")
        self.per_s = per_s
        self.burst = burst
        self.max_keys = max_keys
        self.clock = clock
        self._buckets: dict[Hashable, list[float]] = {}  # key -> [tokens, last refill time, suppressed]
        self.suppressed_total = 0

    def allow(self, key: Hashable = None) -> bool:
        now = self.clock()
        bucket = self._buckets.pop(key, None)
        if bucket is None:
            bucket = [float(self.burst), now, 0.0]
            if len(self._buckets) >= self.max_keys:
                del self._buckets[next(iter(self._buckets))]
        self._buckets[key] = bucket  # most recently used last
        bucket[0] = min(float(self.burst), bucket[0] + (now - bucket[1]) * self.per_s)
        bucket[1] = now
        if bucket[0] >= 1.0:
            bucket[0] -= 1.0
            return True
        bucket[2] += 1
        self.suppressed_total += 1
        return False

    def take_suppressed(self, key: Hashable = None) -> int:
        """How many ``allow(key)`` refused since the last call (for the line that says so)."""
        bucket = self._buckets.get(key)
        if bucket is None:
            return 0
        n, bucket[2] = int(bucket[2]), 0.0
        return n


def _with_count(text: str, suppressed: int) -> str:
    return f"{text} ({suppressed} more like it not shown)" if suppressed else text


class RateLimitFilter(logging.Filter):
    """A ``logging`` filter (for a handler or a logger): each (logger, level) gets its own ``RateLimit``
    bucket; a record let through after some were dropped says how many."""

    def __init__(self, limit: RateLimit | None = None) -> None:
        super().__init__()
        self.limit = limit or RateLimit()

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.name, record.levelno)
        if not self.limit.allow(key):
            return False
        suppressed = self.limit.take_suppressed(key)
        if suppressed:
            record.msg = _with_count(record.getMessage(), suppressed)
            record.args = ()
        return True


def limited(limit: RateLimit, key: Hashable, line: str, stream: TextIO) -> bool:
    """Print ``line`` to ``stream`` if ``limit`` allows ``key`` now (with the count of lines left out
    before it); True if printed."""
    if not limit.allow(key):
        return False
    print(_with_count(line, limit.take_suppressed(key)), file=stream, flush=True)
    return True


def route_logger(name: str, stream: TextIO, prefix: str, limit: RateLimit | None = None) -> logging.Handler:
    """``name``'s records (and its children's) to ``stream`` as ``prefix: message`` lines, rate-limited,
    not passed on to the root logger (a library's per-message errors, e.g. foxglove-sdk's about a viewer
    sending garbage). Returns the handler (``logging.getLogger(name).removeHandler`` undoes it)."""
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter(f"{prefix}: %(message)s"))
    handler.addFilter(RateLimitFilter(limit))
    logger = logging.getLogger(name)
    logger.addHandler(handler)
    logger.propagate = False
    return handler
