"""One benchmark scenario: replay processes -> one runtime process -> the subscriber process, over
loopback Zenoh, every process pinned to the bench's CPUs (``quadnet.runtime.bench.processes``).

    replay (N drones over P processes, each a flight looped for duration_s, started in step on the wall
    clock and spread over stagger_s) --> runtime --drone '*' --> subscriber (receive time - window_end_ns)

The runtime's CPU is counted from the flight start to the last estimate; its counters, drops and latency
stages come from the diagnostics record it writes at exit (``runtime --diagnostics``,
``quadnet.runtime.edge.diagnostics``); the publishers' sent counts are compared with what it handled, and the
publishers report how far they fell behind their schedule, so that a run whose publishers could not offer
the load is not taken for one the runtime held.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from quadnet.runtime.bench.plan import Plan, flight_name
from quadnet.runtime.bench.processes import Child, machine_busy_s, own_cpu_s, proc_cpu_s, proc_peak_rss_mb
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.edge.diagnostics import read_record
from quadnet.runtime.edge.transport import LOOPBACK, free_port

# The replay's last line: how many messages it sent and how far behind its schedule it fell at worst.
REPLAY_DONE = r"replay: [^:]+: (\d+) messages .*at worst ([\d.]+) ms behind"


@dataclass(frozen=True)
class Scenario:
    name: str
    drones: int
    flights: tuple[Path, ...]  # publisher p plays flights[p % len(flights)]
    publishers: int
    speed: float
    duration_s: float  # flight seconds per drone (the flight looped, clocks continued)
    stagger_s: float  # the drones' starts spread evenly over this long
    models_dir: Path
    trajectory: str = "horizontal"
    mode: str = "rda"
    int8: bool = False
    streaming: bool = True  # False: the runtime runs with --no-streaming (the whole models at the close)
    start_margin_s: float = 3.0  # for the publishers to come up before the common start
    drain_idle_s: float = 1.0  # after the publishers end: no new estimate for this long = all in
    # Hostile load beside the drones (quadnet.runtime.bench.flood): (foreign drone ids, malformed payloads per
    # second), from 2 s after the flight start to its end; None: none.
    flood: tuple[int, float] | None = None
    # The publishers' input kind: False, ImuBatch messages (the replay's default); True, one ImuSample each.
    single_samples: bool = False
    # The runtime process runs this checkout's code (e.g. main's, for a side by side in the same run);
    # None: this one's. The publishers and the subscriber are always this code's.
    code: Path | None = None


def scenario(
    name: str,
    drones: int,
    flights: tuple[Path, ...],
    speed: float,
    duration_s: float,
    stagger_s: float,
    models: Path,
    plan: Plan,
    streaming: bool = True,
    single_samples: bool = False,
    code: Path | None = None,
) -> Scenario:
    """A scenario with the plan's margins; a fleet's drones spread over 2-4 publisher processes."""
    return Scenario(
        name=name,
        drones=drones,
        flights=flights,
        publishers=1 if drones == 1 else max(2, min(4, math.ceil(drones / 50))),
        speed=speed,
        duration_s=duration_s,
        stagger_s=stagger_s,
        models_dir=models,
        streaming=streaming,
        single_samples=single_samples,
        code=code,
        start_margin_s=plan.start_margin_s,
        drain_idle_s=plan.drain_idle_s,
    )


@dataclass
class ScenarioResult:
    name: str
    drones: int
    publishers: int
    speed: float
    flight_s_per_drone: float
    input_kind: str  # "batched" (ImuBatch) or "single" (ImuSample)
    code: str  # "this checkout" or the other checkout's directory
    flights: list[str]
    wall_s: float  # flight start to last estimate
    latency_ms: dict[str, float]
    estimates: int
    estimates_min_per_drone: int
    drones_seen: int
    sent: int
    received: int
    # The publishers' samples the runtime did not handle; None beside a flood (its messages count as handled).
    lost: int | None
    unprocessed: int
    dropped: dict[str, int]
    runtime_cpu_s: float
    cpu_pct_per_drone: float  # of one core, while the flight played
    cpu_s_per_flight_s_per_drone: float
    peak_rss_mb: float
    publishers_max_late_s: float
    other_load_cores: float  # CPU the machine spent outside this scenario's processes, in cores
    # the record's counters with its totals (drones, received, behind_batches)
    runtime_counters: dict[str, int] = field(default_factory=dict)
    # p50 of each stage inside the runtime (quadnet.runtime.edge.diagnostics.STAGES), ms; the subscriber's hop
    # is the rest.
    stages_ms: dict[str, float] = field(default_factory=dict)
    # the runtime's own latency, last sample's publish -> its estimate handed to Zenoh (the record's)
    runtime_latency_ms: dict[str, float] = field(default_factory=dict)
    fleet_counters: dict[str, int] = field(default_factory=dict)  # foreign drones dropped, evicted

    def as_dict(self) -> dict:
        return asdict(self)

    def line(self) -> str:
        lat = self.latency_ms
        return (
            f"{self.name}: {self.drones} drone(s) x {self.flight_s_per_drone:.0f} s at {self.speed:g}x: "
            f"{self.estimates} estimates, latency p50 {lat['p50']:.2f} p99 {lat['p99']:.2f} max "
            f"{lat['max']:.2f} ms; runtime CPU {self.cpu_pct_per_drone:.2f}% of a core per drone, peak RSS "
            f"{self.peak_rss_mb:.0f} MB; sent {self.sent} handled {self.received}; publishers at worst "
            f"{self.publishers_max_late_s * 1e3:.1f} ms late; other load {self.other_load_cores:.2f} cores"
        )


def percentiles_ms(latency_ns: list[int] | np.ndarray) -> dict[str, float]:
    lat = np.asarray(latency_ns, np.float64) / 1e6
    if lat.size == 0:
        return {"count": 0, **dict.fromkeys(("p50", "p90", "p99", "max", "mean"), math.nan)}
    p50, p90, p99 = np.percentile(lat, [50, 90, 99])
    return {
        "count": int(lat.size),
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(lat.max()),
        "mean": float(lat.mean()),
    }


_MAX_DRONES = 128  # the runtime's default --max-drones: a larger fleet raises it


def _runtime_args(s: Scenario, endpoint: str, diagnostics: Path) -> list[str]:
    return [
        "quadnet.runtime.cli",
        *("--models", str(s.models_dir.resolve()), "--mode", s.mode, "--trajectory", s.trajectory),
        *("--drone", "*", "--quiet", "--listen", endpoint, "--diagnostics", str(diagnostics)),
        *(["--max-drones", str(s.drones)] if s.drones > _MAX_DRONES else []),
        *(["--int8"] if s.int8 else []),
        *([] if s.streaming else ["--no-streaming"]),
    ]


def _replay_args(s: Scenario, p: int, publishers: int, start_at: float, endpoint: str) -> list[str]:
    """Publisher ``p`` of ``publishers``: every publishers-th drone, its share of the stagger."""
    ids = [arg for j in range(p, s.drones, publishers) for arg in ("--drone", f"d{j:03d}")]
    return [
        *("quadnet.runtime.cli", "replay", str(s.flights[p % len(s.flights)]), *ids),
        *("--speed", str(s.speed), "--duration-s", str(s.duration_s)),
        *("--start-at", f"{start_at + s.stagger_s * p / s.drones:.6f}"),
        *("--stagger-s", f"{s.stagger_s * publishers / s.drones:.9f}"),
        *("--wait-s", "30", "--give-up-late-s", "5", "--connect", endpoint),
        *(["--single-samples"] if s.single_samples else []),
    ]


def run_scenario(s: Scenario, workdir: Path, cpus: tuple[int, ...]) -> ScenarioResult:
    """Start the processes, play the flights, stop everything; the figures."""
    workdir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/{LOOPBACK}:{free_port()}"
    diagnostics_path = workdir / f"{s.name}-diagnostics.json"
    diagnostics_path.unlink(missing_ok=True)  # a record left by an earlier run must not be read
    children: list[Child] = []
    busy0, own0 = machine_busy_s(), own_cpu_s()
    t_begin = time.monotonic()
    try:
        runtime = Child(
            f"{s.name}-runtime", _runtime_args(s, endpoint, diagnostics_path), workdir, cpus, cwd=s.code
        )
        children.append(runtime)
        runtime.wait_line(r" runtime: ready", 60)
        arrivals_path = workdir / f"{s.name}-subscriber.json"
        subscriber = Child(
            f"{s.name}-subscriber",
            ["quadnet.runtime.bench.subscriber", "--out", str(arrivals_path), "--connect", endpoint],
            workdir,
            cpus,
        )
        children.append(subscriber)
        subscriber.wait_line(r"^subscriber: ready", 30)
        publishers = min(s.publishers, s.drones)
        start_at = time.time() + s.start_margin_s + 0.01 * s.drones
        replays = [
            Child(f"{s.name}-replay{p}", _replay_args(s, p, publishers, start_at, endpoint), workdir, cpus)
            for p in range(publishers)
        ]
        children.extend(replays)
        if s.flood is not None:
            foreign, rate = s.flood
            flood_args = [
                *(
                    "quadnet.runtime.bench.flood",
                    "--foreign-drones",
                    str(foreign),
                    "--malformed-per-s",
                    str(rate),
                ),
                *(
                    "--duration-s",
                    str(max(1.0, s.duration_s / s.speed - 2.0)),
                    "--start-at",
                    f"{start_at + 2:.6f}",
                ),
                *("--connect", endpoint),
            ]
            children.append(Child(f"{s.name}-flood", flood_args, workdir, cpus))
        time.sleep(max(0.0, start_at - time.time()))
        cpu0, t0 = proc_cpu_s(runtime.pid), time.monotonic()
        play_s = s.duration_s / s.speed
        _show_progress(subscriber, replays, s, play_s)
        sent, late = 0, 0.0
        for r in replays:
            if r.wait(play_s + 60 + 0.05 * s.drones) != 0:
                raise QuadnetError(f"bench: {r.name} failed:\n{r.tail()}")
            m = r.wait_line(REPLAY_DONE, 5)
            sent += int(m.group(1))
            late = max(late, float(m.group(2)) / 1e3)
        _wait_idle(subscriber, idle_s=s.drain_idle_s, timeout_s=10 if late > 1 else 30)
        if runtime.proc.poll() is not None:
            raise QuadnetError(f"bench: {runtime.name} exited early:\n{runtime.tail()}")
        cpu1, t1 = proc_cpu_s(runtime.pid), time.monotonic()
        rss = proc_peak_rss_mb(runtime.pid)
        if runtime.stop(15) != 0:
            raise QuadnetError(f"bench: {runtime.name} failed:\n{runtime.tail()}")
        record = read_record(diagnostics_path)
        subscriber.stop(15)
        arrivals = json.loads(arrivals_path.read_text())
    finally:
        for c in children:
            c.kill()
    wall = time.monotonic() - t_begin
    external = (machine_busy_s() - busy0) - (own_cpu_s() - own0)
    records = arrivals["records"]
    per_drone: dict[str, int] = {}
    for drone, _epoch, _recv, _lat in records:
        per_drone[drone] = per_drone.get(drone, 0) + 1
    cpu_s = cpu1 - cpu0
    received = int(record["received"])
    return ScenarioResult(
        name=s.name,
        drones=s.drones,
        publishers=publishers,
        speed=s.speed,
        flight_s_per_drone=s.duration_s,
        input_kind="single" if s.single_samples else "batched",
        code="this checkout" if s.code is None else str(s.code),
        flights=sorted({flight_name(s.flights[p % len(s.flights)]) for p in range(publishers)}),
        wall_s=t1 - t0,
        latency_ms=percentiles_ms([r[3] for r in records]),
        estimates=len(records),
        estimates_min_per_drone=min(per_drone.values()) if len(per_drone) == s.drones else 0,
        drones_seen=len(per_drone),
        sent=sent,
        received=received,
        lost=sent - received if s.flood is None else None,
        unprocessed=int(record["unprocessed"]),
        dropped=dict(record["dropped"]),
        runtime_cpu_s=cpu_s,
        cpu_pct_per_drone=100.0 * cpu_s / ((t1 - t0) * s.drones),
        cpu_s_per_flight_s_per_drone=cpu_s / (s.duration_s * s.drones),
        peak_rss_mb=rss,
        publishers_max_late_s=late,
        other_load_cores=max(0.0, external / wall),
        runtime_counters={
            **record["counters"],
            **{k: record[k] for k in ("drones", "received", "behind_batches")},
        },
        stages_ms=dict(record["stages_p50_ms"]),
        runtime_latency_ms=dict(record["latency_ms"]),
        fleet_counters=dict(record.get("fleet", {})),
    )


def _arrived(subscriber: Child) -> str | None:
    """The subscriber's last progress line (``subscriber: N estimates``)."""
    return next((line for line in reversed(subscriber.lines()) if line.startswith("subscriber: ")), None)


def _show_progress(subscriber: Child, replays: list[Child], s: Scenario, play_s: float) -> None:
    """A progress bar of the estimates received while the publishers play (on stderr)."""
    from tqdm import tqdm

    expected = s.drones * max(1, int(s.duration_s))
    deadline = time.monotonic() + play_s + 60 + 0.05 * s.drones
    with tqdm(total=expected, desc=f"  {s.name}", unit="epoch", file=sys.stderr, leave=False) as bar:
        while any(r.proc.poll() is None for r in replays) and time.monotonic() < deadline:
            line = _arrived(subscriber) or ""
            count = int(line.split()[1]) if line.endswith(" estimates") else 0
            bar.update(min(count, expected) - bar.n)
            time.sleep(0.5)


def _wait_idle(subscriber: Child, idle_s: float, timeout_s: float) -> None:
    """Until the subscriber's estimate count has not changed for ``idle_s``."""
    deadline = time.monotonic() + timeout_s
    last, since = None, time.monotonic()
    while time.monotonic() < deadline:
        count = _arrived(subscriber)
        if count != last:
            last, since = count, time.monotonic()
        elif time.monotonic() - since >= idle_s:
            return
        time.sleep(0.1)
