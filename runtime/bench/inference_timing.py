"""Inference per window, batch 1 as the runtime calls it, on the test flights' real RDA windows: onnxruntime
float32 vs int8 vs the streaming pair's prefix and close graphs, interleaved call by call in this process;
onnxruntime vs torch eager of the same model in a child process (``quadnet.trainer.torch_bench``), so that
this process never imports torch."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from quadnet.runtime.bench.plan import TEST_FLIGHTS, Plan, flight_name
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog
from quadnet.runtime.core.windows import WindowSpec, epoch_windows, model_rows, to_model_input
from quadnet.runtime.flightlog import read_flight
from quadnet.trainer import torch_bench  # to name the child's module: imports no torch (a test checks)

NO_TORCH = (
    "skipped: torch (or onnx) is not installed here (the dev install, `pip install -e '.[dev]'`, has it)"
)


def flight_windows(log: FlightLog, spec: WindowSpec) -> np.ndarray:
    """The flight's RDA windows, one per epoch covered by every IMU, as the runtime feeds its models:
    float32 [n, 6, T]."""
    ew = epoch_windows(log, spec=spec)
    full = [w for w in ew.windows if len(w) == len(ew.imu_ids)]
    if not full:
        raise QuadnetError(f"{log.path}: no epoch covered by every IMU")
    return to_model_input([model_rows([w[i] for i in sorted(w)], "rda")[0] for w in full])


def time_interleaved(calls: dict[str, Callable[[np.ndarray], object]], x: np.ndarray, n: int) -> dict:
    """Median and mean microseconds per call of each predictor on one window at a time, the predictors
    called in turn on the same window (alternating order), so that they share the machine's state."""
    names = list(calls)
    times: dict[str, list[float]] = {k: [] for k in names}
    for k in names:  # warm-up
        for j in range(10):
            calls[k](x[j % len(x) : j % len(x) + 1])
    for i in range(n):
        w = x[i % len(x) : i % len(x) + 1]
        for k in names if i % 2 == 0 else reversed(names):
            t0 = time.perf_counter_ns()
            calls[k](w)
            times[k].append((time.perf_counter_ns() - t0) / 1e3)
    return {
        k: {"p50_us": float(np.median(v)), "mean_us": float(np.mean(v)), "calls": len(v)}
        for k, v in times.items()
    }


def streaming_calls(stream: object, x: np.ndarray) -> dict[str, Callable[[np.ndarray], object]]:
    """The streaming pair's two calls on a window of ``x`` (the close on that window's own states)."""
    if stream is None:
        return {}
    states = [stream.prefix(np.ascontiguousarray(x[i : i + 1, :, :-1])) for i in range(len(x))]  # type: ignore[attr-defined]

    def index(w: np.ndarray) -> int:
        return (w.ctypes.data - x.ctypes.data) // x.strides[0]

    return {
        "prefix": lambda w: stream.prefix(np.ascontiguousarray(w[:, :, :-1])),  # type: ignore[attr-defined]
        "close": lambda w: stream.close(np.ascontiguousarray(w[:, :, -1:]), states[index(w)]),  # type: ignore[attr-defined]
    }


def inference(models_dir: Path, plan: Plan, work: Path, say: Callable[[str], None]) -> dict:
    from quadnet.runtime.edge.inference import load_models

    out: dict = {"batch": 1, "onnxruntime_threads": 1, "models": {}}
    torch_jobs: list[tuple[str, Path, np.ndarray]] = []
    for trajectory, flight in TEST_FLIGHTS.items():
        # The scalar path's models, as before the displacement model became the default (the torch
        # comparison, quadnet.trainer.torch_bench, rebuilds QuadNet ensembles only).
        f32 = load_models(models_dir, trajectory, "float32", model="distance")
        try:
            i8 = load_models(models_dir, trajectory, "int8", model="distance")
        except QuadnetError:
            i8 = None
        x = flight_windows(read_flight(flight), f32.spec)
        for task, m32 in f32.models.items():
            m8 = i8.models.get(task) if i8 else None
            calls = {"float32": m32} | ({"int8": m8} if m8 is not None else {})
            calls |= streaming_calls(m32.stream, x)
            timing = time_interleaved(calls, x, plan.inference_calls)
            name = m32.entry.name
            f32_us = timing["float32"]["p50_us"]
            i8_us = timing["int8"]["p50_us"] if m8 is not None else None
            out["models"][name] = {
                "windows": f"{flight_name(flight)} ({len(x)} RDA windows)",
                "onnxruntime_float32_us": f32_us,
                "onnxruntime_int8_us": i8_us,
                "int8_speedup": f32_us / i8_us if i8_us else None,
                "streaming_prefix_us": timing.get("prefix", {}).get("p50_us"),
                "streaming_close_us": timing.get("close", {}).get("p50_us"),
                "timing": timing,
            }
            torch_jobs.append((name, models_dir / m32.entry.model.file, x))
            line = f"int8 {i8_us:.0f} us ({f32_us / i8_us:.2f}x)" if i8_us else "int8: no model"
            if "close" in timing:
                line += (
                    f", streaming prefix {timing['prefix']['p50_us']:.0f} us + close "
                    f"{timing['close']['p50_us']:.0f} us"
                )
            say(f"inference {name}: onnxruntime float32 {f32_us:.0f} us/window, {line}")
    torch = torch_vs_onnxruntime([(path, x) for _name, path, x in torch_jobs], plan, work)
    for name, path, _x in torch_jobs:
        t = torch.get(path.name, torch.get("*", {"skipped": "no result"}))
        out["models"][name]["torch"] = t
        if "torch_us" in t:
            say(
                f"inference {name}: torch eager {t['torch_us']:.0f} us, {t['torch_over_onnxruntime']:.1f}x "
                f"onnxruntime's {t['onnxruntime_us']:.0f} us (same process, same windows)"
            )
    if "*" in torch:
        say(f"inference: torch vs onnxruntime {torch['*']['skipped']}")
    return out


def torch_vs_onnxruntime(jobs: list[tuple[Path, np.ndarray]], plan: Plan, work: Path) -> dict:
    """``quadnet.trainer.torch_bench`` on each (model file, windows) in one child process: its result by model
    file name, or ``{"*": {"skipped": why}}``."""
    if importlib.util.find_spec("torch") is None or importlib.util.find_spec("onnx") is None:
        return {"*": {"skipped": NO_TORCH}}
    pairs = []
    for path, x in jobs:
        windows = work / f"{path.stem}-windows.npy"
        np.save(windows, x)
        pairs.append(f"{path}:{windows}")
    result = work / "torch.json"
    cmd = [sys.executable, "-m", torch_bench.__name__, *pairs, "--calls", str(plan.inference_calls)]
    cmd += ["--budget-s", str(plan.torch_budget_s), "--out", str(result)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0 or not result.is_file():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"*": {"skipped": f"skipped: {torch_bench.__name__} failed: {tail[0]}"}}
    return json.loads(result.read_text())
