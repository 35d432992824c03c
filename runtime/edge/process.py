"""Process-wide concerns of a serving command: signals and the garbage collector."""

from __future__ import annotations

import gc
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

# The exit status of a command that a signal stopped before it finished: the shell's 128 + the signal (130
# SIGINT, 143 SIGTERM), so that a script or a service manager can tell an unfinished replay from a finished
# one. A serving command (the runtime without --replay, the router, the bridge) has no end of its own:
# SIGINT/SIGTERM is how it stops, with 0.
EXIT_INTERRUPTED = 128 + signal.SIGINT
EXIT_TERMINATED = 128 + signal.SIGTERM
# A publisher that ran to its end but delivered nothing (no subscriber matched any of its messages).
EXIT_UNDELIVERED = 1


def exit_status(caught: list[int]) -> int:
    """What a command that ends by itself returns once done or stopped: 0, or 128 + the first signal that
    stopped it (EXIT_INTERRUPTED, EXIT_TERMINATED)."""
    return 128 + caught[0] if caught else 0


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[list[int]]:
    """SIGINT/SIGTERM set ``stop`` (and are recorded in the yielded list) instead of raising; only in the
    main thread (``main`` may be called from another one, e.g. a test)."""
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return

    def handler(signum: int, _frame: object) -> None:
        caught.append(signum)
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield caught
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextmanager
def long_lived_heap() -> Iterator[None]:
    """While serving: what is loaded so far (onnxruntime, numpy, protobuf, the models) out of the garbage
    collector's sight, and collections far rarer (thresholds 20000/20/20 instead of Python's 700/10/10),
    because the hot path makes short-lived tuples by the ten thousand per second (measured, 100 drones: max
    latency 36 vs 51 ms, p99 31 vs 33 ms). Python's settings come back after (``main`` may run inside
    another program; one that froze objects itself keeps them frozen and the heap is not frozen here)."""
    threshold = gc.get_threshold()
    freeze = gc.get_freeze_count() == 0
    if freeze:
        gc.freeze()
    gc.set_threshold(20_000, 20, 20)
    try:
        yield
    finally:
        gc.set_threshold(*threshold)
        if freeze:
            gc.unfreeze()


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name
