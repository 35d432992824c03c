"""The check that a models directory's ONNX files describe themselves (shipped and freshly exported)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from quadnet.runtime.core.contract import PREFIX, ROLES, file_of, metadata
from quadnet.runtime.core.manifest import ModelEntry
from quadnet.runtime.edge.inference import MAX_IR, onnx_session


def roles(entry: ModelEntry) -> tuple[str, ...]:
    return ROLES if entry.streaming is not None else ("model",)


def check_files_describe_themselves(models_dir: Path, entries: list[ModelEntry]) -> int:
    """Every file: IR <= what the declared minimum onnxruntime loads, its entry's contract in its metadata
    (as onnx writes it and as onnxruntime reads it back), a doc string naming it, and a prefix graph's
    declared output shapes those it outputs. Returns the number of files checked."""
    import onnx

    checked = 0
    for entry in entries:
        for role in roles(entry):
            path = Path(models_dir) / file_of(entry, role)
            model = onnx.load(str(path))
            assert model.ir_version <= MAX_IR, (path.name, model.ir_version)
            props = {p.key: p.value for p in model.metadata_props}
            want = metadata(entry, role)
            assert {k: v for k, v in props.items() if k.startswith(PREFIX)} == want, path.name
            assert entry.name in model.doc_string and entry.command in model.doc_string, path.name
            session = onnx_session(path)
            assert session.get_modelmeta().custom_metadata_map == props, path.name
            if role == "prefix":
                declared = [
                    [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim]
                    for o in model.graph.output
                ]
                x = np.zeros((3, len(entry.channels), entry.window_samples - 1), np.float32)
                got = [["N", *s.shape[1:]] for s in session.run(None, {session.get_inputs()[0].name: x})]
                assert declared == got, (path.name, declared, got)
            checked += 1
    return checked
