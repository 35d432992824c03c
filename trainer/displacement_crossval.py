"""`trainer crossval --model displacement`: the displacement path against the scalar path, k folds by flight.

Fold i holds out the flights at sorted positions i, i+k, ... of each folder (the folds of the scalar
cross-validation, ``quadnet.trainer.crossval.folds_of``). On the other flights of both folders it trains one
joint displacement model (``quadnet.trainer.displacement_run.train_joint``) and today's scalar models (the
shipped recipe, ``quadnet.trainer.experiments.train_experiment``: distance per folder, height on vertical),
exports all of them into the fold's own models directory as ``trainer export`` does, and runs every held-out
flight through the runtime's offline runner on both paths (``quadnet.trainer.displacement_report``). So the
figures are the runtime's, on the same flights and folds for both paths.

Each fold's models are kept (``runs/crossval/displacement/fold-*/models``): a fold whose models are there is
not trained again, only evaluated (the runtime may have changed since), so the tables can be made again
without retraining. Each held-out flight also runs the GNSS protocols A-D through the runtime
(``quadnet.trainer.protocols``). The section goes into ``reports/crossval.md`` (between its markers; the
scalar tables are kept), the protocol tables into ``reports/protocols.md``, and the figures into
``reports/crossval_displacement.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.labels import DISPLACEMENT
from quadnet.trainer.crossval import TASKS_OF, folds_of
from quadnet.trainer.splits import Experiment, Split, flight_file, split_flights

FOLDERS = ("horizontal", "vertical")
# Members per fold (both paths): the shipped models have 4; 2 keep a 5-fold run near 20 minutes on two
# cores, and 4 members were no better per epoch than 2 on validation.
CROSSVAL_MEMBERS = 2
JSON_NAME = "crossval_displacement.json"


def joint_folds(flights_dir: Path, k: int) -> tuple[dict[str, list[int]], list[dict[str, list[int]]]]:
    """(every flight by folder, the folds: fold i holds out folds_of(folder)[i] of each folder)."""
    from quadnet.trainer.samples import flight_paths

    paths = {f: sorted(flight_paths(flights_dir, f)) for f in FOLDERS}
    per_folder = {f: folds_of(paths[f], k) for f in FOLDERS}
    n = max(len(v) for v in per_folder.values())
    folds = [{f: per_folder[f][i] for f in FOLDERS if i < len(per_folder[f])} for i in range(n)]
    return paths, folds


def fold_tag(held: dict[str, list[int]]) -> str:
    return "fold-" + "_".join(f"{f[0]}{'-'.join(map(str, ps))}" for f, ps in held.items())


def train_scalar(
    folder: str, task: str, held_out: list[int], paths: list[int], out_dir: Path, args, cache: dict
) -> Path:
    """Today's scalar recipe on a folder's flights but ``held_out`` (validation flights for early stopping
    taken out of them by the usual rule, as ``trainer crossval`` does)."""
    from quadnet.trainer.experiments import train_experiment
    from quadnet.trainer.recipe import recipe

    rest = [p for p in paths if p not in held_out]
    inner = split_flights(rest, rest[0])  # the rule needs a "test"; put rest[0] back into training
    split = Split(tuple(sorted((rest[0], *inner.train))), inner.validation, held_out[0])
    return train_experiment(
        Experiment("CV", folder, held_out[0], None, TASKS_OF[folder]),
        task,
        recipe(args.config, seed=args.seed, members=args.members),
        args.flights,
        out_dir,
        tag=fold_tag({folder: held_out}),
        split=split,
        windows_cache=cache,
        progress=not args.quiet,
        command=args.command_line,
    )


def run_fold(held: dict[str, list[int]], paths: dict[str, list[int]], args, cache: dict) -> dict[str, Any]:
    from quadnet.runtime.core.manifest import write_manifest
    from quadnet.trainer.displacement_run import RUN, JointSplit, train_joint
    from quadnet.trainer.export import export_run
    from quadnet.trainer.recipe import displacement_recipe

    fold_dir = Path(args.runs) / "crossval" / DISPLACEMENT / fold_tag(held)
    models_dir = fold_dir / "models"
    if (models_dir / "manifest.json").is_file():
        print(f"crossval {DISPLACEMENT}: reusing the fold's models in {models_dir}", file=sys.stderr)
        return evaluate_fold(held, models_dir, args, None)
    t0 = time.perf_counter()
    base = displacement_recipe(args.config, args.seed)
    split = JointSplit(
        {f: tuple(p for p in paths[f] if p not in held.get(f, [])) for f in FOLDERS},
        {f: tuple(ps) for f, ps in held.items()},
    )
    run_dirs = [
        train_joint(
            replace(base, members=args.members),
            split,
            fold_dir / RUN,
            args.flights,
            progress=not args.quiet,
            command=args.command_line,
            cache=cache,
        )
    ]
    for folder, held_out in held.items():
        for task in TASKS_OF[folder]:
            run_dirs.append(
                train_scalar(folder, task, held_out, paths[folder], fold_dir / "scalar", args, cache)
            )
    t_train = time.perf_counter() - t0
    entries = []
    for run_dir in run_dirs:
        entries += export_run(run_dir, models_dir, args.flights, False, args.command_line)
    write_manifest(models_dir, entries)
    return evaluate_fold(held, models_dir, args, round(t_train, 1))


def evaluate_fold(
    held: dict[str, list[int]], models_dir: Path, args, train_s: float | None
) -> dict[str, Any]:
    """Every held-out flight of a fold through the runtime with the fold's models: both paths, and the GNSS
    protocols (``quadnet.trainer.protocols``)."""
    from quadnet.runtime.edge.runner import capture_log
    from quadnet.runtime.flightlog import read_flight
    from quadnet.trainer.displacement_report import PATHS, both_paths, flight_row
    from quadnet.trainer.protocols import flight_figures, without_series

    t0 = time.perf_counter()
    flights = []
    for folder, held_out in held.items():
        for p in held_out:
            path = flight_file(args.flights, folder, p)
            log = read_flight(path)
            captures = {m: capture_log(path, models_dir, "rda", model=m) for m in PATHS}
            row = flight_row(both_paths(path, models_dir, captures))
            row["imus"] = len(log.imus)
            row["protocols"] = {m: without_series(flight_figures(c, log)) for m, c in captures.items()}
            flights.append(row)
    return {
        "held_out": held,
        "models": str(models_dir),
        "flights": flights,
        "seconds": {"train": train_s, "evaluate": round(time.perf_counter() - t0, 1)},
    }


def run(args: argparse.Namespace) -> int:
    import torch

    from quadnet.trainer.displacement_report import crossval_section, splice
    from quadnet.trainer.recipe import displacement_recipe

    torch.set_num_threads(2)
    if args.members is None:
        args.members = CROSSVAL_MEMBERS
    if args.members < 1:
        raise QuadnetError(f"--members must be at least 1, got {args.members}")
    t0 = time.perf_counter()
    paths, folds = joint_folds(args.flights, args.folds)
    folds = folds[: args.max_folds]
    done_path = (
        Path(args.runs)
        / "crossval"
        / f"{DISPLACEMENT}-folds-{args.folds}-{args.config}-m{args.members}-seed{args.seed}.json"
    )
    done = json.loads(done_path.read_text()) if done_path.is_file() else {}
    cache: dict = {}
    results = []
    for i, held in enumerate(folds):
        # A fold whose models are kept is evaluated again (the runtime may have changed), not retrained.
        key = fold_tag(held)
        print(f"crossval {DISPLACEMENT}: fold {i + 1}/{len(folds)} holds out {held}", file=sys.stderr)
        fold = run_fold(held, paths, args, cache)
        if fold["seconds"]["train"] is None and key in done:
            fold["seconds"]["train"] = done[key]["seconds"].get("train")
        done[key] = fold
        done_path.parent.mkdir(parents=True, exist_ok=True)
        done_path.write_text(json.dumps(done, indent=1))
        results.append(fold)
    if not results:
        raise QuadnetError("nothing to cross-validate")
    result: dict[str, Any] = {
        "folds_k": len(joint_folds(args.flights, args.folds)[1]),
        "members": args.members,
        "scalar_members": args.members,
        "epochs": displacement_recipe(args.config, args.seed).train.max_epochs,
        "config": args.config,
        "command": args.command_line,
        "seconds": sum((f["seconds"].get("train") or 0) + f["seconds"]["evaluate"] for f in results),
        "folds": results,
    }
    lines = crossval_section(result)
    reports = Path(args.reports)
    reports.mkdir(parents=True, exist_ok=True)
    result["section_md"] = lines
    (reports / JSON_NAME).write_text(json.dumps(result, indent=1))
    md = reports / "crossval.md"
    splice(md, lines)
    from quadnet.trainer.protocols import write_crossval_protocols

    protocols = write_crossval_protocols(reports, result)
    print(f"wrote {md}, {protocols} and {reports / JSON_NAME} ({time.perf_counter() - t0:.0f} s)")
    return 0


def resplice(reports_dir: Path) -> None:
    """Put the last displacement section back into a crossval.md the scalar cross-validation rewrote."""
    from quadnet.trainer.displacement_report import splice

    path = Path(reports_dir) / JSON_NAME
    if path.is_file():
        splice(Path(reports_dir) / "crossval.md", json.loads(path.read_text())["section_md"])
