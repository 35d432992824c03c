"""onnxruntime vs torch eager of the same model, per window, in one process (for ``runtime bench``).

    python -m quadnet.trainer.torch_bench MODEL.onnx:WINDOWS.npy ... [--calls N] [--budget-s S] [--out
    RESULT.json]

The torch model is the trainer's own class, built from the model's manifest entry: its ``config`` and
``split.members`` give ``QuadNetEnsemble(get_config(config), members)`` (a ``QuadNet`` for one member),
and its state_dict is loaded by name from the ONNX file's initializers (``onnx_state_dict``), so both
runtimes run the very same network; the outputs are compared on the windows given (``RTOL``, the export's
rule) before anything is timed. What is timed is what a user would write: ``model(torch.from_numpy(x))``
under ``torch.no_grad()``, one window at a time, with torch's default threads and with one thread, each
call interleaved with the runtime's onnxruntime session (one intra-op thread) on the same window. The
ratio reported is torch's better setting against onnxruntime (the conservative figure).

torch is imported inside the functions only: ``runtime bench`` imports this module to name it and runs it
as a child process (``python -m quadnet.trainer.torch_bench``), so the bench's own process never loads torch.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.manifest import RTOL, ModelEntry, max_relative_error, read_manifest

_FIX = "a model exported by `trainer export` from quadnet.trainer.model"
# QuadNet.normalized computes (x - input_mean[:, None]) / input_std[:, None]: the TorchScript exporter folds
# each indexed buffer into an unnamed [C, 1] constant ("onnx::Sub_227"), the operand of the one Sub (Div)
# node it names after the buffer's module ("/members.0/Sub"; "/Sub" for a lone QuadNet). Every other
# parameter and buffer keeps its state_dict name as the initializer's name.
FOLDED_BUFFERS = {"input_mean": "Sub", "input_std": "Div"}


def onnx_state_dict(graph: Any, keys: Iterable[str]) -> dict[str, np.ndarray]:
    """The values of a torch state_dict's ``keys`` in an exported ONNX ``graph``: by initializer name, the
    folded normalization buffers by the node their module's scope names. Every initializer must be used."""
    from onnx import numpy_helper

    named = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    nodes = {n.name: n for n in graph.node}
    state: dict[str, np.ndarray] = {}
    for key in keys:
        if key in named:
            state[key] = named.pop(key)
            continue
        module, _, buffer = key.rpartition(".")
        op = FOLDED_BUFFERS.get(buffer)
        node = nodes.get(f"/{module}/{op}" if module else f"/{op}") if op else None
        value = named.pop(node.input[1], None) if node is not None and len(node.input) == 2 else None
        if value is None or value.ndim != 2 or value.shape[1] != 1:
            sample = ", ".join(i.name for i in list(graph.initializer)[:2])
            raise QuadnetError(f"no initializer holds {key} (the file has {sample}, ...); is it {_FIX}?")
        state[key] = value.reshape(-1)
    if named:
        raise QuadnetError(
            f"{graph.name}: initializers the torch model has no place for: {sorted(named)[:4]}"
        )
    return state


def torch_model(entry: ModelEntry) -> Any:
    """The trainer's model of a float32 manifest entry with the weights of its ONNX file, in eval mode."""
    import onnx
    import torch

    from quadnet.trainer.model import QuadNet, QuadNetEnsemble, get_config

    if not entry.config:
        raise QuadnetError(f"{entry.name}: the manifest entry names no model config; re-export it")
    config = get_config(entry.config, window_samples=entry.window_samples, in_channels=len(entry.channels))
    members = int(entry.split.get("members", 1))
    net = QuadNet(config) if members == 1 else QuadNetEnsemble(config, members)
    assert entry.model.data is not None, "read_manifest gives every file's bytes"
    graph = onnx.load_from_string(entry.model.data).graph
    arrays = onnx_state_dict(graph, net.state_dict())
    try:
        # np.array: a writable copy (an initializer's array is read-only)
        net.load_state_dict({k: torch.from_numpy(np.array(v, np.float32)) for k, v in arrays.items()})
    except RuntimeError as exc:  # a shape that is not the config's
        raise QuadnetError(f"{entry.model.file} does not fit config {entry.config!r}: {exc}") from exc
    return net.eval()


def compare(onnx_path: Path, x: np.ndarray, calls: int, budget_s: float = 20.0) -> dict:
    import torch

    from quadnet.runtime.edge.inference import OnnxModel

    entry = next((e for e in read_manifest(onnx_path.parent) if e.model.file == onnx_path.name), None)
    if entry is None:
        raise QuadnetError(f"{onnx_path} is not listed in {onnx_path.parent / 'manifest.json'}")
    ort_model = OnnxModel(entry, threads=1)  # the runtime's session settings
    net = torch_model(entry)
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    got = ort_model(x)
    max_rel = max_relative_error(got, ref)
    if max_rel > RTOL:
        raise QuadnetError(f"{onnx_path}: the torch model differs from onnxruntime by {max_rel:.2e} relative")
    default_threads = torch.get_num_threads()

    def torch_call(w: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net(torch.from_numpy(w)).numpy()

    results = {}
    for threads in (default_threads, 1):
        torch.set_num_threads(threads)
        times: dict[str, list[float]] = {"onnxruntime": [], "torch": []}
        deadline = time.monotonic() + budget_s / 4
        for j in range(10):  # warm-up
            torch_call(x[j % len(x) : j % len(x) + 1])
            ort_model(x[j % len(x) : j % len(x) + 1])
            if time.monotonic() > deadline:
                break
        deadline = time.monotonic() + budget_s
        for i in range(calls):
            if i >= 3 and time.monotonic() > deadline:  # torch threads can stall on a busy box
                break
            w = x[i % len(x) : i % len(x) + 1]
            order = (("onnxruntime", ort_model), ("torch", torch_call))
            for name, fn in order if i % 2 == 0 else reversed(order):
                t0 = time.perf_counter_ns()
                fn(w)
                times[name].append((time.perf_counter_ns() - t0) / 1e3)
        results[threads] = {k: float(np.median(v)) for k, v in times.items()} | {"calls": len(times["torch"])}
    torch.set_num_threads(default_threads)
    base, one = results[default_threads], results[1]
    # The ratio a target is judged on: torch at its better thread setting (torch's default of one thread
    # per core can be far slower on a shared 2-core box), each against the onnxruntime calls beside it.
    best = min((base["torch"] / base["onnxruntime"], default_threads), (one["torch"] / one["onnxruntime"], 1))
    return {
        "model": onnx_path.name,
        "built_from": f"quadnet.trainer.model, config {entry.config!r}, {net.__class__.__name__}",
        "windows": len(x),
        "calls": calls,
        "torch_version": torch.__version__,
        "max_abs_diff_m": float(np.max(np.abs(got - ref))),
        "max_rel_diff": max_rel,
        "torch_over_onnxruntime": best[0],
        "torch_threads": best[1],
        "torch_us": results[best[1]]["torch"],
        "onnxruntime_us": results[best[1]]["onnxruntime"],
        "by_torch_threads": {
            str(t): {
                "calls": r["calls"],
                "torch_us": r["torch"],
                "onnxruntime_us": r["onnxruntime"],
                "torch_over_onnxruntime": r["torch"] / r["onnxruntime"],
            }
            for t, r in results.items()
        },
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m quadnet.trainer.torch_bench", description=__doc__)
    parser.add_argument(
        "pairs", nargs="+", metavar="MODEL.onnx:WINDOWS.npy", help="a model and its float32 [N, 6, T] windows"
    )
    parser.add_argument("--calls", type=int, default=400)
    parser.add_argument(
        "--budget-s", type=float, default=20.0, help="at most this long per model and thread setting"
    )
    parser.add_argument("--out", type=Path, default=None, metavar="RESULT.json")
    args = parser.parse_args(argv)
    results = {}
    try:
        for pair in args.pairs:
            model, sep, windows = pair.rpartition(":")
            if not sep:
                raise QuadnetError(f"{pair!r}: give MODEL.onnx:WINDOWS.npy")
            x = np.ascontiguousarray(np.load(windows), dtype=np.float32)
            results[Path(model).name] = compare(Path(model), x, max(1, args.calls), args.budget_s)
    except (QuadnetError, OSError, ValueError) as exc:
        print(f"torch_bench: error: {exc}", file=sys.stderr, flush=True)
        return 2
    text = json.dumps(results, indent=2)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
