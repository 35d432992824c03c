"""`trainer crossval`: k-fold by flight (or leave-one-flight-out) over every flight of a folder.

The paper's test flights are tiny (40 and 31 epochs), so one test RMSE says little. Here every flight is
held out once: fold i holds out the flights at sorted positions i, i+k, i+2k, ...; the model is trained on
the others (validation flights for early stopping taken out of those by the usual rule) with the shipped
recipe and all IMUs, then scored on each held-out flight. Reported: mean, spread and median of the
per-flight RMSE, and the pooled RMSE, beside the constant predictor on the same epochs.

Each finished fold is written to ``runs/crossval/`` at once and skipped when the command is run again,
so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.trainer.recipe import recipe
from quadnet.trainer.runs import RUNS_DIR
from quadnet.trainer.splits import FLIGHTS_DIR, Experiment, Split, flight_file, split_flights

TASKS_OF = {"horizontal": ("distance",), "vertical": ("distance", "height")}


def folds_of(paths: list[int], k: int) -> list[list[int]]:
    """k folds by flight (k <= 0 or k >= flights: leave one flight out)."""
    paths = sorted(paths)
    k = len(paths) if k <= 0 or k >= len(paths) else k
    return [paths[i::k] for i in range(k)]


def run_fold(folder: str, task: str, held_out: list[int], paths: list[int], args: argparse.Namespace) -> dict:
    from quadnet.runtime.flightlog import read_flight
    from quadnet.trainer.baselines import constant_baseline
    from quadnet.trainer.evaluate import evaluate_flight
    from quadnet.trainer.experiments import train_experiment
    from quadnet.trainer.runs import load_run

    rest = [p for p in paths if p not in held_out]
    inner = split_flights(rest, rest[0])  # the rule needs a "test"; put rest[0] back into training
    split = Split(tuple(sorted((rest[0], *inner.train))), inner.validation, held_out[0])
    tag = "fold-" + "-".join(str(p) for p in held_out)
    exp = Experiment("CV", folder, held_out[0], None, TASKS_OF[folder])
    run_dir = train_experiment(
        exp,
        task,
        recipe(args.config, seed=args.seed),
        args.flights,
        args.runs / "crossval" / folder,
        tag=tag,
        split=split,
        progress=not args.quiet,
        command=args.command_line,
    )
    model = load_run(run_dir).model
    train_logs = [
        read_flight(flight_file(args.flights, folder, p)) for p in (*split.train, *split.validation)
    ]
    flights = []
    for p in held_out:
        log = read_flight(flight_file(args.flights, folder, p))
        table = evaluate_flight(log, model, task, modes=("rda",))["table"]["rda"]
        n_all = max(table)
        const = constant_baseline(train_logs, log, task).metrics
        flights.append(
            {
                "path": p,
                "imus": len(log.imus),
                "epochs": table[n_all]["epochs"],
                "rmse_rda_all": table[n_all]["rmse"],
                "rmse_1imu": table[1]["rmse"],
                "rmse_constant": const.rmse_m,
            }
        )
    return {"held_out": held_out, "run": str(run_dir), "flights": flights}


def stats(rows: list[dict], key: str) -> dict:
    v = np.array([r[key] for r in rows])
    w = np.array([r["epochs"] for r in rows])
    return {
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
        "median": float(np.median(v)),
        "pooled": float(np.sqrt(np.sum(w * v**2) / np.sum(w))),
    }


def write_reports(results: dict, reports_dir: Path, k: int) -> Path:
    reports_dir.mkdir(parents=True, exist_ok=True)
    (reports_dir / "crossval.json").write_text(json.dumps(results, indent=1))
    scheme = "leave-one-flight-out" if k <= 0 else f"{k}-fold by flight"
    lines = [
        f"# Cross-validation ({scheme}, all IMUs, edge recipe)",
        "",
        "Per-flight per-epoch RMSE (m) of the held-out flights; pooled = RMSE over all their epochs.",
        "",
        "| folder | task | flights | RDA all IMUs mean ± std (median) | pooled | 1 IMU mean | constant mean "
        "| constant pooled |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for key, res in results.items():
        rows = [f for fold in res["folds"] for f in fold["flights"]]
        if not rows:
            continue
        a, one, c = stats(rows, "rmse_rda_all"), stats(rows, "rmse_1imu"), stats(rows, "rmse_constant")
        folder, task = key.split("-")
        lines.append(
            f"| {folder} | {task} | {len(rows)} | {a['mean']:.3f} ± {a['std']:.3f} ({a['median']:.3f}) "
            f"| {a['pooled']:.3f} | {one['mean']:.3f} | {c['mean']:.3f} | {c['pooled']:.3f} |"
        )
    lines += [
        "",
        "## Per flight",
        "",
        "| folder | task | path | IMUs | epochs | RDA all | 1 IMU | constant |",
    ]
    lines.append("|---|---|---:|---:|---:|---:|---:|---:|")
    for key, res in results.items():
        folder, task = key.split("-")
        for r in sorted((f for fold in res["folds"] for f in fold["flights"]), key=lambda r: r["path"]):
            lines.append(
                f"| {folder} | {task} | {r['path']} | {r['imus']} | {r['epochs']} | {r['rmse_rda_all']:.3f} "
                f"| {r['rmse_1imu']:.3f} | {r['rmse_constant']:.3f} |"
            )
    md = reports_dir / "crossval.md"
    md.write_text("\n".join(lines) + "\n")
    from quadnet.trainer.displacement_crossval import resplice

    resplice(reports_dir)  # the displacement path's section, when `--model displacement` has run
    return md


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "crossval",
        help="k-fold by flight (or leave-one-flight-out) cross-validation, writes reports/crossval.md",
        description="Hold every flight of each folder out once (k folds by flight, or leave one flight out), "
        "train the shipped recipe on the others, score the held-out flights beside the constant predictor, "
        "and write REPORTS/crossval.md (+ .json). Finished folds are kept in RUNS/crossval/ and reused.",
    )
    p.add_argument(
        "--folds", type=int, default=5, help="folds by flight; 0 = leave one flight out (default %(default)s)"
    )
    p.add_argument(
        "--folders",
        nargs="+",
        default=["horizontal", "vertical"],
        choices=sorted(TASKS_OF),
        help="flight folders to cross-validate (default: both)",
    )
    p.add_argument("--config", default="edge", help="model config: edge (default) or tiny")
    p.add_argument("--seed", type=int, default=0, help="random seed of the first fold (default %(default)s)")
    p.add_argument("--flights", type=Path, default=FLIGHTS_DIR, help="flight logs (default data/flights)")
    p.add_argument("--runs", type=Path, default=RUNS_DIR, help="run folders (default runs/)")
    p.add_argument("--reports", type=Path, default=Path("reports"), help="report folder (default reports/)")
    p.add_argument("--max-folds", type=int, default=None, help="stop after this many folds (smoke tests)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument(
        "--model",
        choices=("distance", "displacement"),
        default="distance",
        help="distance (default): the scalar models' per-epoch RMSE per folder; displacement: the joint "
        "displacement model beside the scalar models on the same folds of both folders, each held-out flight "
        "through the runtime on both paths (final error %% of distance flown, RMS and down error, "
        "calibration); --folders is ignored",
    )
    p.add_argument(
        "--members",
        type=int,
        default=None,
        help="--model displacement: ensemble members per fold, both paths (default 2; the shipped models 4)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import torch

    if args.model == "displacement":
        from quadnet.trainer.displacement_crossval import run as run_displacement

        return run_displacement(args)
    if args.members is not None:
        raise QuadnetError("--members is for --model displacement (the scalar runs use the shipped recipe's)")

    from quadnet.trainer.samples import flight_paths

    torch.set_num_threads(2)
    t0 = time.perf_counter()
    results: dict = {}
    done_path = args.runs / "crossval" / f"folds-{args.folds}-{args.config}-seed{args.seed}.json"
    done = json.loads(done_path.read_text()) if done_path.is_file() else {}
    for folder in args.folders:
        paths = sorted(flight_paths(args.flights, folder))
        folds = folds_of(paths, args.folds)[: args.max_folds]
        for task in TASKS_OF[folder]:
            key = f"{folder}-{task}"
            results[key] = {"folds": []}
            for i, held_out in enumerate(folds):
                fold_key = f"{key}-{'-'.join(map(str, held_out))}"
                if fold_key not in done:
                    print(f"crossval {key}: fold {i + 1}/{len(folds)} holds out {held_out}", file=sys.stderr)
                    done[fold_key] = run_fold(folder, task, held_out, paths, args)
                    done_path.parent.mkdir(parents=True, exist_ok=True)
                    done_path.write_text(json.dumps(done, indent=1))
                results[key]["folds"].append(done[fold_key])
    if not results:
        raise QuadnetError("nothing to cross-validate")
    md = write_reports(results, args.reports, args.folds)
    print(f"wrote {md} ({time.perf_counter() - t0:.0f} s)")
    return 0
