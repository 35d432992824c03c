"""Every ONNX file stamped with its manifest entry's contract, and ``trainer stamp`` (the same on a models
directory in place).

``stamp_entry`` is the one writer, used by ``trainer export`` for new files and by ``trainer stamp`` for files
exported before: it puts ``quadnet.runtime.core.contract.metadata`` into ``metadata_props`` (other keys, e.g.
the quantizer's, kept) and a doc string, lowers the IR version to one the declared minimum onnxruntime loads
(``quadnet.runtime.edge.inference.MAX_IR``; ``onnx.helper.make_model`` stamps the newest IR whatever the
opset), declares a prefix graph's outputs with their real shapes (torch's exporter reuses the batch symbol for
their time axis), and checks on real windows that every output is bit for bit what it was.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from quadnet.runtime.core.contract import PREFIX, doc_string, file_of, metadata
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.manifest import FileRef, ModelEntry, read_manifest, sha256_hex, write_manifest
from quadnet.runtime.core.windows import WindowSpec, epoch_windows, model_rows, to_model_input
from quadnet.runtime.edge.inference import MAX_IR, ORT_MINIMUM, onnx_session
from quadnet.trainer.splits import FLIGHTS_DIR, flight_file


def stamp_contract(model, entry: ModelEntry, role: str):
    """``model`` (an onnx ModelProto, changed in place and returned) with ``entry``'s contract for its file
    in ``role``, at an IR version onnxruntime >= ``ORT_MINIMUM`` loads; checked."""
    import onnx
    from onnx import helper

    if model.ir_version > MAX_IR:
        need = helper.find_min_ir_version_for(list(model.opset_import), ignore_unknown=True)
        if need > MAX_IR:
            raise QuadnetError(
                f"{file_of(entry, role)}: its opsets need ONNX IR {need}, onnxruntime {ORT_MINIMUM} loads "
                f"at most IR {MAX_IR}; export at a lower opset"
            )
        model.ir_version = need
    kept = {p.key: p.value for p in model.metadata_props if not p.key.startswith(PREFIX)}
    helper.set_model_props(model, {**kept, **metadata(entry, role)})
    model.doc_string = doc_string(entry, role)
    onnx.checker.check_model(model, full_check=True)
    return model


def declare_state_shapes(prefix, close) -> None:
    """The prefix graph's outputs declared as the close graph's state inputs are: [N, channels, columns]."""
    inputs = {i.name: i for i in close.graph.input}
    for out in prefix.graph.output:
        if out.name not in inputs:
            raise QuadnetError(f"prefix output {out.name!r} is not an input of its close graph")
        dims = out.type.tensor_type.shape.dim
        want = inputs[out.name].type.tensor_type.shape.dim
        if len(dims) != len(want):
            raise QuadnetError(
                f"prefix output {out.name!r} has rank {len(dims)}, the close input {len(want)}"
            )
        for got, ref in list(zip(dims, want, strict=True))[1:]:  # axis 0 stays the batch symbol N
            got.Clear()
            got.dim_value = ref.dim_value


def _outputs(files: dict[str, bytes], x: np.ndarray, entry: ModelEntry) -> list[np.ndarray]:
    """Every output of the entry's graphs on windows ``x``: the whole model, the prefix, the close (fed
    by the prefix's states)."""
    out = onnx_session(files["model"], 2).run(None, {entry.input_name: x})
    pair = entry.streaming
    if pair is not None:
        states = onnx_session(files["prefix"], 2).run(
            None, {pair.prefix_input: np.ascontiguousarray(x[..., :-1])}
        )
        close = onnx_session(files["close"], 2)
        names = [i.name for i in close.get_inputs()][1:]
        feed = {pair.close_input: np.ascontiguousarray(x[..., -1:]), **dict(zip(names, states, strict=True))}
        out += [*states, *close.run(None, feed)]
    return out


def stamp_entry(models_dir: Path, entry: ModelEntry, x: np.ndarray) -> ModelEntry:
    """Stamp ``entry``'s files in ``models_dir`` in place (outputs on windows ``x`` checked bit for bit
    before and after); returns the entry with the files' new sha256."""
    import onnx

    root = Path(models_dir)
    roles = ["model", *(["prefix", "close"] if entry.streaming is not None else [])]
    before = {role: (root / file_of(entry, role)).read_bytes() for role in roles}
    protos = {role: onnx.load_from_string(data) for role, data in before.items()}
    if entry.streaming is not None:
        declare_state_shapes(protos["prefix"], protos["close"])
    after = {role: stamp_contract(protos[role], entry, role).SerializeToString() for role in roles}
    old, new = _outputs(before, x, entry), _outputs(after, x, entry)
    if len(old) != len(new) or not all(np.array_equal(a, b) for a, b in zip(old, new, strict=True)):
        raise QuadnetError(f"{entry.name}: stamping changed the outputs on real windows; nothing written")
    for role, data in after.items():
        if data != before[role]:
            (root / file_of(entry, role)).write_bytes(data)
    ref = {role: FileRef(file_of(entry, role), sha256_hex(data)) for role, data in after.items()}
    pair = entry.streaming
    if pair is not None:
        pair = replace(pair, prefix=ref["prefix"], close=ref["close"])
    return replace(entry, model=ref["model"], streaming=pair)


def flight_rows(flight, spec: WindowSpec) -> list[np.ndarray]:
    """Every epoch's windows of ``flight`` as model rows: each IMU's, and their RDA mean."""
    rows: list[np.ndarray] = []
    for w in epoch_windows(flight, spec=spec).windows:
        ws = [w[i] for i in sorted(w)]
        rows += ws + (model_rows(ws, "rda") if len(ws) > 1 else [])
    return rows


def check_windows(flights_dir: Path, entry: ModelEntry) -> np.ndarray:
    """The entry's test flight as model input (``flight_rows``): what the outputs are checked on."""
    from quadnet.runtime.flightlog import read_flight

    folder, test = entry.split.get("folder", entry.trajectory), entry.split.get("test")
    if isinstance(test, dict) and test:  # a model of several folders (displacement): the first one's
        folder, test = next(iter(test.items()))
    if test is None:
        raise QuadnetError(f"{entry.name}: the manifest names no test flight to check the outputs on")
    path = flight_file(flights_dir, str(folder), int(test))
    if not path.is_file():
        raise QuadnetError(f"{path} is missing: pass --flights DIR (the outputs are checked on that flight)")
    return to_model_input(flight_rows(read_flight(path), entry.spec))


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "stamp",
        help="write the manifest's contract into every ONNX file of a models directory, in place",
        description="Stamp every ONNX file listed in MODELS/manifest.json with its entry's contract "
        "(metadata_props quadnet.*, a doc string), at an ONNX IR version the declared minimum onnxruntime "
        f"({ORT_MINIMUM}) loads, prefix graphs with their real output shapes, and update the sha256s in "
        "the manifest (nothing else of it). Each model's outputs on its test flight's real windows are "
        "checked bit for bit before and after; nothing is written if one differs. For models exported "
        "by an older trainer: `trainer export` stamps new files itself.",
    )
    p.add_argument("--models", type=Path, default=Path("models"), help="models directory (default models/)")
    p.add_argument(
        "--flights",
        type=Path,
        default=FLIGHTS_DIR,
        help="flight logs; each model's test flight checks the outputs (default data/flights/)",
    )
    p.add_argument(
        "--commit",
        default=None,
        help="record this commit as the one the models were trained at (default: what the manifest says)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    entries = read_manifest(args.models)
    stamped = []
    for entry in entries:
        if args.commit is not None:
            entry = replace(entry, commit=args.commit)
        x = check_windows(args.flights, entry)
        stamped.append(stamp_entry(args.models, entry, x))
        files = ", ".join(ref.file for ref in stamped[-1].files)
        print(f"{entry.name:28s} {files}: outputs on {len(x)} real windows bit-identical")
    path = write_manifest(args.models, stamped)
    print(f"wrote {path}")
    return 0
