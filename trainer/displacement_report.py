"""The displacement path in the reports: each flight through the runtime's offline runner on both paths, the
sections of ``reports/paper_tables.md`` and ``reports/crossval.md``, and the test flights' trajectory plots.

A flight is run twice with the same models directory: the runtime's default (the displacement model, the
height model's up on vertical flights) and ``--model distance`` (the paper's scalar path), both with RDA of
every healthy IMU and the sensor heading, through the runtime's navigation filter with the fixes of the first
5 s (a dataset replay's default, protocol A; the other protocols: ``quadnet.trainer.protocols``).

The issue's targets (``TARGETS``) are checked where the figures are made; where one is missed the section
says by how much, and what the validation study tried (``TRIED``) and found the floor to be (``FLOOR``):
the study ran on the non-test flights only, 4 folds by flight (its figures are labelled as the study's).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.runtime.core.labels import DISPLACEMENT

PATHS = (DISPLACEMENT, "distance")  # --model of the runtime: the displacement path, the scalar path
# (figure, limit, unit): planar final error % of distance flown (crossval median, each test flight), down
# error (crossval median, each vertical test flight), calibration (share within 1 sigma, per axis).
TARGETS = {"final_pct_crossval": 5.0, "final_pct_test": 8.0, "down_m": 2.0, "within": (0.58, 0.78)}
BEGIN, END = "<!-- displacement: begin -->", "<!-- displacement: end -->"

# What the validation study found (4 folds by flight over the 36 four-IMU non-test flights, 2 members, 10
# epochs unless said; the test flights never used); quoted, not re-measured, in the reports.
FLOOR = (
    "The floor (perfect per-epoch labels through the runtime's own heading and the 5 s alignment before the "
    "filter, non-test "
    "flights, the study's figures): a perfect scalar distance laid along the heading still ends 22.5% "
    "(median over 24 horizontal flights, up to 81%) and 4.5% / 11.1% (vertical 4-IMU / IMU-1 flights) off, "
    "because a quadrotor's nose is not its course; perfect displacement vectors in this label frame end 0.0% "
    "off (the 5 s alignment recovers the frame's constant exactly), in a frame of the truth compass about 1% "
    "(sensor yaw drift). So the remaining error of the displacement path is the model's, not the design's."
)
TRIED = (
    "Tried on validation (study figures, final planar % median H / V4; per-epoch vector RMSE m H / V4): "
    "MSE only vs Gaussian NLL after 3 MSE epochs (NLL kept: 1.27 vs 1.33, 1.46 vs 1.67 m); one joint H+V "
    "model vs one per type (joint kept: 1.22 vs 1.27 m H, 1.36 vs 1.46 m V4, no `--trajectory` needed); "
    "the input rotated into a gravity-aligned yaw frame per sensor, as TLIO does (much worse: 18% / 40%, "
    "forward RMSE 1.73 vs 0.99 m H: it removes the body tilt that tells nose-first from tail-first); a "
    "5-epoch-sum loss on all axes or on up only, as RoNIN/TLIO integrate (worse in every form: 24% / 20%, "
    "up RMSE 0.74 -> 1.0 m; the NLL gives an axis up by inflating its variance); the up axis weighted 3x "
    "(lateral collapses on H); 20 epochs (better per epoch, over-confident on V: 50-59% within 1 sigma); "
    "4 vs 2 members (no per-epoch gain); 5 s calibrations of the per-flight speed scale (complex gain, "
    "half of its scale kept: 13.2% vs 15.1% median over 36 flights, chosen), of a wind offset (worse: "
    "17-42%) and of the up rate on vertical flights (0.75 of the 5 s mean up error: down 4.97 -> 2.77 m "
    "median, chosen); 2 s of input instead of 1 s (lateral -18%, up -27% per epoch, final % unchanged; "
    "outside the current window contract). The error left is per-flight bias, not per-epoch noise: fast "
    "flights under-predicted (speed ratio 0.7-1.3 per flight, regression to the mean), steady climbs "
    "hardly seen in 1 s of IMU data; with an oracle whole-flight gain (angle and scale) the same "
    "predictions would end 4.9% (H) / 3.3% (V4) off. Next levers: more input context, and a filter or "
    "recurrent head that carries speed across epochs."
)


def run_flight(log_path: Path, models_dir: Path, model: str, capture: Any = None) -> dict[str, Any]:
    """One flight through the runtime's offline runner on one path: its summary and per-epoch series (each
    position at its epoch's end; truth on the IMU clock). ``capture``: the flight already through the runner's
    tracker and models (``quadnet.runtime.edge.runner.capture_log``: the same estimates, run once for this and
    the GNSS protocols)."""
    from quadnet.runtime.core.timebase import truth_times_s
    from quadnet.runtime.edge.runner import navigate, run_log_detailed, settings_for_log, summarize
    from quadnet.runtime.flightlog import read_flight

    if capture is not None:
        result = navigate(capture)
    else:
        result = run_log_detailed(log_path, models_dir, "rda", model=model)
    s = summarize(log_path, result)
    valid = [e for e in result.estimates if e.valid]
    log = read_flight(log_path)
    truth = log.truth
    assert truth is not None
    offset_s = settings_for_log(log.meta).imu_to_truth_offset_s
    return {
        "summary": asdict(s),
        "models": result.models.label,
        "t_s": [e.epoch_start_s + result.models.spec.window_s for e in valid],
        "north_m": [e.north_m for e in valid],
        "east_m": [e.east_m for e in valid],
        "up_m": [-e.down_m for e in valid],
        "sigma_ned_m": [list(e.position_sigma_m) for e in valid],
        "truth_t_s": (truth_times_s(log) + offset_s).tolist(),
        "truth_north_m": [float(v) for v in truth.north_m],
        "truth_east_m": [float(v) for v in truth.east_m],
        "truth_up_m": [-float(v) for v in truth.down_m],
    }


def both_paths(log_path: Path, models_dir: Path, captures: dict | None = None) -> dict[str, dict[str, Any]]:
    captures = captures or {}
    return {model: run_flight(log_path, models_dir, model, captures.get(model)) for model in PATHS}


def flight_row(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The crossval/test figures of one flight on both paths (no series)."""
    d, s = runs[DISPLACEMENT]["summary"], runs["distance"]["summary"]
    return {
        "flight": d["flight"],
        "epochs": d["labelled_epochs"],
        "flown_m": d["distance_flown_m"],
        "final_pct": d["final_error_pct"],
        "final_m": d["final_error_m"],
        "rms_m": d["rms_error_m"],
        "down_m": d["final_down_error_m"],
        "norm_rmse_m": d["distance_rmse_m"],
        "within_1sigma": d["within_1sigma"],
        "final_sigma_m": d["final_sigma_m"],
        "final_error_sigmas": d["final_error_sigmas"],
        "scalar_final_pct": s["final_error_pct"],
        "scalar_rms_m": s["rms_error_m"],
        "scalar_down_m": s["final_down_error_m"],
        "scalar_rmse_m": s["distance_rmse_m"],
        "models": runs[DISPLACEMENT]["models"],
        "scalar_models": runs["distance"]["models"],
    }


def _f(v: Any, digits: int = 2) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def _pooled_rmse(rows: list[dict], key: str) -> float:
    v = np.array([r[key] for r in rows], float)
    w = np.array([r["epochs"] for r in rows], float)
    ok = np.isfinite(v) & (w > 0)
    return float(np.sqrt(np.sum(w[ok] * v[ok] ** 2) / np.sum(w[ok]))) if ok.any() else float("nan")


def _within(rows: list[dict]) -> list[float]:
    """The share of epochs within 1 sigma per axis, over the flights' epochs (epoch-weighted)."""
    ok = [r for r in rows if r["within_1sigma"] is not None]
    if not ok:
        return [float("nan")] * 3
    w = np.array([r["epochs"] for r in ok], float)
    return [float(v) for v in np.sum(w[:, None] * np.array([r["within_1sigma"] for r in ok]), 0) / w.sum()]


def group_figures(rows: list[dict]) -> dict[str, Any]:
    """Medians (and max, mean) over flights, pooled RMSEs, the calibration, on both paths."""
    pct = np.array([r["final_pct"] for r in rows], float)
    down = np.abs(np.array([r["down_m"] for r in rows], float))
    spct = np.array([r["scalar_final_pct"] for r in rows], float)
    sdown = np.abs(np.array([r["scalar_down_m"] for r in rows], float))
    rms = np.array([r["rms_m"] for r in rows], float)
    srms = np.array([r["scalar_rms_m"] for r in rows], float)
    return {
        "flights": len(rows),
        "final_pct_median": float(np.median(pct)),
        "final_pct_mean": float(np.mean(pct)),
        "final_pct_max": float(np.max(pct)),
        "scalar_final_pct_median": float(np.median(spct)),
        "scalar_final_pct_mean": float(np.mean(spct)),
        "rms_median_m": float(np.median(rms)),
        "scalar_rms_median_m": float(np.median(srms)),
        "down_median_m": float(np.nanmedian(down)) if np.isfinite(down).any() else None,
        "down_max_m": float(np.nanmax(down)) if np.isfinite(down).any() else None,
        "scalar_down_median_m": float(np.nanmedian(sdown)) if np.isfinite(sdown).any() else None,
        "norm_rmse_m": _pooled_rmse(rows, "norm_rmse_m"),
        "scalar_rmse_m": _pooled_rmse(rows, "scalar_rmse_m"),
        "within_1sigma": _within(rows),
    }


def _verdict(value: float | None, limit: float, unit: str = "") -> str:
    """ "met", or "missed by 2.4 points" (``unit``: " points", " m")."""
    if value is None or not np.isfinite(value):
        return "–"
    return "met" if value <= limit else f"missed by {value - limit:.1f}{unit}"


def _within_verdict(within: list[float]) -> str:
    lo, hi = TARGETS["within"]
    bad = [f"{name} {100 * v:.0f}%" for name, v in zip(("forward", "left", "up"), within, strict=True)]
    off = [b for b, v in zip(bad, within, strict=True) if np.isfinite(v) and not lo <= v <= hi]
    return "met" if not off else "missed: " + ", ".join(off) + f" (outside {100 * lo:.0f}-{100 * hi:.0f}%)"


def test_section(tests: dict[str, dict[str, Any]], figures: list[Path]) -> list[str]:
    """paper_tables.md: the test flights H4 and V9 on both paths, the targets, the plots."""
    lines = [
        BEGIN,
        "## Displacement path (the runtime's default): test flights",
        "",
        "The shipped `any-displacement` model (one joint model for horizontal and vertical flights, 4 "
        "members, trained on every non-test flight; on vertical flights the height model gives the up axis) "
        "against the paper's scalar path (`--model distance`) on the same flights, both through the "
        "runtime's offline runner and its navigation filter: RDA of 4 IMUs, sensor heading, GNSS for the "
        "first 5 s (protocol A; the others in [protocols.md](protocols.md)). Planar norm RMSE: the vector's "
        "per-epoch planar norm "
        "against the distance label, beside the scalar distance model's RMSE. Within 1 sigma: share of "
        "epochs whose "
        "error (forward, left, up, in the label frame) is inside the model's 1-sigma.",
        "",
        "| flight | final error % of flown (scalar) | final error m | RMS error m (scalar) | final down "
        "error m (scalar) | planar norm RMSE m (scalar distance RMSE) | within 1 sigma f / l / up | final "
        "error in sigmas |",
        "|---|---:|---:|---:|---:|---:|---|---:|",
    ]
    for runs in tests.values():
        r = flight_row(runs)
        w = " / ".join(_f(100 * v, 0) + "%" for v in (r["within_1sigma"] or [np.nan] * 3))
        lines.append(
            f"| {r['flight']} | {_f(r['final_pct'], 1)} ({_f(r['scalar_final_pct'], 1)}) "
            f"| {_f(r['final_m'])} | {_f(r['rms_m'])} ({_f(r['scalar_rms_m'])}) "
            f"| {_f(r['down_m'])} ({_f(r['scalar_down_m'])}) | {_f(r['norm_rmse_m'], 3)} "
            f"({_f(r['scalar_rmse_m'], 3)}) | {w} | {_f(r['final_error_sigmas'])} |"
        )
    lines += ["", "Targets (issue 10):", ""]
    for key, runs in tests.items():
        r = flight_row(runs)
        lines.append(
            f"- {r['flight']}: final planar error {_f(r['final_pct'], 1)}% <= "
            f"{TARGETS['final_pct_test']:.0f}%: "
            f"{_verdict(r['final_pct'], TARGETS['final_pct_test'], ' points')}"
            + (
                f"; final down error {_f(abs(r['down_m']))} m <= {TARGETS['down_m']:.0f} m: "
                f"{_verdict(abs(r['down_m']), TARGETS['down_m'], ' m')}"
                if key.startswith("vertical") and r["down_m"] is not None
                else ""
            )
            + f"; planar norm RMSE {_f(r['norm_rmse_m'], 3)} m vs scalar {_f(r['scalar_rmse_m'], 3)} m: "
            + ("met" if r["norm_rmse_m"] <= r["scalar_rmse_m"] else "missed")
            + f"; calibration {_within_verdict(r['within_1sigma'] or [np.nan] * 3)}"
        )
    lines += ["", FLOOR, "", TRIED, "", "Cross-validation of both paths: [crossval.md](crossval.md).", ""]
    lines += [f"![{f.stem}]({f.name})" for f in figures] + ["", END]
    return lines


def folds_run(result: dict[str, Any]) -> str:
    """ "5-fold", or "4 of 5 folds" when --max-folds stopped short (the flights of the others are not in)."""
    k, n = result["folds_k"], len(result["folds"])
    return f"{k}-fold" if n == k else f"{n} of {k} folds"


def crossval_section(result: dict[str, Any]) -> list[str]:
    """crossval.md: every held-out flight on both paths, by group, and the targets."""
    rows = [r for fold in result["folds"] for r in fold["flights"]]
    groups = {
        "horizontal": [r for r in rows if r["flight"].startswith("horizontal")],
        "vertical, 4 IMUs": [r for r in rows if r["flight"].startswith("vertical") and r["imus"] > 1],
        "vertical, IMU 1 only": [r for r in rows if r["flight"].startswith("vertical") and r["imus"] == 1],
        "all": rows,
    }
    members = result["members"]
    lines = [
        BEGIN,
        f"## Displacement path vs scalar path ({folds_run(result)} by flight, through the runtime)",
        "",
        f"Fold i holds out the flights at sorted positions i, i+k, ... of each folder (the scalar "
        f"cross-validation's folds); one joint displacement model ({members} member(s) per fold, "
        f"{result['epochs']} epochs; the shipped model has 4, fewer here to keep the run short) is trained "
        f"on the other flights of both folders, and the scalar models of today's recipe "
        f"({result['scalar_members']} member(s) per fold: distance per folder, height on vertical) on the "
        f"same flights. Each held-out flight then runs through the runtime's offline runner on both paths "
        f"(RDA of every healthy IMU, sensor heading, the navigation filter with GNSS for the first 5 s: "
        f"protocol A, the others in protocols.md): final planar error as % of the "
        f"distance flown, RMS position error, final down error; the per-epoch RMSE of the vector's planar "
        f"norm against the scalar model's; the share of epochs within 1 sigma per axis (epoch-weighted). "
        f"Made by "
        f"`{result['command']}` ({result['seconds']:.0f} s).",
        "",
        "| flights | n | final % median (mean, max) | scalar final % median (mean) | RMS error m median "
        "(scalar) | down error m median, max (scalar median) | planar norm RMSE m (scalar) | within 1 sigma "
        "f / l / up |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    figures = {}
    for name, g in groups.items():
        if not g:
            continue
        f = figures[name] = group_figures(g)
        w = " / ".join(_f(100 * v, 0) + "%" for v in f["within_1sigma"])
        down = (
            f"{_f(f['down_median_m'])}, {_f(f['down_max_m'])} ({_f(f['scalar_down_median_m'])})"
            if name.startswith("vertical") or name == "all"
            else f"{_f(f['down_median_m'])} ({_f(f['scalar_down_median_m'])})"
        )
        lines.append(
            f"| {name} | {f['flights']} | {_f(f['final_pct_median'], 1)} ({_f(f['final_pct_mean'], 1)}, "
            f"{_f(f['final_pct_max'], 1)}) | {_f(f['scalar_final_pct_median'], 1)} "
            f"({_f(f['scalar_final_pct_mean'], 1)}) | {_f(f['rms_median_m'])} "
            f"({_f(f['scalar_rms_median_m'])}) "
            f"| {down} | {_f(f['norm_rmse_m'], 3)} ({_f(f['scalar_rmse_m'], 3)}) | {w} |"
        )
    a = figures.get("all")
    v4 = figures.get("vertical, 4 IMUs") or figures.get("all")
    if a is not None and v4 is not None:
        lines += [
            "",
            "Targets (issue 10, all held-out flights):",
            "",
            f"- final planar error median {_f(a['final_pct_median'], 1)}% <= "
            f"{TARGETS['final_pct_crossval']:.0f}%: "
            f"{_verdict(a['final_pct_median'], TARGETS['final_pct_crossval'], ' points')}"
            f" (scalar path {_f(a['scalar_final_pct_median'], 1)}%)",
            f"- final down error median (vertical, 4 IMUs) {_f(v4['down_median_m'])} m <= "
            f"{TARGETS['down_m']:.0f} m: {_verdict(v4['down_median_m'], TARGETS['down_m'], ' m')}",
            f"- planar norm RMSE {_f(a['norm_rmse_m'], 3)} m vs scalar {_f(a['scalar_rmse_m'], 3)} m: "
            + ("met" if a["norm_rmse_m"] <= a["scalar_rmse_m"] else "missed"),
            f"- calibration: {_within_verdict(a['within_1sigma'])}",
        ]
    lines += [
        "",
        FLOOR,
        "",
        TRIED,
        "",
        "### Per flight",
        "",
        "| flight | IMUs | epochs | flown m | final % (scalar) | RMS m (scalar) | down m (scalar) "
        "| norm RMSE m (scalar) | within 1 sigma f / l / up |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in sorted(rows, key=lambda r: r["flight"]):
        w = " / ".join(_f(100 * v, 0) + "%" for v in (r["within_1sigma"] or [np.nan] * 3))
        lines.append(
            f"| {r['flight']} | {r['imus']} | {r['epochs']} | {_f(r['flown_m'], 1)} "
            f"| {_f(r['final_pct'], 1)} "
            f"({_f(r['scalar_final_pct'], 1)}) | {_f(r['rms_m'])} ({_f(r['scalar_rms_m'])}) "
            f"| {_f(r['down_m'])} ({_f(r['scalar_down_m'])}) | {_f(r['norm_rmse_m'], 3)} "
            f"({_f(r['scalar_rmse_m'], 3)}) | {w} |"
        )
    lines += ["", END]
    result["groups"] = figures
    return lines


def splice(md_path: Path, lines: list[str], before: str | None = None) -> None:
    """Put the section (between BEGIN and END) into ``md_path``: in place of the one there, else before
    the line ``before`` (else at the end). The rest of the report is kept as it is."""
    text = md_path.read_text() if md_path.is_file() else ""
    block = "\n".join(lines)
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        text = head + block + rest.split(END, 1)[1]
    elif before is not None and f"\n{before}\n" in text:
        head, rest = text.split(f"\n{before}\n", 1)
        text = f"{head}\n{block}\n\n{before}\n{rest}"
    else:
        text = text.rstrip("\n") + ("\n\n" if text else "") + block + "\n"
    md_path.write_text(text)


def plot_test_flight(reports_dir: Path, key: str, runs: dict[str, dict[str, Any]]) -> Path:
    """North, east and height against time: truth, the scalar path, the displacement path and its
    1-sigma band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d, s = runs[DISPLACEMENT], runs["distance"]
    sigma = np.array(d["sigma_ned_m"], float).reshape(-1, 3)
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    panels = (
        ("north_m", "north (m)", 0, 1.0),
        ("east_m", "east (m)", 1, 1.0),
        ("up_m", "height (m)", 2, 1.0),
    )
    for ax, (col, label, j, _) in zip(axes, panels, strict=True):
        ax.plot(d["truth_t_s"], d[f"truth_{col}"], "k-", lw=2.2, label="truth")
        ax.plot(
            s["t_s"],
            s[col],
            "C1--",
            marker="s",
            ms=3,
            markevery=3,
            lw=1.2,
            label="scalar path (--model distance)",
        )
        t, v = np.array(d["t_s"], float), np.array(d[col], float)
        ax.plot(t, v, "C0-", marker="o", ms=3, markevery=3, lw=1.4, label="displacement path (default)")
        ax.fill_between(
            t, v - sigma[:, j], v + sigma[:, j], color="C0", alpha=0.2, label="displacement 1-sigma"
        )
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    ds, ss = d["summary"], s["summary"]
    axes[0].set_title(
        f"{ds['flight']}: final planar error {_f(ds['final_error_pct'], 1)}% (displacement) vs "
        f"{_f(ss['final_error_pct'], 1)}% (scalar) of {_f(ds['distance_flown_m'], 0)} m flown"
    )
    axes[0].legend(fontsize=8, loc="best")
    axes[-1].set_xlabel("time (s, IMU clock)")
    fig.tight_layout()
    path = Path(reports_dir) / f"trajectory_displacement_{key}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def test_flights(models_dir: Path, flights_dir: Path) -> dict[str, dict[str, Any]]:
    """The paper's two test flights (H4, V9) on both paths."""
    from quadnet.trainer.displacement_run import TEST
    from quadnet.trainer.splits import flight_file

    return {
        f"{folder}_{p:02d}": both_paths(flight_file(flights_dir, folder, p), models_dir)
        for folder, p in TEST.items()
    }


def write_test_section(reports_dir: Path, tests: dict[str, dict[str, Any]]) -> list[str]:
    """The test flights' plots; returns the section's lines (paper_tables.md)."""
    reports_dir = Path(reports_dir)
    reports_dir.mkdir(parents=True, exist_ok=True)
    figures = [plot_test_flight(reports_dir, key, runs) for key, runs in tests.items()]
    return test_section(tests, figures)


def test_blob(tests: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """What paper_tables.json keeps of the test runs: the figures, not the series."""
    return {key: flight_row(runs) for key, runs in tests.items()}
