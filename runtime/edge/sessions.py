"""ONNX sessions of the models directory: built from the manifest's checked bytes, and checked against
their entries before anything subscribes.

``onnx_session`` is the one builder of an onnxruntime session (the trainer's evaluations use it too).
``OnnxModel`` is one manifest entry's whole graph (float32 [N, C, T] windows -> [N] metres for a scalar
task, [N, 6] for the displacement task: forward, left, up and their log-variances) and, for a float32 entry,
its streaming pair (``StreamingModel``), checked against the whole graph on fixed windows (a swapped or
foreign pair fails here, not in flight). Every file carries its manifest entry's contract in its metadata
(``quadnet.runtime.core.contract``), compared with the manifest when its session is built.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.runtime.core import contract
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.manifest import FIX, RTOL, ModelEntry, max_relative_error
from quadnet.runtime.core.windows import CHANNELS

# The newest ONNX IR version each onnxruntime release loads (measured: a model saved at IR 7..14 loaded by
# each release, /work/notes/ecosystem.md section 5). ``ORT_MINIMUM`` is pyproject's ``onnxruntime>=`` (a test
# checks that they agree, and that every shipped file is at most ``MAX_IR``); the trainer writes no newer IR.
ORT_MAX_IR = {"1.20": 10, "1.21": 10, "1.22": 10, "1.23": 11, "1.24": 13, "1.32": 14}
ORT_MINIMUM = "1.20"
MAX_IR = ORT_MAX_IR[ORT_MINIMUM]
_IR_REFUSED = re.compile(r"Unsupported model IR version: (\d+), max supported IR version: (\d+)")


def _load_error(name: str, exc: Exception) -> QuadnetError:
    """onnxruntime's refusal as one line that names the real cause: an IR version newer than this
    onnxruntime loads is fixed by another onnxruntime, not by exporting again."""
    import onnxruntime as ort

    ir = _IR_REFUSED.search(str(exc))
    if ir is None:
        return QuadnetError(f"{name}: onnxruntime cannot load it ({type(exc).__name__}); {FIX}")
    need, have = int(ir.group(1)), int(ir.group(2))
    loads = [v for v, top in ORT_MAX_IR.items() if top >= need]
    fix = f"upgrade onnxruntime (>= {loads[0]} loads IR {need})" if loads else "upgrade onnxruntime"
    return QuadnetError(
        f"{name}: ONNX IR version {need} is newer than this onnxruntime {ort.__version__} loads (at most IR "
        f"{have}); {fix}, or export the file at IR <= {have}"
    )


def onnx_session(model: bytes | str | Path, threads: int = 1, name: str = "") -> Any:
    """An onnxruntime CPU session on a model's bytes (or file). One small window a second: a single
    intra-op thread beats a pool on 2 cores (no wake-up cost) and leaves the other core to Zenoh and the
    decoder; the trainer's batch evaluations pass more."""
    import onnxruntime as ort
    from onnxruntime.capi import onnxruntime_pybind11_state as ort_errors

    if isinstance(model, str | Path):
        path = Path(model)
        name = name or str(path)
        try:
            model = path.read_bytes()
        except OSError as exc:
            raise QuadnetError(f"ONNX model {path} cannot be read ({exc.strerror})") from exc
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(model, sess_options=opts, providers=["CPUExecutionProvider"])
    except (
        RuntimeError,
        ort_errors.Fail,
        ort_errors.InvalidGraph,
        ort_errors.InvalidProtobuf,
        ort_errors.InvalidArgument,
        ort_errors.NoModel,
        ort_errors.NotImplemented,
        ort_errors.RuntimeException,
    ) as exc:
        raise _load_error(name, exc) from exc


def _session_of(entry: ModelEntry, role: str, threads: int) -> Any:
    """The session of ``entry``'s file in ``role`` (model, prefix or close)."""
    pair = entry.streaming
    ref = entry.model if role == "model" or pair is None else pair.prefix if role == "prefix" else pair.close
    assert ref.data is not None, "read_manifest gives every file's bytes"
    return onnx_session(ref.data, threads, ref.file)


def _check_contract(session: Any, entry: ModelEntry, role: str) -> None:
    """What the file says about itself (its metadata) is what the manifest says about it."""
    contract.check(session.get_modelmeta().custom_metadata_map, entry, role)


def _dim_ok(actual: Any, expected: int | None) -> bool:
    """A dynamic batch axis is a name (or None) in the graph; a fixed axis must equal ``expected``."""
    if expected is None:
        return not isinstance(actual, int) or actual < 0
    return actual == expected


class StreamingModel:
    """The prefix/close pair of one model: ``prefix`` [N, C, T-1] -> states, ``close`` ([N, C, 1], states)
    -> the whole graph's output on the whole window ([N], or [N, 6] for displacement)."""

    def __init__(self, entry: ModelEntry, threads: int, whole: Any) -> None:
        assert entry.streaming is not None
        self.prefix_session = _session_of(entry, "prefix", threads)
        self.close_session = _session_of(entry, "close", threads)
        self._check_graphs(entry)
        _check_contract(self.prefix_session, entry, "prefix")
        _check_contract(self.close_session, entry, "close")
        self._head = self.prefix_session.get_inputs()[0].name
        inputs = [i.name for i in self.close_session.get_inputs()]
        self._last, self._states = inputs[0], inputs[1:]
        self._check_against(entry, whole)

    def _check_graphs(self, entry: ModelEntry) -> None:
        """The pair's graphs fit each other and the whole model's window (one line naming the file if not)."""
        pair = entry.streaming
        assert pair is not None
        c, t = len(CHANNELS), entry.window_samples
        p_in, p_out = self.prefix_session.get_inputs(), self.prefix_session.get_outputs()
        c_in, c_out = self.close_session.get_inputs(), self.close_session.get_outputs()
        name_p, name_c = pair.prefix.file, pair.close.file
        if entry.precision != "float32":
            raise QuadnetError(f"{entry.model.file}: only float32 models carry a streaming pair; {FIX}")
        tensors = [*p_in, *p_out, *c_in, *c_out]
        if any(v.type != "tensor(float)" or not _dim_ok(v.shape[0] if v.shape else 1, None) for v in tensors):
            raise QuadnetError(f"{name_p}/{name_c}: not float32 tensors with a dynamic batch axis; {FIX}")
        if len(p_in) != 1 or list(p_in[0].shape)[1:] != [c, t - 1] or len(p_out) != pair.states:
            raise QuadnetError(
                f"{name_p}: not a prefix graph for [N, {c}, {t}] windows with {pair.states} states; {FIX}"
            )
        if (
            len(c_in) != pair.states + 1
            or list(c_in[0].shape)[1:] != [c, 1]
            or [i.name for i in c_in[1:]] != [o.name for o in p_out]
            or [list(i.shape)[1:2] for i in c_in[1:]] != [list(o.shape)[1:2] for o in p_out]
            or len(c_out) != 1
            or list(c_out[0].shape)[1:] != _output_dims(entry)
        ):
            raise QuadnetError(f"{name_c}: not the close graph of {name_p} (inputs/outputs differ); {FIX}")

    def _check_against(self, entry: ModelEntry, whole: Any) -> None:
        """The pair must give the whole model's outputs: on fixed pseudo-random windows (three of them, so
        that a graph whose batch axis is not dynamic fails here, not in flight). A pair of another model
        (same shapes, other weights) fails too."""
        rng = np.random.default_rng(20261213)
        x = rng.normal(0.0, 1.0, (3, len(CHANNELS), entry.window_samples)).astype(np.float32)
        x *= np.array([2, 2, 2, 60, 60, 60], np.float32)[:, None]
        x[:, 2] += 9.81  # gravity on acc_z: windows like a level flight's
        try:
            want = whole.run(None, {entry.input_name: x})[0]
            got = self.close(
                np.ascontiguousarray(x[:, :, -1:]), self.prefix(np.ascontiguousarray(x[:, :, :-1]))
            )
        except Exception as exc:  # onnxruntime's own error types: any failure here is the pair's fault
            raise QuadnetError(
                f"{entry.model.file}: its streaming pair fails on a batch of 3 windows "
                f"({type(exc).__name__}); {FIX}"
            ) from exc
        if max_relative_error(got, want) > RTOL:
            raise QuadnetError(
                f"{entry.model.file}: its streaming pair does not give the model's outputs; {FIX}"
            )

    def prefix(self, x_head: np.ndarray) -> list[np.ndarray]:
        return self.prefix_session.run(None, {self._head: x_head})

    def close(self, last: np.ndarray, states: Sequence[np.ndarray]) -> np.ndarray:
        """[N] (a scalar task) or [N, 6] (displacement)."""
        feed = dict(zip(self._states, states, strict=True))
        feed[self._last] = last
        return self.close_session.run(None, feed)[0]


class OnnxModel:
    """One model: float32 [N, C, T] windows -> float32 [N] metres, or [N, 6] for displacement (and its
    streaming pair, if any)."""

    def __init__(self, entry: ModelEntry, threads: int, streaming: bool = True) -> None:
        self.entry = entry
        self.session = _session_of(entry, "model", threads)
        self._check_graph()
        _check_contract(self.session, entry, "model")
        self._input = entry.input_name
        self.stream = StreamingModel(entry, threads, self.session) if streaming and entry.streaming else None

    def _check_graph(self) -> None:
        entry, name = self.entry, self.entry.model.file
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1:
            raise QuadnetError(
                f"{name}: the graph has {len(inputs)} inputs and {len(outputs)} outputs, not 1 and 1; {FIX}"
            )
        i, o = inputs[0], outputs[0]
        if i.name != entry.input_name or o.name != entry.output_name:
            raise QuadnetError(
                f"{name}: graph input/output {i.name!r}/{o.name!r}, the manifest says "
                f"{entry.input_name!r}/{entry.output_name!r}; {FIX}"
            )
        shape = list(i.shape)
        if len(shape) != 3 or not (
            _dim_ok(shape[0], None)
            and _dim_ok(shape[1], len(CHANNELS))
            and _dim_ok(shape[2], entry.window_samples)
        ):
            raise QuadnetError(
                f"{name}: graph input shape {shape} is not [N, {len(CHANNELS)}, {entry.window_samples}] "
                f"as the manifest says; {FIX}"
            )
        if i.type != "tensor(float)" or o.type != "tensor(float)":
            raise QuadnetError(f"{name}: graph types {i.type} -> {o.type}, expected float32 tensors; {FIX}")
        want = ["N", *_output_dims(entry)]
        if list(o.shape)[1:] != want[1:] or len(list(o.shape)) != len(want):
            raise QuadnetError(f"{name}: graph output shape {list(o.shape)} is not {want}; {FIX}")

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """[N] (a scalar task) or [N, 6] (displacement)."""
        return self.session.run(None, {self._input: x})[0]


def _output_dims(entry: ModelEntry) -> list[int]:
    """The output's dimensions after the batch axis: none for a scalar task, [6] for displacement."""
    return [] if entry.width == 1 else [entry.width]
