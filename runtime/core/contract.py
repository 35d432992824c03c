"""What every ONNX file of a models directory says about itself: its manifest entry's contract, as ONNX
``metadata_props`` (string -> string) and a doc string, so that a file copied alone still says which
model it is, what it eats and who made it.

``trainer`` writes them (``quadnet.trainer.contract.stamp_contract``, at export and by ``trainer stamp``) and
the runtime compares what onnxruntime reads back (``custom_metadata_map``) with the manifest before it runs a
file (``quadnet.runtime.edge.inference``). The same function (``metadata``) gives both sides the expected
values, so they cannot drift apart. Keys are ``quadnet.*``; other keys (e.g. the quantizer's) are left alone.
"""

from __future__ import annotations

from collections.abc import Mapping

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.labels import DISPLACEMENT, DISPLACEMENT_FRAME
from quadnet.runtime.core.manifest import DISPLACEMENT_COLUMNS, FIX, MANIFEST, ModelEntry

PREFIX = "quadnet."
VERSION = "1"
ROLES = ("model", "prefix", "close")  # the whole graph, the streaming pair's two graphs
STAMP = "run `trainer stamp --models DIR` (or re-run `trainer export`)"
NORMALIZATION = (
    "inside the graph (per-channel mean and std of the training windows): feed raw SI units, "
    "the output is in metres"
)
DISPLACEMENT_NORMALIZATION = (
    "inside the graph (per-channel mean and std of the training windows, per-axis target mean and std): "
    "feed raw SI units, the outputs are in metres and ln(m^2)"
)
FRAME = {
    "distance": "input: each IMU's own sensor axes (specific force and angular rate as measured); "
    "output: the distance flown in the horizontal plane over the window, m",
    "height": "input: each IMU's own sensor axes (specific force and angular rate as measured); "
    "output: the height change over the window, m, up positive",
    DISPLACEMENT: "input: each IMU's own sensor axes (specific force and angular rate as measured); "
    f"output: {DISPLACEMENT_FRAME}; then each axis' log-variance, ln(m^2)",
}


def _io(entry: ModelEntry, role: str) -> tuple[str, str]:
    c, t = len(entry.channels), entry.window_samples
    out = f"{entry.output_name} float32 [N], m"
    if entry.task == DISPLACEMENT:
        out = f"{entry.output_name} float32 [N, {entry.width}]: {', '.join(DISPLACEMENT_COLUMNS)}"
    pair = entry.streaming
    if role == "model":
        return f"{entry.input_name} float32 [N, {c}, {t}]", out
    if pair is None:
        raise QuadnetError(f"{entry.name}: no streaming pair, so no {role} graph")
    states = f"state_0..state_{pair.states - 1}"
    if role == "prefix":
        return (
            f"{pair.prefix_input} float32 [N, {c}, {t - 1}] (the window's first {t - 1} columns)",
            f"{states} float32 (the close graph's inputs)",
        )
    return f"{pair.close_input} float32 [N, {c}, 1] (the window's last column) + {states}", out


def file_of(entry: ModelEntry, role: str) -> str:
    if role == "model":
        return entry.model.file
    if entry.streaming is None:
        raise QuadnetError(f"{entry.name}: no streaming pair, so no {role} graph")
    return entry.streaming.prefix.file if role == "prefix" else entry.streaming.close.file


def metadata(entry: ModelEntry, role: str) -> dict[str, str]:
    """The ``quadnet.*`` metadata of ``entry``'s file in ``role`` (model, prefix or close)."""
    if role not in ROLES:
        raise QuadnetError(f"unknown graph role {role!r}; one of {', '.join(ROLES)}")
    inputs, outputs = _io(entry, role)
    values = {
        "contract": VERSION,
        "manifest": MANIFEST,
        "manifest_name": entry.name,
        "role": role,
        "task": entry.task,
        "trajectory": entry.trajectory,
        "precision": entry.precision,
        "config": entry.config,
        "frame": FRAME[entry.task],
        "sample_rate_hz": repr(float(entry.sample_rate_hz)),
        "window_samples": str(int(entry.window_samples)),
        "channels": ",".join(entry.channels),
        "units": ",".join(entry.units),
        "normalization": DISPLACEMENT_NORMALIZATION if entry.task == DISPLACEMENT else NORMALIZATION,
        "inputs": inputs,
        "outputs": outputs,
        "command": entry.command,
        "commit": entry.commit,
    }
    return {PREFIX + k: v for k, v in values.items()}


def doc_string(entry: ModelEntry, role: str) -> str:
    """One paragraph a person reads in a model viewer (Netron, onnx.load)."""
    m = metadata(entry, role)
    what = {"model": "model", "prefix": "streaming prefix graph", "close": "streaming close graph"}[role]
    return (
        f"QuadNet-MIMU {entry.trajectory} {entry.task} {what} ({entry.precision}, {entry.config or '?'} "
        f"config), {MANIFEST} entry {entry.name!r}. Window: {entry.window_samples} samples at "
        f"{entry.sample_rate_hz:g} Hz of {m[PREFIX + 'channels']} in {m[PREFIX + 'units']}; "
        f"normalization {m[PREFIX + 'normalization']}. {FRAME[entry.task]}. Inputs: {m[PREFIX + 'inputs']}; "
        "outputs: "
        f"{m[PREFIX + 'outputs']}. Made by `{entry.command or '?'}` at commit {entry.commit or '?'}. "
        f"Every fact is also in metadata_props ({PREFIX}*)."
    )


def check(found: Mapping[str, str], entry: ModelEntry, role: str) -> None:
    """``found`` (a file's metadata as onnxruntime reads it) says what the manifest says, key by key;
    else one ``QuadnetError`` line naming the file and the first key that differs."""
    name = file_of(entry, role)
    if not any(k.startswith(PREFIX) for k in found):
        raise QuadnetError(f"{name}: carries no {PREFIX}* contract in its metadata; {STAMP}")
    for key, want in metadata(entry, role).items():
        got = found.get(key)
        if got != want:
            raise QuadnetError(
                f"{name}: its metadata says {key}={got!r}, {MANIFEST} says {want!r} (a file of another "
                f"model or export); {FIX}"
            )
