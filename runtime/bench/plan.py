"""What the bench plays and for how long: the flights, a full run's plan and ``--quick``'s."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from quadnet.runtime.core.shipped import flights_dir

FLIGHTS = flights_dir()  # data/flights in a checkout; the wheel ships the two flights below
REALTIME_FLIGHT = FLIGHTS / "horizontal" / "path_04.mcap"
# Each trajectory's test flight (never trained on): the inference timing's windows and the int8 accuracy.
TEST_FLIGHTS = {
    "horizontal": FLIGHTS / "horizontal" / "path_04.mcap",
    "vertical": FLIGHTS / "vertical" / "path_09.mcap",
}

# What the README's table is judged against (``report.targets``, issue 20's); a fleet step holds at
# fleet_p99_ms. Unsuffixed: batched input (the default); ``_single``: one ImuSample per message.
TARGETS = {
    "realtime_p50_ms": 0.8,
    "realtime_p99_ms": 2.5,
    "realtime_single_p50_ms": 1.2,
    "realtime_single_p99_ms": 4.0,
    "cpu_pct_per_drone": 0.5,
    "cpu_pct_per_drone_single": 2.0,
    "peak_rss_mb": 150.0,
    "torch_over_onnxruntime": 3.0,
    "fleet_drones": 300,
    "fleet_drones_single": 125,
    "fleet_p99_ms": 50.0,
    # The navigation filter's per-epoch cost with its fixes (issue 18), offline, us.
    "navigation_filter_us": 100.0,
    "stage_close_ms": 0.2,
    "stage_models_ms": 0.35,
    "stage_heading_position_ms": 0.08,
    "stage_publish_ms": 0.1,
}


@dataclass(frozen=True)
class Plan:
    """How long each part runs (the default about 25 minutes on 2 cores with a baseline beside;
    ``--quick``: seconds)."""

    realtime_s: float = 185.0  # one drone at real time, each input kind (and the baseline's)
    whole_s: float = 125.0  # the same with --no-streaming, for the side-by-side
    fast_speed: float = 20.0
    fast_s: float = 305.0  # flight seconds at fast_speed
    inference_calls: int = 400
    torch_budget_s: float = 10.0  # per model and torch thread setting
    fleet_start: int = 300  # batched input
    fleet_start_single: int = 125
    fleet_start_baseline: int = 75  # the baseline's runtime on single samples (today's code held 75)
    fleet_max: int = 500
    fleet_s: float = 60.0
    fleet_stagger_s: float = 1.0
    fleet_steps: int = 3  # per search (one per input kind and code)
    # One drone at real time beside a hostile load (quadnet.runtime.bench.flood): its latency, the runtime's
    # RSS.
    hostile_s: float = 60.0
    hostile_foreign_drones: int = 10_000
    hostile_malformed_per_s: float = 2000.0
    start_margin_s: float = 3.0
    drain_idle_s: float = 1.0
    budget_s: float = 1800.0  # no new fleet step once this much time is used


QUICK = Plan(
    realtime_s=5.0,
    hostile_s=6.0,
    hostile_foreign_drones=500,
    hostile_malformed_per_s=200.0,
    whole_s=5.0,
    fast_s=30.0,
    inference_calls=40,
    torch_budget_s=1.0,
    fleet_start=2,
    fleet_start_single=2,
    fleet_start_baseline=2,
    fleet_max=2,
    fleet_s=3.0,
    fleet_steps=1,
    start_margin_s=1.5,
    drain_idle_s=0.5,
    budget_s=120.0,
)


def flight_name(path: Path) -> str:
    """``horizontal/path_04`` for data/flights/horizontal/path_04.mcap."""
    return f"{path.parent.name}/{path.stem}"
