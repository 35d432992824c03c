"""``models/manifest.json``: the models' own contract, one typed entry per ONNX model.

``trainer export`` writes it (``ModelEntry.to_json``, ``write_manifest``) and the runtime reads it
(``read_manifest``): the same type both ways, so what one writes is exactly what the other reads. An entry
says which file does which task for which trajectory and precision, the window it eats (rate, samples, channel
order and units, raw SI: the normalization is inside the graph), its input and output, the split and metrics
it was chosen on, the command that made it, and its sha256; a float32 entry may carry its streaming pair
(``quadnet.trainer.streaming``: a prefix graph on the first T-1 columns, a close graph on the last).

Reading checks the whole directory: every listed file exists and matches its sha256 (its bytes are kept,
so a session is built from exactly what was checked), no ONNX file is left unlisted, names are unique.
Every problem is one ``QuadnetError`` naming the file and what to do.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.labels import DISPLACEMENT, DISPLACEMENT_FRAME
from quadnet.runtime.core.windows import CHANNEL_UNITS, CHANNELS, WindowSpec

MANIFEST = "manifest.json"
SCALAR_TASKS = ("distance", "height")
TASKS = (*SCALAR_TASKS, DISPLACEMENT)
TRAJECTORIES = ("horizontal", "vertical")  # the flight types; a scalar model is trained for one of them
ANY_TRAJECTORY = "any"  # a displacement model trained on every flight type
ENTRY_TRAJECTORIES = (*TRAJECTORIES, ANY_TRAJECTORY)
PRECISIONS = ("float32", "int8")
INPUT_NAME = "imu"
OUTPUT_NAME = "delta"
# A displacement model's output [N, 6]: the epoch's displacement in the label frame (DISPLACEMENT_FRAME)
# and the log-variance of each axis (an ensemble's: its mixture's, mean of the variances + variance of the
# means).
DISPLACEMENT_OUTPUT = "displacement"
DISPLACEMENT_COLUMNS = (
    "forward_m",
    "left_m",
    "up_m",
    "log_var_forward_m2",
    "log_var_left_m2",
    "log_var_up_m2",
)
DISPLACEMENT_UNITS = "m (forward, left, up), ln(m^2) (their log-variances)"
FIX = "re-run `trainer export` to rebuild models/"
# Two graphs of the same model agree when every output is within RTOL relative (ATOL_M absolute near zero):
# ONNX against torch at export, a streaming pair against its whole model at export and at load (measured:
# at most 1e-6 relative).
RTOL = 1e-4
ATOL_M = 1e-5


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def max_relative_error(got: np.ndarray, ref: np.ndarray) -> float:
    """Largest |got - ref| / max(|ref|, ATOL_M / RTOL): relative, absolute near zero; inf on a shape
    mismatch."""
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    if got.shape != ref.shape:
        return float("inf")
    return float(np.max(np.abs(got - ref) / np.maximum(np.abs(ref), ATOL_M / RTOL)))


def _fail(message: str) -> QuadnetError:
    return QuadnetError(message)


@dataclass(frozen=True)
class FileRef:
    """A file of the models directory and its sha256 (``data``: its bytes once read and checked)."""

    file: str
    sha256: str
    data: bytes | None = field(default=None, repr=False, compare=False)

    def to_json(self) -> dict[str, str]:
        return {"file": self.file, "sha256": self.sha256}


@dataclass(frozen=True)
class StreamingPair:
    prefix: FileRef
    close: FileRef
    states: int  # the prefix graph's outputs, which are the close graph's inputs after the last column
    prefix_input: str
    close_input: str
    max_rel: float  # against the whole model at export

    def to_json(self) -> dict[str, Any]:
        return {
            "prefix": {**self.prefix.to_json(), "input": self.prefix_input},
            "close": {**self.close.to_json(), "input": self.close_input},
            "states": self.states,
            "onnx_vs_torch_max_rel": self.max_rel,
        }


@dataclass(frozen=True)
class ModelEntry:
    name: str
    model: FileRef
    task: str
    trajectory: str
    precision: str
    sample_rate_hz: float
    window_samples: int
    input_name: str = INPUT_NAME
    output_name: str = OUTPUT_NAME
    channels: tuple[str, ...] = CHANNELS
    units: tuple[str, ...] = CHANNEL_UNITS
    split: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    command: str = ""
    config: str = ""
    streaming: StreamingPair | None = None
    # The trainer's git commit when the model was trained ("+dirty": with uncommitted changes; "": unknown).
    commit: str = ""

    @property
    def width(self) -> int:
        """Output values per window: 1 (a scalar task), 6 (displacement)."""
        return len(DISPLACEMENT_COLUMNS) if self.task == DISPLACEMENT else 1

    @property
    def spec(self) -> WindowSpec:
        return WindowSpec(sample_rate_hz=self.sample_rate_hz, window_samples=self.window_samples)

    @property
    def files(self) -> tuple[FileRef, ...]:
        pair = () if self.streaming is None else (self.streaming.prefix, self.streaming.close)
        return (self.model, *pair)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "file": self.model.file,
            "task": self.task,
            "trajectory": self.trajectory,
            "precision": self.precision,
            "sample_rate_hz": float(self.sample_rate_hz),
            "window": int(self.window_samples),
            "channels": list(self.channels),
            "units": list(self.units),
            "input": {
                "name": self.input_name,
                "shape": ["N", len(self.channels), int(self.window_samples)],
                "dtype": "float32",
            },
            "output": self._output_json(),
            "split": self.split,
            "metrics": self.metrics,
            "sha256": self.model.sha256,
            "command": self.command,
            "config": self.config,
        }
        if self.task == DISPLACEMENT:
            out["frame"] = DISPLACEMENT_FRAME
        if self.commit:
            out["commit"] = self.commit
        if self.streaming is not None:
            out["streaming"] = self.streaming.to_json()
        return out

    def _output_json(self) -> dict[str, Any]:
        if self.task != DISPLACEMENT:
            return {"name": self.output_name, "shape": ["N"], "dtype": "float32", "units": "m"}
        return {
            "name": self.output_name,
            "shape": ["N", self.width],
            "dtype": "float32",
            "units": DISPLACEMENT_UNITS,
            "columns": list(DISPLACEMENT_COLUMNS),
        }

    @classmethod
    def from_json(cls, item: Any, where: str) -> ModelEntry:
        """An entry as the manifest holds it, validated (files not read: ``read_manifest`` does)."""
        if not isinstance(item, dict):
            raise _fail(f"{where} is not an object; {FIX}")
        required = ("name", "file", "task", "trajectory", "precision", "sample_rate_hz", "window")
        missing = [k for k in (*required, "channels", "input", "output", "sha256") if k not in item]
        if missing:
            raise _fail(f"{where} lacks {', '.join(missing)}; {FIX}")
        where = f"{where.rsplit(' entry ', 1)[0]} model {item['name']!r}"
        task, trajectory, precision = item["task"], item["trajectory"], item["precision"]
        if task not in TASKS or trajectory not in ENTRY_TRAJECTORIES or precision not in PRECISIONS:
            raise _fail(
                f"{where}: task/trajectory/precision {task}/{trajectory}/{precision} not one of "
                f"{TASKS}/{ENTRY_TRAJECTORIES}/{PRECISIONS}; {FIX}"
            )
        if trajectory == ANY_TRAJECTORY and task != DISPLACEMENT:
            raise _fail(f"{where}: a {task} model is trained for one trajectory, not {trajectory!r}; {FIX}")
        try:
            rate, window = float(item["sample_rate_hz"]), int(item["window"])
            channels = tuple(str(c) for c in item["channels"])
            units = tuple(str(u) for u in item.get("units", CHANNEL_UNITS))
            inp, out = item["input"], item["output"]
            in_shape, in_dtype, in_name = list(inp["shape"]), inp["dtype"], str(inp["name"])
            out_shape, out_dtype, out_name = list(out["shape"]), out["dtype"], str(out["name"])
        except (KeyError, TypeError, ValueError) as exc:
            raise _fail(f"{where}: malformed rate/window/channels/input/output ({exc}); {FIX}") from exc
        if channels != CHANNELS or units != CHANNEL_UNITS:
            raise _fail(
                f"{where}: channels {list(channels)} in {list(units)} are not the runtime's {list(CHANNELS)} "
                f"in {list(CHANNEL_UNITS)}; {FIX}"
            )
        if len(in_shape) != 3 or in_shape[1:] != [len(CHANNELS), window] or in_dtype != "float32":
            raise _fail(
                f"{where}: input shape {in_shape} {in_dtype} is not [N, {len(CHANNELS)}, {window}] float32; "
                f"{FIX}"
            )
        if task == DISPLACEMENT:
            _check_displacement_output(where, item, out_shape, out_dtype)
        elif len(out_shape) != 1 or out_dtype != "float32":
            raise _fail(f"{where}: output shape {out_shape} {out_dtype} is not [N] float32; {FIX}")
        try:
            WindowSpec(sample_rate_hz=rate, window_samples=window)
        except QuadnetError as exc:
            raise _fail(f"{where}: {exc}; {FIX}") from exc
        return cls(
            name=str(item["name"]),
            model=_file_ref(where, item),
            task=task,
            trajectory=trajectory,
            precision=precision,
            sample_rate_hz=rate,
            window_samples=window,
            input_name=in_name,
            output_name=out_name,
            channels=channels,
            units=units,
            split=dict(item.get("split") or {}),
            metrics=dict(item.get("metrics") or {}),
            command=str(item.get("command", "")),
            config=str(item.get("config", "")),
            streaming=_streaming(where, item.get("streaming")),
            commit=str(item.get("commit", "")),
        )


def _check_displacement_output(where: str, item: dict, shape: list, dtype: str) -> None:
    """A displacement entry's output is [N, 6] float32 with the runtime's columns, in the runtime's frame
    (a model trained in another frame would be rotated back wrong)."""
    width = len(DISPLACEMENT_COLUMNS)
    if len(shape) != 2 or shape[1] != width or dtype != "float32":
        raise _fail(f"{where}: output shape {shape} {dtype} is not [N, {width}] float32; {FIX}")
    columns = tuple(item["output"].get("columns", ()))
    if columns != DISPLACEMENT_COLUMNS:
        raise _fail(f"{where}: output columns {list(columns)} are not {list(DISPLACEMENT_COLUMNS)}; {FIX}")
    if item.get("frame") != DISPLACEMENT_FRAME:
        raise _fail(
            f"{where}: its frame {item.get('frame')!r} is not the runtime's label frame "
            f"({DISPLACEMENT_FRAME}); {FIX}"
        )


def _file_ref(where: str, item: Any) -> FileRef:
    try:
        name, sha = str(item["file"]), str(item["sha256"]).lower()
    except (KeyError, TypeError) as exc:
        raise _fail(f"{where}: a file entry lacks file/sha256; {FIX}") from exc
    if Path(name).name != name or not name:
        raise _fail(f"{where}: file {name!r} must be a plain file name inside the models directory")
    return FileRef(name, sha)


def _streaming(where: str, item: Any) -> StreamingPair | None:
    if item is None:
        return None
    if not isinstance(item, dict) or not {"prefix", "close", "states"} <= item.keys():
        raise _fail(f"{where}: streaming must hold prefix, close and states; {FIX}")
    try:
        states = int(item["states"])
        prefix_input = str(item["prefix"].get("input", ""))
        close_input = str(item["close"].get("input", ""))
        max_rel = float(item.get("onnx_vs_torch_max_rel", 0.0))
    except (AttributeError, TypeError, ValueError) as exc:
        raise _fail(f"{where}: malformed streaming pair ({exc}); {FIX}") from exc
    return StreamingPair(
        prefix=_file_ref(f"{where} (streaming prefix)", item["prefix"]),
        close=_file_ref(f"{where} (streaming close)", item["close"]),
        states=states,
        prefix_input=prefix_input,
        close_input=close_input,
        max_rel=max_rel,
    )


def _checked(root: Path, where: str, ref: FileRef) -> FileRef:
    """``ref`` with its bytes, read once and checked against its sha256."""
    path = root / ref.file
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise _fail(f"{where}: {path} is missing; {FIX}") from exc
    except OSError as exc:
        raise _fail(f"{where}: cannot read {path} ({exc.strerror})") from exc
    if sha256_hex(data) != ref.sha256:
        raise _fail(f"{path}: sha256 does not match {MANIFEST} (file changed or corrupt); {FIX}")
    return FileRef(ref.file, ref.sha256, data)


def _with_data(root: Path, where: str, entry: ModelEntry) -> ModelEntry:
    from dataclasses import replace

    pair = entry.streaming
    if pair is not None:
        pair = replace(
            pair,
            prefix=_checked(root, f"{where} (streaming prefix)", pair.prefix),
            close=_checked(root, f"{where} (streaming close)", pair.close),
        )
    return replace(entry, model=_checked(root, where, entry.model), streaming=pair)


def read_manifest(models_dir: str | Path) -> list[ModelEntry]:
    """Every entry of the manifest, each file read and checked against its sha256."""
    root = Path(models_dir)
    if not root.is_dir():
        raise _fail(f"models directory {root} does not exist; {FIX} or pass --models DIR")
    manifest_path = root / MANIFEST
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise _fail(f"{manifest_path} not found; {FIX}") from exc
    except (OSError, ValueError) as exc:
        raise _fail(f"{manifest_path} is not readable JSON ({exc}); {FIX}") from exc
    items = manifest.get("models") if isinstance(manifest, dict) else None
    if not isinstance(items, list) or not items:
        raise _fail(f'{manifest_path} has no "models" list; {FIX}')
    entries = []
    for i, item in enumerate(items):
        entry = ModelEntry.from_json(item, f"{manifest_path} entry {i}")
        entries.append(_with_data(root, f"{manifest_path} model {entry.name!r}", entry))
    listed = {ref.file for e in entries for ref in e.files}
    extra = sorted(p.name for p in root.glob("*.onnx") if p.name not in listed)
    if extra:
        raise _fail(f"{root}: ONNX file(s) {', '.join(extra)} not listed in {MANIFEST}; remove them or {FIX}")
    names = [e.name for e in entries]
    if len(set(names)) != len(names):
        raise _fail(f"{manifest_path}: model names are not unique; {FIX}")
    return entries


def write_manifest(models_dir: str | Path, entries: list[ModelEntry]) -> Path:
    """Merge ``entries`` into the manifest by name (entries of other names are kept if their file exists)."""
    root = Path(models_dir)
    path = root / MANIFEST
    old: list[dict] = []
    if path.is_file():
        try:
            old = json.loads(path.read_text())["models"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise _fail(f"{path}: not a valid manifest ({exc}); delete it and export again") from exc
    new_names = {e.name for e in entries}
    kept = [e for e in old if e.get("name") not in new_names and (root / str(e.get("file", ""))).is_file()]
    items = [*kept, *(e.to_json() for e in entries)]
    items.sort(key=lambda e: (e["trajectory"], e["task"], e["precision"], e["name"]))
    path.write_text(json.dumps({"models": items}, indent=2) + "\n")
    return path


def model_name(trajectory: str, task: str, precision: str) -> str:
    return f"{trajectory}-{task}" + ("-int8" if precision == "int8" else "")
