"""The largest fleet one runtime holds: N drones (distinct ids, spread over a few publisher processes,
different flights, starts spread over one epoch) into one runtime for ``plan.fleet_s`` each step; N goes up
a ladder while a step holds, down when it does not, then between the largest held and the smallest failed.
Held = p99 <= 50 ms, nothing lost (sent == handled), every drone's epochs out, the publishers on schedule."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from quadnet.runtime.bench.plan import FLIGHTS, TARGETS, Plan, flight_name
from quadnet.runtime.bench.scenario import ScenarioResult, run_scenario, scenario

LADDER = (1, 2, 3, 5, 10, 25, 50, 75, 100, 125, 150, 200, 250, 300, 400, 500)
P99_MS = TARGETS["fleet_p99_ms"]
MAX_LATE_S = 0.25  # publishers further behind their schedule than this did not offer the load


def held(r: ScenarioResult) -> tuple[bool, str]:
    """Whether a step held, and why not."""
    problems = []
    if not r.latency_ms["p99"] <= P99_MS:
        problems.append(f"p99 {r.latency_ms['p99']:.1f} ms > {P99_MS:.0f} ms")
    if r.lost or r.unprocessed:
        problems.append(f"{r.lost} sample(s) not handled, {r.unprocessed} left at shutdown")
    if r.drones_seen < r.drones or r.estimates_min_per_drone < max(1, int(r.flight_s_per_drone) - 2):
        problems.append(f"estimates missing ({r.drones_seen} drones seen, min {r.estimates_min_per_drone})")
    if r.publishers_max_late_s > MAX_LATE_S:
        problems.append(f"publishers {r.publishers_max_late_s:.2f} s behind schedule")
    if any(r.dropped.values()):
        problems.append(f"samples dropped {r.dropped}")
    return not problems, "; ".join(problems) or "held"


def _next_size(ladder: list[int], largest_held: int | None, smallest_failed: int | None) -> int | None:
    left = [m for m in ladder if m > (largest_held or 0) and (smallest_failed is None or m < smallest_failed)]
    if not left:
        return None
    if smallest_failed is None:  # up the ladder while it holds
        return left[0]
    if largest_held is None:  # down: about half of the size that failed
        return max([m for m in left if m <= smallest_failed // 2] or left[:1])
    return left[len(left) // 2]  # between the largest held and the smallest failed


def fleet_search(
    models: Path,
    plan: Plan,
    work: Path,
    cpus: tuple[int, ...],
    t_start: float,
    say: Callable[[str], None],
    single_samples: bool = False,
    code: Path | None = None,
    label: str = "",
) -> dict:
    """The search for one input kind (``single_samples``) and one checkout's runtime (``code``), from
    the plan's first size for that kind."""
    flights = tuple(sorted((FLIGHTS / "horizontal").glob("path_*.mcap")))
    first = plan.fleet_start_single if single_samples else plan.fleet_start
    if code is not None:
        first = plan.fleet_start_baseline
    first = min(max(1, first), plan.fleet_max)
    ladder = sorted({*(n for n in LADDER if n <= plan.fleet_max), first, plan.fleet_max})
    steps: list[dict] = []
    largest_held: int | None = None
    smallest_failed: int | None = None
    n: int | None = first
    while n is not None and len(steps) < plan.fleet_steps:
        if time.monotonic() - t_start + plan.fleet_s + 15 + 0.05 * n > plan.budget_s:
            say(f"fleet: no time left for a {n}-drone step within the bench's budget")
            break
        say(f"fleet{label}: {n} drones for {plan.fleet_s:.0f} s")
        step = scenario(
            f"fleet{n}{label.replace(' ', '-')}",
            n,
            flights,
            1.0,
            plan.fleet_s,
            plan.fleet_stagger_s,
            models,
            plan,
            single_samples=single_samples,
            code=code,
        )
        r = run_scenario(step, work, cpus)
        ok, why = held(r)
        steps.append({**r.as_dict(), "held": ok, "verdict": why})
        say(f"{r.line()} -> {why}")
        if ok:
            largest_held = max(largest_held or 0, n)
        else:
            smallest_failed = min(smallest_failed or n, n)
        n = _next_size(ladder, largest_held, smallest_failed)
    best = next((s for s in steps if s["held"] and s["drones"] == largest_held), None)
    return {
        "max_drones": largest_held or 0,
        "smallest_failed": smallest_failed,
        "input_kind": "single" if single_samples else "batched",
        "code": "this checkout" if code is None else str(code),
        "criterion": "p99 <= 50 ms, every sample handled, every drone's epochs out, publishers on schedule",
        "duration_s_per_step": plan.fleet_s,
        "stagger_s": plan.fleet_stagger_s,
        "flights": sorted({flight_name(f) for f in flights}),
        "held_step": best,
        "steps": steps,
    }
