"""`trainer train`: train one (experiment, task) of the paper's splits, evaluate it, keep the run folder.

A run is an ensemble of ``recipe.members`` QuadNets (member i early-stopped on the i-th fold of the
training flights), evaluated on the test flight (offset-corrected labels, the paper's labels, and the
flight as a 60 Hz stream) and written with ``quadnet.trainer.runs.write_run``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.labels import DISPLACEMENT
from quadnet.runtime.core.manifest import SCALAR_TASKS
from quadnet.trainer.recipe import Recipe, add_recipe_options, displacement_recipe_from_args, recipe_from_args
from quadnet.trainer.runs import RUNS_DIR, RunSummary, read_summary, run_name, source_commit, write_run
from quadnet.trainer.splits import (
    EXPERIMENTS,
    FLIGHTS_DIR,
    Experiment,
    Split,
    get_experiment,
    member_folds,
    split_flights,
)


def train_experiment(
    experiment: Experiment,
    task: str,
    recipe: Recipe,
    flights_dir: Path = FLIGHTS_DIR,
    runs_dir: Path = RUNS_DIR,
    tag: str = "",
    split: Split | None = None,
    windows_cache: dict | None = None,
    progress: bool = True,
    command: str = "",
) -> Path:
    """Train, evaluate on validation and test flights, write the run folder; returns it."""
    from quadnet.runtime.flightlog import read_flight
    from quadnet.trainer.evaluate import decimated, evaluate_flight
    from quadnet.trainer.model import QuadNetEnsemble, count_parameters
    from quadnet.trainer.samples import flight_paths, flight_windows
    from quadnet.trainer.training import train

    if task not in experiment.tasks:
        raise QuadnetError(f"experiment {experiment.name} has no task {task!r} (has {experiment.tasks})")
    paths = flight_paths(flights_dir, experiment.folder)
    split = split or split_flights(sorted(paths), experiment.test)
    settings = replace(recipe.train, task=task, imu_ids=experiment.imu_ids)
    sample_settings = recipe.samples
    cache = {} if windows_cache is None else windows_cache

    def windows(p: int, samples: Any):
        key = (experiment.folder, p, samples)
        if key not in cache:
            cache[key] = flight_windows(read_flight(paths[p]), samples)
        return cache[key]

    t0 = time.perf_counter()
    folds = member_folds(split, recipe.members)
    # Validation always scores against the offset-corrected labels (the truth of each window), so a run
    # trained without the correction is selected and judged on the same footing.
    val_samples = replace(sample_settings, correct_offset=True)
    for fold in folds:
        for p in fold.train:
            windows(p, sample_settings)
        for p in fold.validation:
            windows(p, val_samples)
    t_windows = time.perf_counter() - t0
    results = [
        train(
            [windows(p, sample_settings) for p in fold.train],
            [windows(p, val_samples) for p in fold.validation],
            replace(settings, seed=settings.seed + i),
            progress=progress,
        )
        for i, fold in enumerate(folds)
    ]
    model = results[0].model if len(results) == 1 else QuadNetEnsemble(results[0].model.config, len(results))
    if len(results) > 1:
        for member, r in zip(model.members, results, strict=True):
            member.load_state_dict(r.model.state_dict())
    model.eval()
    test_log = read_flight(paths[split.test])
    t1 = time.perf_counter()
    test_eval = evaluate_flight(test_log, model, task, correct_offset=True, spec=sample_settings.spec)
    test_eval_raw = evaluate_flight(
        test_log, model, task, correct_offset=False, modes=("rda",), spec=sample_settings.spec
    )
    # A live Xsens DOT link streams 60 Hz, which the runtime resamples onto the model's 120 Hz grid.
    test_eval_60 = evaluate_flight(
        decimated(test_log, 2), model, task, modes=("rda",), spec=sample_settings.spec
    )
    val_60 = half_rate_validation(results, folds, paths, task, sample_settings)
    t_eval = time.perf_counter() - t1
    summary = RunSummary(
        experiment=replace(experiment, test=split.test),
        settings=settings,
        samples=sample_settings,
        model_config=asdict(results[0].model.config),
        members=len(results),
        params=count_parameters(model),
        split=split,
        member_folds=tuple(folds),
        best_epoch=tuple(r.best_epoch for r in results),
        validation=pooled_validation([r.best_val for r in results]),
        member_validation=tuple(r.best_val for r in results),
        test={
            "flight": test_log.name,
            "table": test_eval["table"],
            "series": series_lists(test_eval["series"]),
        },
        test_paper_labels={"table": test_eval_raw["table"]},
        test_60hz={"table": test_eval_60["table"]},
        validation_60hz=val_60,
        seconds={
            "windows": round(t_windows, 1),
            "train": round(sum(r.seconds for r in results), 1),
            "eval": round(t_eval, 1),
        },
        history=tuple(r.history for r in results),
        command=command,
        commit=source_commit(),
    )
    return write_run(Path(runs_dir) / run_name(experiment.name, task, tag), model.state_dict(), summary)


def half_rate_validation(
    results: list, folds: list[Split], paths: dict[int, Path], task: str, samples: Any
) -> dict:
    """Out-of-fold RMSE (RDA of all healthy IMUs) of each member on its validation flights at 60 Hz."""
    from quadnet.runtime.flightlog import read_flight
    from quadnet.trainer.evaluate import decimated, evaluate_flight

    sq, n = 0.0, 0
    for r, fold in zip(results, folds, strict=True):
        for p in fold.validation:
            log = read_flight(paths[p])
            ids = [k for k in sorted(log.imus) if r.settings.imu_ids is None or k in r.settings.imu_ids]
            table = evaluate_flight(
                decimated(log, 2), r.model, task, imu_ids=ids, modes=("rda",), spec=samples.spec
            )["table"]
            m = table["rda"][max(table["rda"])]
            sq += m["rmse"] ** 2 * m["epochs"]
            n += m["epochs"]
    return {"val_rmse_rda": float(np.sqrt(sq / n)) if n else float("nan"), "val_epochs": n}


def pooled_validation(vals: list[dict]) -> dict:
    """Out-of-fold validation over all members' folds: epoch-weighted pooled RMSE."""
    n = np.array([v["val_epochs"] for v in vals], dtype=float)
    out = {"val_epochs": int(n.sum())}
    for key in ("val_rmse_rda", "val_rmse_single"):
        r = np.array([v[key] for v in vals])
        out[key] = float(np.sqrt(np.sum(n * r**2) / n.sum()))
    return out


def series_lists(series: dict) -> dict:
    return {
        k: [None if not np.isfinite(v) else round(float(v), 5) for v in vals] for k, vals in series.items()
    }


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train one QuadNet run of the paper's splits D1-D4 into runs/",
        description="Train one (experiment, task) of the paper's splits (D1/D3 horizontal, D2/D4 vertical; "
        "D1/D2 IMU 1 only) with the shipped recipe, evaluate it on its test flight and write the run folder "
        "runs/<experiment>-<task>[-<tag>]/ (best.pt, summary.json) that `trainer export` reads.",
    )
    p.add_argument(
        "experiment",
        choices=[*sorted(EXPERIMENTS), JOINT],
        help=f"the paper's experiment (split and IMUs); {JOINT}: every horizontal and vertical flight but "
        "the paper's two test flights (the displacement model's)",
    )
    p.add_argument(
        "task",
        choices=(*SCALAR_TASKS, DISPLACEMENT),
        help=f"what the model estimates per epoch ({DISPLACEMENT}: only with {JOINT})",
    )
    p.add_argument("--tag", default="", help="suffix of the run folder name")
    add_recipe_options(p)
    p.add_argument("--flights", type=Path, default=FLIGHTS_DIR, help="flight logs (default data/flights)")
    p.add_argument("--runs", type=Path, default=RUNS_DIR, help="where the run folder goes (default runs/)")
    p.set_defaults(run=run)


# The displacement model's experiment: one model for both flight types (quadnet.trainer.displacement_run).
JOINT = "HV"


def run_displacement(args: argparse.Namespace) -> int:
    """`trainer train HV displacement`: the joint displacement run (``quadnet.trainer.displacement_run``)."""
    from quadnet.trainer.displacement_run import joint_split, train_joint

    if args.experiment != JOINT or args.task != DISPLACEMENT:
        raise QuadnetError(
            f"the {DISPLACEMENT} model is trained on experiment {JOINT} (every horizontal and vertical "
            f"flight but the test flights): `trainer train {JOINT} {DISPLACEMENT}`; the scalar tasks take "
            "D1-D4"
        )
    if args.no_offset_correction:
        raise QuadnetError(
            f"the {DISPLACEMENT} labels are always offset-corrected (drop --no-offset-correction)"
        )
    name = f"{JOINT}-{DISPLACEMENT}" + (f"-{args.tag}" if args.tag else "")
    run_dir = train_joint(
        displacement_recipe_from_args(args),
        joint_split(args.flights),
        Path(args.runs) / name,
        args.flights,
        command=args.command_line,
    )
    from quadnet.trainer.displacement_run import read_displacement_summary

    s = read_displacement_summary(run_dir)
    parts = []
    for flight, m in s.manifest_metrics().items():
        f, left, up = m["rmse_forward_left_up_m"]
        parts.append(
            f"{flight} RMSE forward/left/up {f:.3f}/{left:.3f}/{up:.3f} m, planar norm "
            f"{m['rmse_planar_norm_m']:.3f} m, within 1 sigma "
            + "/".join(f"{100 * v:.0f}%" for v in m["within_1sigma"])
        )
    print(
        f"{run_dir}: {s.members} member(s), {s.seconds['train']:.0f} s; test (4 IMUs RDA): "
        + "; ".join(parts)
    )
    return 0


def run(args: argparse.Namespace) -> int:
    if DISPLACEMENT in (args.task,) or args.experiment == JOINT:
        return run_displacement(args)
    run_dir = train_experiment(
        get_experiment(args.experiment),
        args.task,
        recipe_from_args(args),
        args.flights,
        args.runs,
        tag=args.tag,
        command=args.command_line,
    )
    summary = read_summary(run_dir)
    m = summary.manifest_metrics()
    print(
        f"{run_dir}: best epoch {list(summary.best_epoch)}, {summary.seconds['train']:.0f} s; "
        f"validation RMSE {m['val_rmse_rda_all_m']:.3f} m; test {m['test_flight']} RMSE all-IMU RDA "
        f"{m['test_rmse_rda_all_m']:.3f} m, 1 IMU {m['test_rmse_rda_1imu_m']:.3f} m"
    )
    return 0
