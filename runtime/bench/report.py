"""What the bench writes: the machine and versions beside the figures, the targets met or missed,
``bench.json`` and the table printed at the end (the figures as the README quotes them)."""

from __future__ import annotations

import json
import os
import platform
from importlib import metadata
from pathlib import Path

import numpy as np

from quadnet.runtime.bench.bridge import format_line
from quadnet.runtime.bench.plan import TARGETS


def machine(cpus: tuple[int, ...]) -> dict:
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "niceness": os.getpriority(os.PRIO_PROCESS, 0),
        "cpu_model": model,
        "cores": os.cpu_count(),
        "pinned_cpus": list(cpus),
        "platform": platform.platform(),
        "load_average_1m_at_start": round(os.getloadavg()[0], 2),
    }


def versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name, dist in (
        ("onnxruntime", "onnxruntime"),
        ("zenoh", "eclipse-zenoh"),
        ("numpy", "numpy"),
        ("protobuf", "protobuf"),
        ("torch", "torch"),
    ):
        try:
            out[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


_STAGE_TARGETS = ("close", "models", "heading_position", "publish")


def targets(report: dict) -> dict:
    """Each target of ``plan.TARGETS`` against this code's figures (batched input unless ``_single``)."""
    rt, single, fleet = report["realtime"], report["realtime_single"], report["fleet"]
    ratios = [
        m["torch"]["torch_over_onnxruntime"]
        for m in report["inference"]["models"].values()
        if "torch_over_onnxruntime" in m["torch"]
    ]
    stages = rt.get("stages_ms") or {}
    rows = {
        "realtime_p50_ms": (rt["latency_ms"]["p50"], "<="),
        "realtime_p99_ms": (rt["latency_ms"]["p99"], "<="),
        "realtime_single_p50_ms": (single["latency_ms"]["p50"], "<="),
        "realtime_single_p99_ms": (single["latency_ms"]["p99"], "<="),
        "cpu_pct_per_drone": (rt["cpu_pct_per_drone"], "<="),
        "cpu_pct_per_drone_single": (single["cpu_pct_per_drone"], "<="),
        "peak_rss_mb": (rt["peak_rss_mb"], "<="),
        "torch_over_onnxruntime": (min(ratios) if ratios else None, ">="),
        "fleet_drones": (fleet["max_drones"], ">="),
        "navigation_filter_us": (report.get("navigation", {}).get("filter_us_per_epoch_max"), "<="),
        "fleet_drones_single": (report["fleet_single"]["max_drones"], ">="),
        **{f"stage_{k}_ms": (stages.get(k), "<=") for k in _STAGE_TARGETS},
    }
    out = {}
    for name, (value, op) in rows.items():
        target = TARGETS[name]
        met = None if value is None else (value <= target if op == "<=" else value >= target)
        out[name] = {"target": f"{op} {target:g}", "measured": value, "met": met}
    return out


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def write_report(path: Path, report: dict) -> None:
    """``bench.json``, atomically (a reader never sees half a report)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".partial")
    tmp.write_text(json.dumps(report, indent=2, allow_nan=False, default=_json_default) + "\n")
    tmp.replace(path)


def _runs_table(report: dict) -> list[str]:
    lines = [
        f"{'run':<32} {'epochs':>7} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'max ms':>8} "
        f"{'CPU/drone':>10} {'RSS MB':>7} {'lost':>5} {'other load':>11}",
    ]
    base = report.get("baseline") or {}
    runs = [report["realtime"], report["realtime_single"]]
    if "realtime_single" in base:
        runs.append(base["realtime_single"])
    runs += [report["realtime_no_streaming"], report["fast"]]
    if "hostile" in report:
        runs.append(report["hostile"])
    for fleet in (report["fleet"], report["fleet_single"], base.get("fleet_single") or {}):
        if fleet.get("held_step"):
            runs.append(fleet["held_step"])
    for r in runs:
        lat = r["latency_ms"]
        label = f"{r['drones']} drone{'s' if r['drones'] > 1 else ''} @ {r['speed']:g}x"
        label += ", single" if r.get("input_kind") == "single" else ""
        label += ", baseline" if r.get("code", "this checkout") != "this checkout" else ""
        if r["name"] == "realtime-whole":
            label += ", whole"
        if r["name"] == "hostile":
            label += ", hostile"
        lines.append(
            f"{label:<32} {lat['count']:>7} {lat['p50']:>8.2f} {lat['p90']:>8.2f} {lat['p99']:>8.2f} "
            f"{lat['max']:>8.2f} {r['cpu_s_per_flight_s_per_drone'] * 100:>9.2f}% {r['peak_rss_mb']:>7.0f} "
            f"{'-' if r['lost'] is None else r['lost']:>5} {r['other_load_cores']:>8.2f} cores"
        )
    lines.append(
        "  (single: one ImuSample per message, else ImuBatch; baseline: the --baseline checkout's runtime; "
        "CPU/drone: runtime CPU seconds per flight second per drone, % of one core; whole: "
        "--no-streaming, the whole models at each close; hostile: beside a flood of foreign drone ids and "
        "malformed payloads, quadnet.runtime.bench.flood)"
    )
    lines.append("")
    lines.append("where one drone's latency goes at real time (p50 of each stage, ms):")
    for r in runs[: 4 if base else 3]:
        st = r.get("stages_ms") or {}
        if st:
            hop = r["latency_ms"]["p50"] - sum(st.values())
            parts = ", ".join(f"{k} {v:.2f}" for k, v in st.items())
            lines.append(f"  {r['name']:<15} {parts}, subscriber hop (the rest) {hop:.2f}")
    return lines


def _inference_table(report: dict) -> list[str]:
    lines = [
        f"{'model (batch 1)':<24} {'onnx f32 us':>12} {'onnx int8 us':>13} {'int8 x':>7} {'torch us':>9} "
        f"{'torch/onnx':>11} {'close us':>9}"
    ]
    for name, e in report["inference"]["models"].items():
        t = e["torch"]
        i8 = f"{e['onnxruntime_int8_us']:>13.0f}" if e["onnxruntime_int8_us"] is not None else f"{'-':>13}"
        sp = f"{e['int8_speedup']:>7.2f}" if e["int8_speedup"] is not None else f"{'-':>7}"
        tu = f"{t['torch_us']:>9.0f}" if "torch_us" in t else f"{'-':>9}"
        tr = f"{t['torch_over_onnxruntime']:>10.1f}x" if "torch_us" in t else f"{'skipped':>11}"
        cl = e.get("streaming_close_us")
        cl_text = f"{cl:>9.0f}" if cl is not None else f"{'-':>9}"
        lines.append(f"{name:<24} {e['onnxruntime_float32_us']:>12.0f} {i8} {sp} {tu} {tr} {cl_text}")
    lines.append("")
    lines.append(
        f"{'int8 accuracy (RDA, all IMUs)':<32} {'f32 dist RMSE':>14} {'int8 dist RMSE':>15} "
        f"{'f32 dh RMSE':>12} {'int8 dh RMSE':>13}"
    )

    def fmt(d: dict, key: str) -> str:
        value = d.get(key)
        return "-" if value is None else f"{value:.3f} m"

    for flight, row in report["int8_accuracy"].items():
        f32, i8 = row.get("float32", {}), row.get("int8", {})
        lines.append(
            f"{flight:<32} {fmt(f32, 'distance_rmse_m'):>14} {fmt(i8, 'distance_rmse_m'):>15} "
            f"{fmt(f32, 'height_rmse_m'):>12} {fmt(i8, 'height_rmse_m'):>13}"
        )
    return lines


def _navigation_lines(report: dict) -> list[str]:
    nav = report.get("navigation")
    if not nav:
        return []
    return [
        f"navigation filter per epoch on {nav['flight']}: "
        + "; ".join(
            f"{name} {r['filter_us_per_epoch']:.1f} us (navigator {r['navigator_us_per_epoch']:.1f} us)"
            for name, r in nav["plans"].items()
        ),
        "",
    ]


def format_table(report: dict) -> str:
    """The figures as the README quotes them."""
    m, v = report["machine"], report["versions"]
    fleets = [("batched", report["fleet"]), ("single", report["fleet_single"])]
    if (report.get("baseline") or {}).get("fleet_single"):
        fleets.append(("baseline, single", report["baseline"]["fleet_single"]))
    fleet_lines = [
        f"fleet ({kind}): max {f['max_drones']} drones held at real time "
        f"for {f['duration_s_per_step']:.0f} s ("
        + ", ".join(
            f"{s['drones']}: {'held' if s['held'] else 'failed'} (p99 {s['latency_ms']['p99']:.1f} ms)"
            for s in f["steps"]
        )
        + ")"
        for kind, f in fleets
    ]
    met = "; ".join(
        f"{k} {t['target']}: {('-' if t['measured'] is None else round(t['measured'], 2))} "
        f"{'met' if t['met'] else ('n/a' if t['met'] is None else 'MISSED')}"
        for k, t in report["targets"].items()
    )
    return "\n".join(
        [
            f"QuadNet-MIMU runtime bench, {report['date']} ({report['command']})",
            f"machine: {m['cpu_model']}, {m['cores']} cores, pinned to CPUs {m['pinned_cpus']}, niceness "
            f"{m['niceness']}, load average {m['load_average_1m_at_start']} at start",
            f"python {v['python']}, onnxruntime {v['onnxruntime']}, zenoh {v['zenoh']}, numpy {v['numpy']}, "
            f"torch {v['torch'] or 'not installed'}",
            "",
            *_runs_table(report),
            "",
            *_inference_table(report),
            "",
            *_navigation_lines(report),
            *fleet_lines,
            *([format_line(report["bridge"])] if "bridge" in report else []),
            "",
            f"targets: {met}",
        ]
    )
