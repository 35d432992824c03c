"""``runtime bench``: latency, CPU, memory, inference and fleet figures on this machine, side by side.

Everything runs pinned to CPUs 0-1 (this process and every process it starts): replay publishers -> one
runtime process (``--drone '*'``) -> an independent subscriber process (``quadnet.runtime.bench.subscriber``),
over loopback Zenoh (``quadnet.runtime.bench.scenario``); the runtime's counters and latency stages are read
from its diagnostics record (``--diagnostics``). The figures, in the order measured:

- inference per window (batch 1, as the runtime calls it): onnxruntime float32 vs int8 vs the streaming
  pair of every model, interleaved call by call on the test flights' real RDA windows; onnxruntime vs torch
  eager of the same model (quadnet.trainer.model's class with the ONNX file's weights, in a child process,
  ``quadnet.trainer.torch_bench``, so that this process never imports torch; skipped with a line when torch is
  not installed);
- int8 accuracy: per-epoch RMSE of int8 next to float32 on the test flights (offline runner);
- one drone at real time: path_04 looped (clocks continued): end-to-end latency p50/p90/p99/max,
  runtime CPU per flight second, peak RSS, the runtime's latency stages; on batched input (ImuBatch, the
  replay's default), then on single-sample input (one ImuSample per message, the contract's worst case),
  then with ``--baseline DIR`` the same single-sample run on that checkout's runtime (e.g. main's: the
  side by side in the same run, on the same machine); then a shorter batched run with ``--no-streaming``
  (the whole models at each close);
- the same at 20x replay speed;
- fleet: N drones (distinct ids, spread over a few publisher processes, different flights, starts spread
  over one epoch) into one runtime for 60 s each step; N goes up from 100 while a step holds, down when
  it does not; held = p99 <= 50 ms, nothing lost (sent == handled), every drone's epochs out, the
  publishers on schedule; once per input kind, and on single samples for the baseline's runtime.

Writes ``reports/bench.json`` and prints a table. ``--quick``: the same pipeline in seconds (tests).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

from quadnet.runtime.core.errors import QuadnetError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="latency, CPU, memory, inference and fleet benchmarks (writes reports/bench.json)",
        description=(__doc__ or "").replace("``", ""),  # the docstring without its reStructuredText marks
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--models",
        type=Path,
        default=None,
        metavar="DIR",
        help="models directory (default: the models shipped with the package)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("reports/bench.json"),
        metavar="PATH",
        help="where the figures go (default reports/bench.json)",
    )
    parser.add_argument("--quick", action="store_true", help="a short run of every part (seconds)")
    parser.add_argument("--fleet-start", type=int, default=None, metavar="N", help="first fleet size")
    parser.add_argument("--fleet-max", type=int, default=None, metavar="N", help="largest fleet tried")
    parser.add_argument(
        "--fleet-duration-s", type=float, default=None, metavar="S", help="seconds per fleet step"
    )
    parser.add_argument(
        "--fleet-stagger-s",
        type=float,
        default=None,
        metavar="S",
        help="the drones' starts spread over S seconds (default 1: epochs spread; 0: all in step)",
    )
    parser.add_argument("--fleet-steps", type=int, default=None, metavar="N", help="steps per fleet search")
    parser.add_argument("--realtime-s", type=float, default=None, metavar="S", help="one-drone run length")
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        metavar="DIR",
        help="another checkout of this project (e.g. `git archive main | tar -x -C DIR`): its runtime on "
        "single-sample input beside this code's, in the same run (the publishers are this code's)",
    )
    parser.add_argument("--cpus", default="0,1", help="CPUs to pin everything to (default %(default)s)")
    parser.add_argument(
        "--nice",
        type=int,
        default=0,
        metavar="N",
        help="run everything at this niceness (e.g. -10, as root: ahead of other work on a shared "
        "machine, as on a dedicated box); the load beside it is reported either way",
    )
    parser.set_defaults(run=run)


class _Say:
    """Progress lines with the elapsed time (the parts take minutes each)."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()

    def __call__(self, text: str) -> None:
        print(f"bench [{time.monotonic() - self.t0:6.1f} s] {text}", file=sys.stderr, flush=True)


def _cpus(text: str) -> tuple[int, ...]:
    try:
        wanted = tuple(sorted({int(c) for c in text.split(",") if c.strip()}))
    except ValueError as exc:
        raise QuadnetError(f"--cpus {text!r}: give CPU numbers like 0,1") from exc
    available = os.sched_getaffinity(0)
    if not wanted or not set(wanted) <= available:
        raise QuadnetError(f"--cpus {text!r}: this process may run on CPUs {sorted(available)} only")
    return wanted


def _baseline(path: Path | None) -> Path | None:
    """The baseline checkout, checked to hold a runtime (absolute: its processes run there)."""
    if path is None:
        return None
    if not (path / "runtime" / "cli.py").is_file():
        raise QuadnetError(f"--baseline {path}: not a checkout of this project (no runtime/cli.py)")
    return path.resolve()


def _commit_of(path: Path) -> str | None:
    """The baseline's commit: a git checkout's HEAD, or a COMMIT file beside an exported tree."""
    import subprocess

    try:
        done = subprocess.run(
            ["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        )
    except OSError:
        done = None
    if done is not None and done.returncode == 0:
        return done.stdout.strip()
    marker = path / "COMMIT"
    return marker.read_text().strip() if marker.is_file() else None


def run(args: argparse.Namespace) -> int:
    # Here, not at the top: quadnet.runtime.cli imports this module in every runtime process to register the
    # subcommand, and the bench's parts load only when the bench runs.
    from quadnet.runtime.bench import accuracy, inference_timing, navigation_timing, report
    from quadnet.runtime.bench.bridge import bridge_figures
    from quadnet.runtime.bench.fleet_search import fleet_search
    from quadnet.runtime.bench.plan import QUICK, REALTIME_FLIGHT, TEST_FLIGHTS, Plan
    from quadnet.runtime.bench.processes import pin
    from quadnet.runtime.bench.scenario import Scenario, run_scenario, scenario
    from quadnet.runtime.core import shipped
    from quadnet.runtime.core.manifest import read_manifest

    overrides = {
        "fleet_start": args.fleet_start,
        "fleet_max": args.fleet_max,
        "fleet_s": args.fleet_duration_s,
        "fleet_stagger_s": args.fleet_stagger_s,
        "realtime_s": args.realtime_s,
        "fleet_steps": args.fleet_steps,
    }
    plan: Plan = replace(
        QUICK if args.quick else Plan(), **{k: v for k, v in overrides.items() if v is not None}
    )
    if plan.fleet_start < 1 or plan.fleet_max < plan.fleet_start:
        raise QuadnetError("--fleet-start must be >= 1 and <= --fleet-max")
    cpus = _cpus(args.cpus)
    pin(0, cpus)  # this process; every child is pinned too (processes.Child)
    if args.nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, args.nice)  # inherited by every child
        except PermissionError as exc:
            raise QuadnetError(f"--nice {args.nice}: not permitted (a negative niceness needs root)") from exc
    for path in (REALTIME_FLIGHT, *TEST_FLIGHTS.values()):
        if not path.is_file():
            raise QuadnetError(f"{path} is missing: run `trainer import-dataset` first")
    args.models = args.models or shipped.models_dir()
    entries = read_manifest(args.models)  # a bad models directory fails here, before any process starts
    baseline = _baseline(args.baseline)
    t_start = time.monotonic()
    out: dict = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": "runtime bench"
        + (" --quick" if args.quick else "")
        + (f" --nice {args.nice}" if args.nice else "")
        + (f" --baseline {args.baseline}" if args.baseline else ""),
        "quick": bool(args.quick),
        "machine": report.machine(cpus),
        "versions": report.versions(),
        "models": {
            e.name: {"file": e.model.file, "sha256": e.model.sha256, "precision": e.precision}
            for e in entries
        },
        "plan": plan.__dict__,
    }
    work = Path(tempfile.mkdtemp(prefix="quadnet-bench-"))
    say = _Say()
    say(
        f"pinned to CPUs {list(cpus)}; logs in {work} (removed when the bench succeeds); "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    out["inference"] = inference_timing.inference(args.models, plan, work, say)
    out["int8_accuracy"] = accuracy.int8_accuracy(args.models, say)
    out["navigation"] = navigation_timing.navigation(args.models, say)

    def one_drone(
        name: str,
        speed: float,
        flight_s: float,
        streaming: bool = True,
        single: bool = False,
        code: Path | None = None,
    ) -> Scenario:
        return scenario(
            name, 1, (REALTIME_FLIGHT,), speed, flight_s, 0.0, args.models, plan, streaming, single, code
        )

    looped = f"{REALTIME_FLIGHT} looped for {plan.realtime_s:.0f} s of flight"
    runs: list[tuple[str, str, Scenario]] = [  # (report key, what is said, the scenario)
        (
            "realtime",
            f"one drone at real time, batched input: {looped}",
            one_drone("realtime", 1.0, plan.realtime_s),
        ),
        (
            "realtime_single",
            f"one drone at real time, single-sample input: {looped}",
            one_drone("realtime-single", 1.0, plan.realtime_s, single=True),
        ),
    ]
    if baseline is not None:
        runs.append(
            (
                "baseline_realtime_single",
                f"one drone at real time, single-sample input, the baseline's runtime: {looped}",
                one_drone("realtime-baseline", 1.0, plan.realtime_s, single=True, code=baseline),
            )
        )
    runs += [
        (
            "realtime_no_streaming",
            f"one drone at real time, whole models at each close (--no-streaming): {plan.whole_s:.0f} s",
            one_drone("realtime-whole", 1.0, plan.whole_s, streaming=False),
        ),
        (
            "fast",
            f"one drone at {plan.fast_speed:g}x: {plan.fast_s:.0f} s of flight",
            one_drone("fast", plan.fast_speed, plan.fast_s),
        ),
    ]
    base: dict = {}
    if baseline is not None:
        out["baseline"] = base = {"code": str(baseline), "commit": _commit_of(baseline)}
    for key, what, s in runs:
        say(what)
        result = run_scenario(s, work, cpus)
        if key.startswith("baseline_"):
            base[key.removeprefix("baseline_")] = result.as_dict()
        else:
            out[key] = result.as_dict()
        say(result.line())
    say(
        f"one drone at real time under hostile load ({plan.hostile_foreign_drones} foreign drone ids, "
        f"{plan.hostile_malformed_per_s:.0f} malformed/s): {plan.hostile_s:.0f} s"
    )
    hostile = replace(
        one_drone("hostile", 1.0, plan.hostile_s),
        flood=(plan.hostile_foreign_drones, plan.hostile_malformed_per_s),
    )
    result = run_scenario(hostile, work, cpus)
    out["hostile"] = result.as_dict()
    say(result.line())
    out["fleet"] = fleet_search(args.models, plan, work, cpus, t_start, say)
    out["fleet_single"] = fleet_search(args.models, plan, work, cpus, t_start, say, True, None, " single")
    if baseline is not None:
        base["fleet_single"] = fleet_search(
            args.models, plan, work, cpus, t_start, say, True, baseline, " baseline"
        )
    out["bridge"] = bridge_figures(quick=args.quick)
    out["elapsed_s"] = round(time.monotonic() - t_start, 1)
    out["targets"] = report.targets(out)
    out["machine"]["load_average_1m_at_end"] = round(os.getloadavg()[0], 2)
    report.write_report(args.out, out)
    shutil.rmtree(work, ignore_errors=True)  # kept after a failure: the processes' logs say why
    print(report.format_table(out))
    print(f"bench: wrote {args.out} in {out['elapsed_s']:.0f} s")
    return 0
