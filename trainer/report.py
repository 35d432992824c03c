"""The reproduction report: ``reports/paper_tables.md`` beside the paper's figures, its JSON and plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# The paper's per-epoch RMSE (m), RDA, with 1 and with 4 IMUs (DATA.md); the tables' other rows are not
# quoted there and are left blank rather than guessed.
PAPER_RDA = {
    "D1-distance": (3, {1: 0.78, 4: 0.68}),
    "D3-distance": (4, {1: 0.56, 4: 0.58}),
    "D2-distance": (5, {1: 1.70, 4: 1.41}),
    "D4-distance": (6, {1: 1.34, 4: 1.14}),
    "D2-height": (7, {1: 0.73, 4: 0.63}),
    "D4-height": (8, {1: 0.59, 4: 0.50}),
}
PAPER_INS = {"one_imu_m": 226.0, "four_averaged_m": 179.0}
TARGETS = {"D3-distance": 0.45, "D4-distance": 1.00, "D4-height": 0.40}


def fmt(v: float | None, digits: int = 2) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def experiment_table(name: str, s: dict, constant: dict | None, qdr: dict | None) -> list[str]:
    table_no, paper = PAPER_RDA[name]
    t = s["test"]["table"]
    raw = s["test_paper_labels"]["table"]["rda"]
    e = s["experiment"]
    imus = "IMU 1 only" if e["imu_ids"] == [1] else "all IMUs"
    val_flights = sorted(f for fold in s["member_folds"] for f in fold["validation"])
    lines = [
        f"### Table {table_no}: {name} ({e['folder']}, {s['settings']['task']}, trained on {imus}; "
        f"test {s['test']['flight']})",
        "",
        f"Validation (out-of-fold, flights {val_flights}): "
        f"per-epoch RMSE {fmt(s['validation']['val_rmse_rda'], 3)} m "
        f"(all healthy IMUs, RDA), {fmt(s['validation']['val_rmse_single'], 3)} m (single IMUs); "
        f"{s.get('members', 1)} member(s), best epochs {s['best_epoch']}, "
        f"training {s['seconds']['train']:.0f} s, {s['params']:,} parameters.",
        "",
        "| IMUs | RDA RMSE | RDA max | RDA STD | ARA RMSE | ARA max | ARA STD | paper RDA RMSE "
        "| RDA RMSE, paper's labels | QDR RMSE | constant RMSE |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n in sorted(t["rda"], key=int):
        r, a = t["rda"][n], t["ara"][n]
        q = (qdr or {}).get(n, {}).get("rmse") if s["settings"]["task"] == "distance" else None
        lines.append(
            f"| {n} | {fmt(r['rmse'])} | {fmt(r['max'])} | {fmt(r['std'])} "
            f"| {fmt(a['rmse'])} | {fmt(a['max'])} | {fmt(a['std'])} | {fmt(paper.get(int(n)))} "
            f"| {fmt(raw[n]['rmse'])} | {fmt(q)} "
            f"| {fmt(constant['rmse_m'] if constant else None)} |"
        )
    lines.append("")
    return lines


def write_report(
    reports_dir: Path,
    summaries: dict[str, dict],
    shipped: list[dict],
    baselines: dict,
    trajectories: dict,
    timings: dict,
    tiny: bool,
    displacement: tuple[dict, dict] | None = None,
) -> Path:
    """``displacement``: (the test flights on both paths,
    ``quadnet.trainer.displacement_report.test_flights``; the displacement run's summary)."""
    reports_dir = Path(reports_dir)
    reports_dir.mkdir(parents=True, exist_ok=True)
    figures = plot_epochs(reports_dir, summaries) + plot_trajectories(reports_dir, trajectories)
    lines = [
        "# QuadNet-MIMU: the paper's tables, reproduced"
        + (" (TINY smoke run: not real figures)" if tiny else ""),
        "",
        "Per-epoch errors in metres on the test flight's non-overlapping 1 s epochs (Horizontal path 4, "
        "Vertical path 9). n IMUs: the mean over every combination of n of the four IMUs (two IMUs = the six "
        "pairs). RDA: the model on the per-sample mean of the IMUs' windows; ARA: the mean of the model's "
        "outputs on each IMU's window (one shared network, applied per IMU). Labels are the truth corrected "
        "for the IMU-to-truth offset; the 'paper's labels' column reads the truth at the IMU's own times, "
        "as the paper did. Paper figures: Hurwitz & Klein, arXiv 2310.13452 (only the 1- and 4-IMU RDA rows "
        "are quoted). 60 Hz: the test flight as a live Xsens DOT link streams it (pairs of samples "
        "averaged), resampled to 120 Hz by the runtime's windows. Regenerate: `trainer reproduce`.",
        "",
        "## Targets (shipped edge models, 4 IMUs, RDA)",
        "",
        "| model | test RMSE | target | paper | constant predictor | validation RMSE | met "
        "| test RMSE, 60 Hz stream | validation RMSE, 60 Hz |",
        "|---|---:|---:|---:|---:|---:|:--:|---:|---:|",
    ]
    for name, target in TARGETS.items():
        s = summaries[name]
        n_all = str(max(int(n) for n in s["test"]["table"]["rda"]))
        rmse = s["test"]["table"]["rda"][n_all]["rmse"]
        key = f"{s['experiment']['folder']}-{s['settings']['task']}"
        const = baselines["constant"].get(key, {}).get("rmse_m")
        paper = PAPER_RDA[name][1][4]
        lines.append(
            f"| {name} | {fmt(rmse, 3)} | {target:.2f} | {paper:.2f} | {fmt(const, 3)} "
            f"| {fmt(s['validation']['val_rmse_rda'], 3)} | {'yes' if rmse <= target else 'NO'} "
            f"| {fmt(s['test_60hz']['table']['rda'][n_all]['rmse'], 3)} "
            f"| {fmt(s['validation_60hz']['val_rmse_rda'], 3)} |"
        )
    crossval_path = reports_dir / "crossval.json"
    crossval = json.loads(crossval_path.read_text()) if crossval_path.is_file() else None
    lines += shortfall_section(summaries, baselines, crossval)
    lines += ["", "## Tables 3-8", ""]
    for name in PAPER_RDA:
        if name not in summaries:
            continue
        s = summaries[name]
        key = f"{s['experiment']['folder']}-{s['settings']['task']}"
        lines += experiment_table(
            name, s, baselines["constant"].get(key), baselines["qdr"].get(s["experiment"]["folder"])
        )
    lines += offset_section(summaries)
    lines += ins_section(baselines["ins"])
    lines += trajectory_section(trajectories)
    if displacement is not None:
        from quadnet.trainer.displacement_report import write_test_section

        lines += [*write_test_section(reports_dir, displacement[0]), ""]
    lines += shipped_section(shipped)
    lines += ["What was tried on the validation flights to choose the recipe: [tuning.md](tuning.md).", ""]
    lines += [
        "The test flights are 40 and 31 epochs; `trainer crossval` holds every flight out once "
        "(5 folds by flight): [crossval.md](crossval.md).",
        "",
    ]
    lines += ["## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figures] + [""]
    lines += [
        "## Timings",
        "",
        ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in timings.items()),
        "",
    ]
    md = reports_dir / "paper_tables.md"
    md.write_text("\n".join(lines))
    blob = {
        "runs": {k: {kk: vv for kk, vv in v.items() if kk != "history"} for k, v in summaries.items()},
        "baselines": baselines,
        "trajectories": {k: v["summary"] for k, v in trajectories.items()},
        "shipped": shipped,
        "timings": timings,
        "tiny": tiny,
    }
    if displacement is not None:
        from quadnet.trainer.displacement_report import test_blob

        blob["displacement"] = {"test_flights": test_blob(displacement[0]), "run": displacement[1]}
    (reports_dir / "paper_tables.json").write_text(json.dumps(blob, indent=1, default=str))
    return md


def _rda_all(s: dict) -> float:
    table = s["test"]["table"]["rda"]
    return table[str(max(int(n) for n in table))]["rmse"]


def _epochs(s: dict) -> int:
    table = s["test"]["table"]["rda"]
    return int(table[str(max(int(n) for n in table))]["epochs"])


def shortfall_section(summaries: dict[str, dict], baselines: dict, crossval: dict | None) -> list[str]:
    """Each missed target: by how much, and how far the same recipe's figure on that flight moves with
    the flights it is trained on (the other runs of the task, and ``trainer crossval``)."""
    lines: list[str] = []
    for name, target in TARGETS.items():
        s = summaries.get(name)
        if s is None or _rda_all(s) <= target:
            continue
        rmse, folder, task = _rda_all(s), s["experiment"]["folder"], s["settings"]["task"]
        test = s["experiment"]["test"]
        key = f"{folder}-{task}"
        const = baselines["constant"].get(key, {}).get("rmse_m")
        lines.append(
            f"- **{name}**: {rmse:.3f} m against {target:.2f} m, missed by {rmse - target:.3f} m "
            f"(paper {PAPER_RDA[name][1][4]:.2f}, constant predictor {fmt(const, 3)})."
        )
        others = [
            f"{other} {_rda_all(o):.3f} m"
            for other, o in summaries.items()
            if other != name and o["experiment"]["folder"] == folder and o["settings"]["task"] == task
        ]
        flights = [f for fold in (crossval or {}).get(key, {}).get("folds", []) for f in fold["flights"]]
        held = [f["rmse_rda_all"] for f in flights if f["path"] == test]
        if flights:
            r = np.array([f["rmse_rda_all"] for f in flights])
            c = np.array([f["rmse_constant"] for f in flights])
            if held:
                others.append(f"its `trainer crossval` fold (flight {test} held out) {held[0]:.3f} m")
            easier = int(np.sum(r > held[0])) if held else None
            lines.append(
                f"  Over every {folder} flight held out once (`trainer crossval`, 5 folds by flight) the "
                f"recipe scores {r.mean():.3f} +- {r.std():.3f} m per flight ({len(r)} flights; constant "
                f"predictor {c.mean():.3f} m)"
                + (f"; {easier} of the {len(r)} flights score worse than flight {test}." if held else ".")
            )
        if others:
            lines.append(
                f"  Other runs of the same recipe (other IMUs or flights to train on) on flight {test}: "
                + ", ".join(others)
                + f": {rmse - target:.3f} m is within how much this figure moves with what the model is "
                f"trained on ({_epochs(s)} test epochs); the shipped model stays the one chosen on "
                "validation flights."
            )
        lines.append("  What was tried, with its validation figures: [tuning.md](tuning.md).")
    return ["", "### Targets missed", "", *lines] if lines else []


def offset_section(summaries: dict[str, dict]) -> list[str]:
    name = "D3-distance"
    if name not in summaries or f"{name}-nooffset" not in summaries:
        return []
    lines = [
        "## What the IMU-to-truth offset correction is worth (D3, horizontal distance)",
        "",
        "Same recipe and seed, trained with and without the offset correction of the training labels; both "
        "selected on and scored against offset-corrected labels (the truth of each window), and the test "
        "also against the paper's uncorrected labels.",
        "",
        "| training labels | validation RMSE (RDA all) | test RMSE 4 IMUs RDA | test RMSE 1 IMU "
        "| test RMSE 4 IMUs, paper's labels |",
        "|---|---:|---:|---:|---:|",
    ]
    for tag, label in ((name, "offset-corrected"), (f"{name}-nooffset", "uncorrected (as the paper)")):
        s = summaries[tag]
        t = s["test"]["table"]["rda"]
        n_all = str(max(int(n) for n in t))
        raw = s["test_paper_labels"]["table"]["rda"]
        lines.append(
            f"| {label} | {fmt(s['validation']['val_rmse_rda'], 3)} | {fmt(t[n_all]['rmse'], 3)} "
            f"| {fmt(t['1']['rmse'], 3)} | {fmt(raw[n_all]['rmse'], 3)} |"
        )
    lines.append("")
    return lines


def ins_section(ins: dict | None) -> list[str]:
    if not ins:
        return []
    lines = [
        "## Tables 1-2: straight-line strapdown INS",
        "",
        "| flight | RMSE one IMU (IMU 1) | RMSE each IMU | RMSE four averaged |",
        "|---|---:|---:|---:|",
    ]
    for r in ins["flights"]:
        singles = r["single_rmse_m"]
        first = singles.get(1, singles.get("1"))
        each = ", ".join(f"{v:.0f}" for v in singles.values())
        lines.append(f"| {r['flight']} | {fmt(first, 0)} | {each} | {fmt(r['averaged_rmse_m'], 0)} |")
    lines += [
        f"| **mean** | **{fmt(ins['mean_single_imu1_m'], 0)}** | {fmt(ins['mean_single_all_m'], 0)} "
        f"| **{fmt(ins['mean_averaged_m'], 0)}** |",
        f"| paper | {PAPER_INS['one_imu_m']:.0f} | | {PAPER_INS['four_averaged_m']:.0f} |",
        "",
    ]
    return lines


def trajectory_section(traj: dict) -> list[str]:
    if not traj:
        return ["## Full trajectories", "", "Not run.", ""]
    lines = [
        "## Full trajectories (runtime offline runner, shipped scalar models: `--model distance`)",
        "",
        "Position dead-reckoned epoch by epoch from the per-epoch distance and the runtime's heading, "
        "initial position and heading aligned on the first seconds of truth (the runtime's default). Errors "
        "planar (north/east) in metres; down error from the height model (vertical flights).",
        "",
        "| flight | mode | heading | epochs | distance RMSE | final error | RMS error | distance flown "
        "| final error % of distance | final down error |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for key, v in traj.items():
        s = v["summary"]
        _, mode, heading = key.split("-")
        lines.append(
            f"| {s['flight']} | {mode} | {heading} | {s['epochs']} | {fmt(s['distance_rmse_m'])} "
            f"| {fmt(s['final_error_m'])} | {fmt(s['rms_error_m'])} | {fmt(s['distance_flown_m'], 1)} "
            f"| {fmt(s['final_error_pct'], 1)} | {fmt(s['final_down_error_m'])} |"
        )
    lines.append("")
    return lines


def shipped_section(shipped: list[dict]) -> list[str]:
    lines = [
        "## Shipped models (`models/manifest.json`)",
        "",
        "| name | file | precision | test RMSE 4 IMUs RDA | ONNX vs torch |",
        "|---|---|---|---:|---:|",
    ]
    for e in shipped:
        m = e["metrics"]
        agree = m.get("onnx_vs_torch_max_rel")
        lines.append(
            f"| {e['name']} | {e['file']} | {e['precision']} | {_test_rmse(m)} "
            f"| {'–' if agree is None else f'{agree:.1e} rel'} |"
        )
    lines.append("")
    return lines


def _test_rmse(metrics: dict) -> str:
    """A scalar model's test RMSE; a displacement model's vector RMSE on each of its test flights."""
    if "test_rmse_rda_all_m" in metrics:
        return fmt(metrics["test_rmse_rda_all_m"], 3)
    flights = {k: v for k, v in metrics.items() if isinstance(v, dict) and "rmse_vector_m" in v}
    if not flights:
        return "–"
    return ", ".join(f"{k} {v['rmse_vector_m']:.3f} (vector)" for k, v in sorted(flights.items()))


def plot_epochs(reports_dir: Path, summaries: dict[str, dict]) -> list[Path]:
    """The paper's Fig. 7: per-epoch prediction vs truth on each test flight."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    for name in ("D3-distance", "D4-distance", "D4-height"):
        if name not in summaries:
            continue
        s = summaries[name]
        series = s["test"]["series"]
        t = np.array(series["start_s"], dtype=float)
        fig, ax = plt.subplots(figsize=(8, 3.5))
        ax.plot(t, np.array(series["truth"], dtype=float), "k.-", label="truth")
        ax.plot(t, np.array(series["rda_all"], dtype=float), "C0.-", label="QuadNet, 4 IMUs RDA")
        key1 = next(k for k in series if k.startswith("imu"))
        ax.plot(t, np.array(series[key1], dtype=float), "C1.--", alpha=0.7, label=f"QuadNet, {key1.upper()}")
        unit = "height change" if s["settings"]["task"] == "height" else "distance"
        ax.set(
            xlabel="epoch start (s)", ylabel=f"{unit} per epoch (m)", title=f"{name}: {s['test']['flight']}"
        )
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        path = reports_dir / f"fig7_{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(path)
    return out


# One look per (mode, heading) series: line style and marker, not only colour (greyscale prints, colour
# blindness).
SERIES_STYLES = {
    "rda-sensor": ("-", "o"),
    "rda-ahrs": ("--", "s"),
    "ara-sensor": ("-.", "^"),
    "ara-ahrs": (":", "D"),
}


def plot_trajectories(reports_dir: Path, traj: dict) -> list[Path]:
    """Per folder: the dead-reckoned tracks against truth (north/east), the truth at the alignment window's
    start and end marked; vertical flights also height against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    for folder in ("horizontal", "vertical"):
        keys = [k for k in traj if k.startswith(folder + "-")]
        if not keys:
            continue
        vertical = folder == "vertical"
        fig, axes = plt.subplots(1, 2 if vertical else 1, figsize=(12 if vertical else 6, 6), squeeze=False)
        ax = axes[0][0]
        first = traj[keys[0]]
        t = np.asarray(first["truth_t_s"], float)
        marks = [(0.0, "o", "alignment start"), (float(first["alignment_s"]), "X", "alignment end")]
        ax.plot(first["truth_east_m"], first["truth_north_m"], "k-", lw=2.5, label="truth")
        for i, k in enumerate(keys):
            v = traj[k]
            style, marker = SERIES_STYLES.get(k.split("-", 1)[1], ("-", "."))
            label = f"{k.split('-', 1)[1]} (final {v['summary']['final_error_m']:.1f} m)"
            look = {"color": f"C{i}", "ls": style, "marker": marker, "ms": 4, "markevery": 3, "lw": 1.3}
            ax.plot(v["east_m"], v["north_m"], label=label, **look)
            if vertical:
                axes[0][1].plot(v["t_s"], v["up_m"], label=k.split("-", 1)[1], **look)
        for at_s, marker, label in marks:
            east = np.interp(at_s, t, first["truth_east_m"])
            north = np.interp(at_s, t, first["truth_north_m"])
            ax.plot(
                east,
                north,
                marker,
                color="k",
                mfc="w",
                ms=10,
                mew=2,
                ls="none",
                label=f"{label} ({at_s:g} s)",
            )
        ax.set(xlabel="east (m)", ylabel="north (m)", title=f"{first['summary']['flight']}: dead reckoning")
        ax.axis("equal")
        if vertical:
            h = axes[0][1]
            h.plot(t, first["truth_up_m"], "k-", lw=2.5, label="truth")
            for at_s, _, label in marks:
                h.axvline(at_s, color="k", ls=(0, (2, 2)), lw=1)
                h.annotate(
                    label,
                    (at_s, 1),
                    xycoords=("data", "axes fraction"),
                    rotation=90,
                    va="top",
                    ha="right",
                    fontsize=8,
                )
            h.set(xlabel="time (s)", ylabel="height (m, up from the start)", title="height against time")
        for a in axes[0]:
            a.grid(alpha=0.3)
            a.legend(fontsize=8)
        fig.tight_layout()
        path = reports_dir / f"trajectory_{folder}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(path)
    return out
