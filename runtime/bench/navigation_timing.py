"""The navigation filter's cost per epoch, offline (``quadnet.runtime.edge.navigation``): the test flight once
through the offline runner's tracker and models (``quadnet.runtime.edge.runner.capture_log``), then, per GNSS
plan, the same inputs into fresh filters, timed (best of several runs): the filter alone (its epoch step with
the epoch's fixes) and the navigator's whole epoch (heading, the model's motion, the filter, the estimate) as
the runtime's ``heading_position`` latency stage holds it.

    python -m quadnet.runtime.bench.navigation_timing [--models models/]     (also part of ``runtime bench``)
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

from quadnet.runtime.bench.plan import REALTIME_FLIGHT, flight_name
from quadnet.runtime.core.protocols import FixSchedule, GnssPlan, protocol_plan

REPEATS = 7


def _plans(duration_s: float) -> dict[str, GnssPlan]:
    return {
        "no fixes (dead reckoning)": GnssPlan(window_s=0.0),
        "10 Hz fixes throughout": GnssPlan(),
        "protocol C (lost from 25% to 75%)": protocol_plan("C", duration_s),
    }


def navigation(models_dir: Path, say: Callable[[str], None] = print, flight: Path = REALTIME_FLIGHT) -> dict:
    from quadnet.runtime.edge.diagnostics import Counters
    from quadnet.runtime.edge.navigation.navigator import Navigator
    from quadnet.runtime.edge.navigation.state import NavigationFilter
    from quadnet.runtime.edge.runner import capture_log

    capture = capture_log(flight, models_dir, "rda")
    assert capture.models is not None
    duration_s = (capture.log_end_ns - capture.log_start_ns) / 1e9
    out: dict = {"flight": flight_name(flight), "models": capture.models.label, "plans": {}}
    for name, plan in _plans(duration_s).items():
        # The filter's inputs as a navigator gives them: record them once.
        navigator = Navigator(capture.settings, capture.models.spec, Counters(), capture.models)
        calls = _recorded(navigator.filter)
        events = _planned(capture, plan)
        _feed(events, navigator)
        epochs = sum(1 for kind, _ in calls if kind == "step")
        filter_s = nav_s = float("inf")
        for _ in range(REPEATS):
            f = NavigationFilter(
                capture.settings.navigation, Counters(), capture.models.trajectory == "vertical"
            )
            t0 = time.perf_counter()
            for kind, args in calls:
                (f.step if kind == "step" else f.add_fix)(*args)
            filter_s = min(filter_s, time.perf_counter() - t0)
            n = Navigator(capture.settings, capture.models.spec, Counters(), capture.models)
            t0 = time.perf_counter()
            _feed(events, n)
            nav_s = min(nav_s, time.perf_counter() - t0)
        fixes = sum(1 for kind, _ in calls if kind == "fix")
        row = {
            "epochs": epochs,
            "fixes": fixes,
            "filter_us_per_epoch": 1e6 * filter_s / epochs,
            "navigator_us_per_epoch": 1e6 * nav_s / epochs,
        }
        out["plans"][name] = row
        say(
            f"navigation filter, {name}: {row['filter_us_per_epoch']:.1f} us per epoch with its fixes "
            f"({fixes} fixes, {epochs} epochs); heading, motion, filter and estimate "
            f"{row['navigator_us_per_epoch']:.1f} us"
        )
    out["filter_us_per_epoch_max"] = max(r["filter_us_per_epoch"] for r in out["plans"].values())
    return out


def _recorded(f) -> list[tuple]:
    """The filter's calls from now on, kept (kind, arguments) as they pass through."""
    calls: list[tuple] = []
    step, add_fix = f.step, f.add_fix

    def recorded_step(*args):
        calls.append(("step", args))
        return step(*args)

    def recorded_fix(*args):
        calls.append(("fix", args))
        return add_fix(*args)

    f.step, f.add_fix = recorded_step, recorded_fix
    return calls


def _planned(capture, plan: GnssPlan) -> list:
    """The captured epochs and the plan's fixes (its decisions made here, outside the timing)."""
    schedule = FixSchedule(plan)
    schedule.start(capture.log_start_ns)
    out = []
    for event in capture.events:
        if isinstance(event, tuple):
            log_time_ns, t_s, north, east, down, sigma_h, sigma_v = event
            offset = schedule.fix(log_time_ns)
            if offset is not None:
                out.append((t_s, north + offset[0], east + offset[1], down, sigma_h, sigma_v))
        else:
            out.append(event)
    return out


def _feed(events: list, navigator) -> None:
    for event in events:
        if isinstance(event, tuple):
            navigator.add_truth(*event)
        else:
            navigator.finish_epoch(event)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    args = parser.parse_args(argv)
    navigation(args.models)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
