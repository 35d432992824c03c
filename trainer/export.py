"""Trained runs -> ONNX files and ``models/manifest.json`` (the runtime's only source of model facts).

``trainer export`` exports the shipped runs (``runs/<name>/best.pt`` + ``summary.json`` written by ``trainer
train``): input ``imu`` float32 [N, 6, 120] raw SI units, dynamic N; output ``delta`` float32 [N] metres;
normalization in the graph. Each file is checked (``onnx.checker``) and run through onnxruntime against torch
on real windows of its training flights before it is listed. ``--int8`` adds a statically quantized copy (QDQ,
per-channel weights), calibrated on training windows. Each float32 model also gets its streaming pair
(``quadnet.trainer.streaming``: ``*_prefix.onnx`` and ``*_close.onnx``), checked the same way against torch
and listed under the entry's ``streaming``. Every file is then stamped with its entry's contract
(``quadnet.trainer.contract``: metadata, doc string, an IR version onnxruntime 1.20 loads).

The torch exporter used is the TorchScript one (``dynamo=False``): the dynamo exporter of torch 2.13 needs
onnxscript, which is not a dependency of this project.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.labels import DISPLACEMENT
from quadnet.runtime.core.manifest import (
    INPUT_NAME,
    OUTPUT_NAME,
    RTOL,
    FileRef,
    ModelEntry,
    StreamingPair,
    max_relative_error,
    model_name,
    sha256_hex,
    write_manifest,
)
from quadnet.runtime.core.windows import WindowSpec, to_model_input
from quadnet.runtime.edge.inference import onnx_session
from quadnet.trainer.contract import flight_rows, stamp_entry
from quadnet.trainer.runs import RUNS_DIR, RunSummary, load_run, run_task
from quadnet.trainer.splits import FLIGHTS_DIR, flight_file

OPSET = 17
SHIPPED_RUNS = ("D3-distance", "D4-distance", "D4-height", "HV-displacement")


def file_ref(path: Path) -> FileRef:
    return FileRef(Path(path).name, sha256_hex(Path(path).read_bytes()))


def int8_entry(entry: ModelEntry, name: str, path: Path, metrics: dict) -> ModelEntry:
    """The manifest entry of a float32 entry's int8 copy (a whole graph: no streaming pair)."""
    return replace(entry, name=name, model=file_ref(path), precision="int8", metrics=metrics, streaming=None)


def export_onnx(model, path: Path, output_name: str = OUTPUT_NAME) -> Path:
    """Write ``model`` (a QuadNet, or a displacement model) as ONNX with a dynamic batch axis, and check
    the file."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    dummy = torch.zeros(2, model.config.in_channels, model.config.window_samples)
    return _torch_export(model, dummy, path, [INPUT_NAME], [output_name])


def _torch_export(module, dummy, path: Path, input_names: list[str], output_names: list[str]) -> Path:
    """``module`` to ONNX (TorchScript exporter), every input and output with a dynamic batch axis N."""
    import onnx
    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            module,
            (dummy,),
            str(path),
            input_names=input_names,
            output_names=output_names,
            dynamic_axes={name: {0: "N"} for name in (*input_names, *output_names)},
            opset_version=OPSET,
            dynamo=False,
        )
    # The exporter cannot always infer a non-batch output dim (a displacement model's Concat of means and
    # log-variances comes out as a named dim): write the sizes the module gives, which the runtime checks.
    with torch.no_grad():
        ref = module(dummy)
    shapes = [tuple(t.shape) for t in (ref if isinstance(ref, tuple | list) else (ref,))]
    model = onnx.load(str(path))
    for out, shape in zip(model.graph.output, shapes, strict=True):
        for dim, size in zip(list(out.type.tensor_type.shape.dim)[1:], shape[1:], strict=True):
            if not dim.HasField("dim_value"):
                dim.dim_value = int(size)
    onnx.save(model, str(path))
    onnx.checker.check_model(model, full_check=True)
    return path


def export_streaming(model, float_path: Path, x: np.ndarray, output_name: str = OUTPUT_NAME) -> StreamingPair:
    """The prefix and close graphs of ``model`` beside ``float_path``, checked on windows ``x`` against
    torch (close(prefix(head), last) vs the whole model); the manifest entry's streaming pair."""
    import onnx
    import torch

    from quadnet.trainer.streaming import HEAD_INPUT, LAST_INPUT, close_graph, split, state_names

    prefix, _, n_states = split(model)
    names = state_names(n_states)
    stem = Path(float_path).with_suffix("")
    prefix_path, close_path = Path(f"{stem}_prefix.onnx"), Path(f"{stem}_close.onnx")
    dummy = torch.zeros(2, model.config.in_channels, model.config.window_samples - 1)
    _torch_export(prefix, dummy, prefix_path, [HEAD_INPUT], names)
    onnx.save(close_graph(prefix.fused, OPSET, output_name), str(close_path))
    with torch.no_grad():
        ref = model.eval()(torch.from_numpy(x)).numpy()
    states = onnx_session(prefix_path, 2).run(None, {HEAD_INPUT: np.ascontiguousarray(x[:, :, :-1])})
    feed = {LAST_INPUT: np.ascontiguousarray(x[:, :, -1:]), **dict(zip(names, states, strict=True))}
    got = onnx_session(close_path, 2).run(None, feed)[0]
    rel = max_relative_error(got, ref)
    if rel > RTOL:
        raise QuadnetError(f"{close_path}: the streaming pair differs from torch by {rel:.2e} relative")
    return StreamingPair(
        prefix=file_ref(prefix_path),
        close=file_ref(close_path),
        states=n_states,
        prefix_input=HEAD_INPUT,
        close_input=LAST_INPUT,
        max_rel=rel,
    )


def onnx_vs_torch(model, onnx_path: Path, x: np.ndarray) -> float:
    """Largest |onnx - torch| / max(|torch|, ATOL) over windows ``x``; raises past RTOL."""
    import torch

    with torch.no_grad():
        ref = model.eval()(torch.from_numpy(x)).numpy()
    got = onnx_session(onnx_path, 2).run(None, {INPUT_NAME: x})[0]
    if got.shape != ref.shape:
        raise QuadnetError(f"{onnx_path}: output shape {got.shape}, torch gives {ref.shape}")
    rel = max_relative_error(got, ref)
    if rel > RTOL:
        raise QuadnetError(f"{onnx_path}: onnxruntime differs from torch by {rel:.2e} relative (> {RTOL})")
    return rel


class WindowReader:
    """onnxruntime calibration reader: batches of real training windows."""

    def __init__(self, x: np.ndarray, batch: int = 64) -> None:
        self._batches = iter([x[i : i + batch] for i in range(0, len(x), batch)])

    def get_next(self) -> dict[str, np.ndarray] | None:
        batch = next(self._batches, None)
        return None if batch is None else {INPUT_NAME: batch}


def float_layers(graph) -> list[str]:
    """Names of every member's first convolution (fed by the normalization) and last fully connected layer
    (the one no ReLU follows: it feeds the output): the layers that stay float32 in the int8 copy."""
    producer = {out: node for node in graph.node for out in node.output}
    consumers: dict[str, list] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    keep = []
    for node in graph.node:
        if node.op_type == "Conv" and getattr(producer.get(node.input[0]), "op_type", "") == "Div":
            keep.append(node.name)
        if node.op_type == "Gemm" and not any(c.op_type == "Relu" for c in consumers.get(node.output[0], [])):
            keep.append(node.name)
    return keep


def quantize_int8(float_path: Path, int8_path: Path, calibration: np.ndarray) -> Path:
    """Static QDQ quantization (int8 per-channel weights, int8 activations), calibrated on real windows."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    int8_path = Path(int8_path)
    prep = int8_path.with_suffix(".prep.onnx")
    # Only the convolutions and the hidden fully connected layers, and not the first convolution: its
    # input holds six channels of very different dynamics (measured on real windows: quantizing that one
    # tensor alone costs 0.5-3 m RMS per epoch, every other layer together a few cm), so the input, its
    # normalization, the first convolution and the output de-normalization stay float32.
    keep_float = float_layers(onnx.load(str(float_path)).graph)
    try:
        quant_pre_process(str(float_path), str(prep), skip_symbolic_shape=True)
        quantize_static(
            str(prep),
            str(int8_path),
            WindowReader(calibration),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
            op_types_to_quantize=["Conv", "Gemm"],
            nodes_to_exclude=keep_float,
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
        )
    finally:
        prep.unlink(missing_ok=True)
    onnx.checker.check_model(onnx.load(str(int8_path)), full_check=True)
    return int8_path


def calibration_windows(summary: RunSummary, flights_dir: Path, n: int, seed: int = 0) -> np.ndarray:
    """Real training windows of the run (its window spec) for int8 calibration and the ONNX check: single
    IMUs and all-IMU averages."""
    paths = [flight_file(flights_dir, summary.experiment.folder, p) for p in summary.split.train]
    return sampled_rows(paths, summary.window, n, seed)


def sampled_rows(paths: list[Path], spec: WindowSpec, n: int, seed: int = 0) -> np.ndarray:
    """``n`` of these flights' model rows (each IMU's windows and their RDA mean), drawn at random."""
    from quadnet.runtime.flightlog import read_flight

    windows = []
    for path in paths:
        windows += flight_rows(read_flight(path), spec)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(windows), size=min(n, len(windows)), replace=False)
    return to_model_input([windows[i] for i in sorted(pick)])


def export_run(
    run_dir: Path, models_dir: Path, flights_dir: Path, int8: bool, command: str, calib_windows: int = 512
) -> list[ModelEntry]:
    """Export one trained run (checkpoint + summary) to ONNX (+ int8); returns its manifest entries."""
    from quadnet.trainer.evaluate import evaluate_flight

    if run_task(run_dir) == DISPLACEMENT:
        from quadnet.trainer.displacement_export import export_displacement_run

        return export_displacement_run(run_dir, models_dir, flights_dir, int8, command, calib_windows)

    run = load_run(run_dir)
    s = run.summary
    trained_by = s.command or f"trainer train {s.experiment.name} {s.task}"
    command = trained_by if command == trained_by else f"{trained_by} && {command}"
    task, trajectory = s.task, s.experiment.folder
    spec = s.window
    # The manifest carries rate and samples (ModelEntry.spec); the runtime takes the rest as the default.
    if WindowSpec(spec.sample_rate_hz, spec.window_samples) != spec:
        raise QuadnetError(
            f"{run_dir}: its window spec {spec} has a max gap the manifest cannot carry to the runtime; "
            "train it with the default max_gap_s"
        )
    name = model_name(trajectory, task, "float32")
    onnx_path = export_onnx(run.model, Path(models_dir) / f"{name.replace('-', '_')}.onnx")
    calib = calibration_windows(s, flights_dir, calib_windows)
    agreement = onnx_vs_torch(run.model, onnx_path, calib)
    metrics = {**s.manifest_metrics(), "onnx_vs_torch_max_rel": agreement}
    streaming = None
    try:
        streaming = export_streaming(run.model, onnx_path, calib)
    except QuadnetError as exc:  # a config the split does not cover (input pooling, batch norm)
        if "streaming split" not in str(exc):
            raise
        print(f"export: {name}: no streaming pair ({exc})", file=sys.stderr)
    entry = ModelEntry(
        name=name,
        model=file_ref(onnx_path),
        task=task,
        trajectory=trajectory,
        precision="float32",
        sample_rate_hz=spec.sample_rate_hz,
        window_samples=spec.window_samples,
        split=s.manifest_split(),
        metrics=metrics,
        command=command,
        config=s.settings.config,
        streaming=streaming,
        commit=s.commit,
    )
    entries = [entry]
    if int8:
        from quadnet.runtime.flightlog import read_flight

        q_name = model_name(trajectory, task, "int8")
        q_path = quantize_int8(onnx_path, Path(models_dir) / f"{q_name.replace('-', '_')}.onnx", calib)
        test_log = read_flight(flight_file(flights_dir, trajectory, s.split.test))
        q_eval = evaluate_flight(test_log, onnx_session(q_path, 2), task, modes=("rda",), spec=spec)
        n_all = max(q_eval["table"]["rda"])
        q_metrics = {
            "test_rmse_rda_all_m": q_eval["table"]["rda"][n_all]["rmse"],
            "test_rmse_rda_1imu_m": q_eval["table"]["rda"][1]["rmse"],
            "float32_test_rmse_rda_all_m": metrics.get("test_rmse_rda_all_m"),
        }
        entries.append(int8_entry(entry, q_name, q_path, q_metrics))
    # Each file says what it is (checked: the same outputs bit for bit), and the sha256s are the stamped
    # files'.
    return [stamp_entry(models_dir, e, calib) for e in entries]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        help="export trained runs to ONNX and write models/manifest.json",
        description="Export trained runs (runs/<name>/best.pt + summary.json) to ONNX, each float32 model "
        "with its streaming pair, checked against torch on real windows, and merge their entries into "
        "MODELS/manifest.json (the runtime's only source of model facts).",
    )
    p.add_argument("--runs", type=Path, default=RUNS_DIR, help="folder of trained runs (default runs/)")
    p.add_argument(
        "--names", nargs="+", default=list(SHIPPED_RUNS), help="runs to export (default: the shipped four)"
    )
    p.add_argument("--models", type=Path, default=Path("models"), help="output folder (default models/)")
    p.add_argument(
        "--flights",
        type=Path,
        default=FLIGHTS_DIR,
        help="flight logs: calibration, int8 test (default data/flights)",
    )
    p.add_argument("--int8", action="store_true", help="also write statically quantized int8 copies")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(2)
    entries = []
    for name in args.names:
        run_dir = args.runs / name
        if not (run_dir / "best.pt").is_file():
            raise QuadnetError(
                f"no trained run {run_dir}: run `trainer train` (or `trainer reproduce`) first"
            )
        entries += export_run(run_dir, args.models, args.flights, args.int8, args.command_line)
    path = write_manifest(args.models, entries)
    for e in entries:
        size_kb = (args.models / e.model.file).stat().st_size / 1024
        print(f"{e.name:28s} {e.model.file:34s} {size_kb:8.0f} kB  {e.precision}")
    print(f"wrote {path}")
    return 0
