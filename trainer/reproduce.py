"""`trainer reproduce`: every experiment of the paper and its baselines, from the flight logs to the report.

1. trains D1-D4 (each task) with the shipped recipe, plus D3 without the IMU-to-truth offset correction,
   and the joint displacement model (HV, ``quadnet.trainer.displacement_run``);
2. exports the shipped models (D3 distance, D4 distance, D4 height, HV displacement; float32 and int8)
   into ``models/``;
3. runs the baselines on the same test epochs: the constant predictor, the model-based QDR, and the
   straight-line strapdown INS (Tables 1-2);
4. dead-reckons each test flight with the runtime's offline runner (the live runtime's code path): the
   scalar path (the paper's), then both paths side by side (``quadnet.trainer.displacement_report``);
5. writes ``reports/paper_tables.md`` (+ ``.json``) and the PNG figures.

``--only displacement`` does steps 1, 2 and 4 for the displacement model alone and puts its section into
the existing report (the paper's tables are kept). ``--tiny`` runs the same pipeline on the tiny config
with a few flights, for tests (about a minute).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.protocols import DATASET_GNSS_WINDOW_S
from quadnet.trainer.recipe import recipe
from quadnet.trainer.runs import RUNS_DIR, SUMMARY, read_summary, run_name
from quadnet.trainer.splits import EXPERIMENTS, FLIGHTS_DIR, Split, flight_file, get_experiment, split_flights

SHIPPED = (("D3", "distance"), ("D4", "distance"), ("D4", "height"))
ABLATION = ("D3", "distance")  # the offsets matter on the horizontal flights (up to 0.69 s)
TINY_TRAIN_FLIGHTS = 3


@dataclass(frozen=True)
class ReproduceSettings:
    flights_dir: Path = FLIGHTS_DIR
    runs_dir: Path = RUNS_DIR
    models_dir: Path = Path("models")
    reports_dir: Path = Path("reports")
    config: str = "edge"
    tiny: bool = False
    int8: bool = True
    seed: int = 0
    progress: bool = True
    reuse_runs: bool = False  # keep finished runs of runs_dir (e.g. after an interruption)


def experiment_split(settings: ReproduceSettings, exp_name: str) -> Split:
    from quadnet.trainer.samples import flight_paths

    exp = get_experiment(exp_name)
    split = split_flights(sorted(flight_paths(settings.flights_dir, exp.folder)), exp.test)
    if settings.tiny:
        split = Split(split.train[:TINY_TRAIN_FLIGHTS], split.validation[:1], split.test)
    return split


def train_all(settings: ReproduceSettings, command: str) -> dict[str, Path]:
    from quadnet.trainer.experiments import train_experiment

    cache: dict = {}
    runs: dict[str, Path] = {}
    jobs = [(e, t, True) for e in sorted(EXPERIMENTS) for t in EXPERIMENTS[e].tasks] + [(*ABLATION, False)]
    for exp_name, task, correct in jobs:
        tag = "" if correct else "nooffset"
        done = settings.runs_dir / run_name(exp_name, task, tag) / SUMMARY
        if settings.reuse_runs and done.is_file():
            print(f"reproduce: reusing {done.parent}", file=sys.stderr)
            runs[run_name(exp_name, task, tag)] = done.parent
            continue
        base = recipe(settings.config, seed=settings.seed)
        this = replace(base, samples=replace(base.samples, correct_offset=correct))
        print(f"reproduce: training {run_name(exp_name, task, tag)}", file=sys.stderr)
        runs[run_name(exp_name, task, tag)] = train_experiment(
            get_experiment(exp_name),
            task,
            this,
            settings.flights_dir,
            settings.runs_dir,
            tag=tag,
            split=experiment_split(settings, exp_name),
            windows_cache=cache,
            progress=settings.progress,
            command=command,
        )
    return runs


def train_displacement(settings: ReproduceSettings, command: str) -> Path:
    """The joint displacement run (``runs/HV-displacement``), reused as the scalar runs are."""
    from quadnet.trainer.displacement_run import RUN, joint_split, train_joint
    from quadnet.trainer.recipe import displacement_recipe

    run_dir = settings.runs_dir / RUN
    if settings.reuse_runs and (run_dir / SUMMARY).is_file():
        print(f"reproduce: reusing {run_dir}", file=sys.stderr)
        return run_dir
    print(f"reproduce: training {RUN}", file=sys.stderr)
    return train_joint(
        displacement_recipe(settings.config, settings.seed),
        joint_split(settings.flights_dir, settings.tiny),
        run_dir,
        settings.flights_dir,
        progress=settings.progress,
        command=command,
    )


def export_displacement(settings: ReproduceSettings, run_dir: Path, command: str) -> list[dict]:
    from quadnet.runtime.core.manifest import write_manifest
    from quadnet.trainer.export import export_run

    entries = export_run(run_dir, settings.models_dir, settings.flights_dir, settings.int8, command)
    write_manifest(settings.models_dir, entries)
    return [e.to_json() for e in entries]


def export_shipped(settings: ReproduceSettings, runs: dict[str, Path], command: str) -> list[dict]:
    from quadnet.runtime.core.manifest import write_manifest
    from quadnet.trainer.export import export_run

    entries = []
    for exp_name, task in SHIPPED:
        entries += export_run(
            runs[run_name(exp_name, task)], settings.models_dir, settings.flights_dir, settings.int8, command
        )
    write_manifest(settings.models_dir, entries)
    return [e.to_json() for e in entries]


def baselines(settings: ReproduceSettings) -> dict:
    """Constant predictor and QDR per experiment and task; the strapdown INS on the straight flights."""
    from quadnet.runtime.flightlog import read_flight
    from quadnet.trainer.baselines import constant_baseline, qdr_table
    from quadnet.trainer.samples import flight_paths
    from quadnet.trainer.strapdown import ins_table

    out: dict = {"constant": {}, "qdr": {}, "ins": None}
    for exp_name in ("D3", "D4"):  # D1/D2 share the flights and test epochs of D3/D4
        exp = get_experiment(exp_name)
        split = experiment_split(settings, exp_name)
        train_logs = [read_flight(flight_file(settings.flights_dir, exp.folder, p)) for p in split.train]
        train_logs += [
            read_flight(flight_file(settings.flights_dir, exp.folder, p)) for p in split.validation
        ]
        test_log = read_flight(flight_file(settings.flights_dir, exp.folder, split.test))
        for task in exp.tasks:
            m = constant_baseline(train_logs, test_log, task).metrics
            out["constant"][f"{exp.folder}-{task}"] = asdict(m)
        sizes = (1, 4) if settings.tiny else (1, 2, 3, 4)
        rows = qdr_table(train_logs, test_log, sizes=sizes)
        out["qdr"][exp.folder] = {
            str(r.n_imus): {"rmse": r.rmse_m, "max": r.max_error_m, "std": r.std_m} for r in rows
        }
    straight = sorted(flight_paths(settings.flights_dir, "straight").values())
    if settings.tiny:
        straight = straight[:1]
    table = ins_table([read_flight(p) for p in straight])
    out["ins"] = {
        "flights": [
            {"flight": r.flight, "single_rmse_m": r.single_rmse_m, "averaged_rmse_m": r.averaged_rmse_m}
            for r in table.rows
        ],
        "mean_single_imu1_m": table.mean_single_m,
        "mean_single_all_m": table.mean_single_all_m,
        "mean_averaged_m": table.mean_averaged_m,
    }
    return out


def trajectories(settings: ReproduceSettings) -> dict:
    """Dead reckoning of each test flight with the shipped models through the runtime's offline runner."""
    from quadnet.runtime.core.timebase import truth_times_s
    from quadnet.runtime.edge.runner import run_log_detailed, settings_for_log, summarize
    from quadnet.runtime.flightlog import read_flight

    out = {}
    for exp_name in ("D3", "D4"):
        exp = get_experiment(exp_name)
        path = flight_file(settings.flights_dir, exp.folder, exp.test)
        log = read_flight(path)
        truth = log.truth
        tracker = settings_for_log(log.meta)
        # Truth on the IMU clock, as the runtime places it (the flight's IMU-to-truth offset applied).
        truth_t_s = truth_times_s(log) + tracker.imu_to_truth_offset_s
        for mode in ("rda", "ara"):
            for heading in ("sensor", "ahrs"):
                # The paper's scalar path explicitly: the runtime's default is the displacement model.
                result = run_log_detailed(path, settings.models_dir, mode, heading=heading, model="distance")
                s = summarize(path, result)
                valid = [e for e in result.estimates if e.valid]
                out[f"{exp.folder}-{mode}-{heading}"] = {
                    "summary": asdict(s),
                    "north_m": [e.north_m for e in valid],
                    "east_m": [e.east_m for e in valid],
                    "up_m": [-e.down_m for e in valid],
                    # Each position is the one at its epoch's end.
                    "t_s": [e.epoch_start_s + result.models.spec.window_s for e in valid],
                    "truth_north_m": [float(v) for v in truth.north_m],
                    "truth_east_m": [float(v) for v in truth.east_m],
                    "truth_up_m": [-float(v) for v in truth.down_m],
                    "truth_t_s": [float(v) for v in truth_t_s],
                    "alignment_s": DATASET_GNSS_WINDOW_S,
                }
    return out


def reproduce(settings: ReproduceSettings, command: str = "trainer reproduce") -> Path:
    from quadnet.trainer.displacement_report import test_flights
    from quadnet.trainer.report import write_report

    t0 = time.perf_counter()
    timings = {}
    runs = train_all(settings, command)
    disp_run = train_displacement(settings, command)
    timings["train_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    shipped = export_shipped(settings, runs, command) + export_displacement(settings, disp_run, command)
    timings["export_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    base = baselines(settings)
    timings["baselines_s"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    traj = trajectories(settings)
    displacement = test_flights(settings.models_dir, settings.flights_dir)
    protocols = write_protocols(settings)
    timings["trajectories_s"] = time.perf_counter() - t3
    summaries = {name: read_summary(path).to_json() for name, path in runs.items()}
    disp_summary = _displacement_summary(disp_run)
    # From the runs' own records, so that a report regenerated with --reuse-runs still shows what training
    # the figures took.
    timings["train_s"] = sum(sum(s["seconds"].values()) for s in (*summaries.values(), disp_summary))
    timings["total_s"] = sum(timings.values())
    report = write_report(
        settings.reports_dir,
        summaries,
        shipped,
        base,
        traj,
        timings,
        settings.tiny,
        displacement=(displacement, disp_summary),
    )
    import json

    path = Path(settings.reports_dir) / "paper_tables.json"
    blob = json.loads(path.read_text())
    blob.setdefault("displacement", {})["protocols"] = protocols
    path.write_text(json.dumps(blob, indent=1, default=str))
    return report


def _displacement_summary(run_dir: Path) -> dict:
    from quadnet.trainer.displacement_run import read_displacement_summary

    blob = read_displacement_summary(run_dir).to_json()
    blob.pop("history", None)
    for ev in blob["test"].values():
        ev.pop("series", None)
    return blob


def reproduce_displacement(settings: ReproduceSettings, command: str) -> Path:
    """``--only displacement``: train (or reuse) and export the displacement model, run the test flights on
    both paths, and put the displacement section into the existing report."""
    import json

    from quadnet.trainer.displacement_report import splice, test_blob, test_flights, write_test_section

    t0 = time.perf_counter()
    run_dir = train_displacement(settings, command)
    shipped = export_displacement(settings, run_dir, command)
    tests = test_flights(settings.models_dir, settings.flights_dir)
    lines = write_test_section(settings.reports_dir, tests)
    md = Path(settings.reports_dir) / "paper_tables.md"
    splice(md, lines, before="## Figures")
    protocols = write_protocols(settings)
    path = Path(settings.reports_dir) / "paper_tables.json"
    blob = json.loads(path.read_text()) if path.is_file() else {}
    blob["displacement"] = {
        "test_flights": test_blob(tests),
        "run": _displacement_summary(run_dir),
        "shipped": shipped,
        "protocols": protocols,
        "seconds": round(time.perf_counter() - t0, 1),
        "tiny": settings.tiny,
    }
    path.write_text(json.dumps(blob, indent=1, default=str))
    return md


def reproduce_protocols(settings: ReproduceSettings) -> Path:
    """``--only protocols``: the shipped models as they are (no training): the test flights through the
    runtime on both paths (the displacement section of paper_tables.md) and the GNSS protocols A-D
    (reports/protocols.md, plots)."""
    import json

    from quadnet.trainer.displacement_report import splice, test_blob, test_flights, write_test_section

    if not (Path(settings.models_dir) / "manifest.json").is_file():
        raise QuadnetError(f"no models in {settings.models_dir}: run `trainer reproduce` first")
    t0 = time.perf_counter()
    tests = test_flights(settings.models_dir, settings.flights_dir)
    md = Path(settings.reports_dir) / "paper_tables.md"
    splice(md, write_test_section(settings.reports_dir, tests), before="## Figures")
    path = Path(settings.reports_dir) / "paper_tables.json"
    blob = json.loads(path.read_text()) if path.is_file() else {}
    section = blob.setdefault("displacement", {})
    section["test_flights"] = test_blob(tests)
    section["protocols"] = write_protocols(settings)
    section["protocols_seconds"] = round(time.perf_counter() - t0, 1)
    path.write_text(json.dumps(blob, indent=1, default=str))
    return Path(settings.reports_dir) / "protocols.md"


def write_protocols(settings: ReproduceSettings) -> dict:
    """The GNSS protocols A-D on the test flights with the shipped models (reports/protocols.md, plots);
    returns their figures."""
    from quadnet.runtime.edge.inference import load_models
    from quadnet.trainer.protocols import test_flight_protocols, without_series, write_test_protocols

    tests = test_flight_protocols(settings.models_dir, settings.flights_dir)
    label = load_models(settings.models_dir, None).label
    write_test_protocols(settings.reports_dir, tests, label)
    return {key: without_series(row) for key, row in tests.items()}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="train D1-D4, export the shipped models, run the baselines, write reports/paper_tables.md",
        description="Every experiment of the paper from the flight logs: train D1-D4 (and D3 without the "
        "offset correction) into RUNS, export the shipped models into MODELS, run the baselines and the "
        "runtime's offline dead reckoning, and write REPORTS/paper_tables.md (+ .json, figures). About 25 "
        "minutes; --tiny runs the same pipeline on the tiny config and a few flights.",
    )
    p.add_argument("--tiny", action="store_true", help="tiny config on a few flights (tests, ~1 minute)")
    p.add_argument("--no-int8", action="store_true", help="skip the int8 copies")
    p.add_argument("--seed", type=int, default=0, help="random seed of every run (default %(default)s)")
    p.add_argument("--flights", type=Path, default=FLIGHTS_DIR, help="flight logs (default data/flights)")
    p.add_argument("--runs", type=Path, default=RUNS_DIR, help="run folders (default runs/)")
    p.add_argument(
        "--models", type=Path, default=Path("models"), help="models and manifest (default models/)"
    )
    p.add_argument("--reports", type=Path, default=Path("reports"), help="report folder (default reports/)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--reuse-runs", action="store_true", help="skip the runs already finished in --runs")
    p.add_argument(
        "--only",
        choices=("displacement", "protocols"),
        default=None,
        help="displacement: train and export the displacement model only (the scalar models of --models "
        "stay), run the test flights on both paths and put its section into the existing report; "
        "protocols: no training, the shipped models' test flights through the runtime on both paths and "
        "the GNSS protocols A-D (reports/protocols.md)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(2)
    if not Path(args.flights).is_dir():
        raise QuadnetError(f"no flight logs at {args.flights}: run `trainer import-dataset` first")
    settings = ReproduceSettings(
        flights_dir=args.flights,
        runs_dir=args.runs,
        models_dir=args.models,
        reports_dir=args.reports,
        config="tiny" if args.tiny else "edge",
        tiny=args.tiny,
        int8=not args.no_int8,
        seed=args.seed,
        progress=not args.quiet,
        reuse_runs=args.reuse_runs,
    )
    if args.only == "displacement":
        report = reproduce_displacement(settings, args.command_line)
    elif args.only == "protocols":
        report = reproduce_protocols(settings)
    else:
        report = reproduce(settings, args.command_line)
    print(f"wrote {report}")
    return 0
