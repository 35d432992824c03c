"""The shipped ONNX files load on the declared minimum onnxruntime and say what they are; the runtime holds
them to the manifest (one line when a file says otherwise, or when onnxruntime is too old for it); and
`trainer stamp` writes exactly the shipped files from copies made the way the old exporter made them."""

from __future__ import annotations

import contextlib
import hashlib
import io
import re
import shutil
import tomllib
from pathlib import Path

import pytest
from _contract_support import check_files_describe_themselves
from _runtime_support import ROOT, manifest, need_flight, need_models

from quadnet.runtime.core.contract import PREFIX
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.manifest import read_manifest
from quadnet.runtime.edge.inference import MAX_IR, ORT_MAX_IR, ORT_MINIMUM, load_models

onnx = pytest.importorskip("onnx")


def declared_onnxruntime_minimum() -> str:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (spec,) = [d.replace(" ", "") for d in deps if re.match(r"onnxruntime\b", d)]
    found = re.fullmatch(r"onnxruntime>=(\d+)\.(\d+)(\.\d+)?", spec)
    assert found, f"pyproject declares {spec!r}, not onnxruntime>=X.Y"
    return f"{found[1]}.{found[2]}"


def test_the_declared_minimum_onnxruntime_loads_every_shipped_file() -> None:
    """pyproject's onnxruntime>= is the runtime's ORT_MINIMUM, and no shipped file has a newer IR version
    than that release loads (measured per release: ORT_MAX_IR)."""
    minimum = declared_onnxruntime_minimum()
    assert minimum == ORT_MINIMUM and ORT_MAX_IR[minimum] == MAX_IR
    files = sorted(need_models().glob("*.onnx"))
    assert len(files) >= 6
    too_new = {p.name: v for p in files if (v := onnx.load(str(p)).ir_version) > MAX_IR}
    assert not too_new, f"IR versions onnxruntime {minimum} refuses (it loads <= {MAX_IR}): {too_new}"


def test_every_shipped_file_says_what_it_is() -> None:
    models = need_models()
    assert check_files_describe_themselves(models, read_manifest(models)) == len(list(models.glob("*.onnx")))


@pytest.fixture
def models_copy(tmp_path: Path) -> Path:
    dst = tmp_path / "models"
    shutil.copytree(need_models(), dst)
    return dst


def rewrite(models_dir: Path, name: str, change) -> None:
    """``change`` applied to the ModelProto of ``models_dir/name``, and the manifest's sha256 updated."""
    path = models_dir / name
    model = onnx.load(str(path))
    change(model)
    data = model.SerializeToString()
    path.write_bytes(data)
    text = (models_dir / "manifest.json").read_text()
    old = hashlib.sha256((ROOT / "models" / name).read_bytes()).hexdigest()
    (models_dir / "manifest.json").write_text(text.replace(old, hashlib.sha256(data).hexdigest()))


def set_prop(key: str, value: str | None):
    def change(model) -> None:
        props = {p.key: p.value for p in model.metadata_props}
        if value is None:
            props = {k: v for k, v in props.items() if not k.startswith(PREFIX)}
        else:
            props[key] = value
        onnx.helper.set_model_props(model, props)

    return change


def one_error(models_dir: Path) -> str:
    with pytest.raises(QuadnetError) as exc:
        load_models(models_dir, "horizontal", model="distance")
    message = str(exc.value)
    assert "\n" not in message
    return message


def test_a_file_that_says_it_is_another_model_or_says_nothing_is_refused(models_copy: Path) -> None:
    rewrite(models_copy, "horizontal_distance_close.onnx", set_prop(PREFIX + "window_samples", "100"))
    assert one_error(models_copy).startswith(
        "horizontal_distance_close.onnx: its metadata says quadnet.window_samples='100', manifest.json says "
        "'120'"
    )
    rewrite(models_copy, "horizontal_distance.onnx", set_prop("", None))
    message = one_error(models_copy)
    assert message.startswith("horizontal_distance.onnx: carries no quadnet.* contract") and (
        "trainer stamp" in message
    )


def test_a_file_newer_than_onnxruntime_loads_names_onnxruntime_not_the_export(models_copy: Path) -> None:
    import onnxruntime

    def newer(model) -> None:
        model.ir_version = 99

    rewrite(models_copy, "horizontal_distance_close.onnx", newer)
    message = one_error(models_copy)
    assert message.startswith(
        f"horizontal_distance_close.onnx: ONNX IR version 99 is newer than this onnxruntime "
        f"{onnxruntime.__version__} loads (at most IR "
    ), message
    assert "upgrade onnxruntime" in message and "trainer export" not in message


def unstamped(model, name: str) -> None:
    """As the exporter before contracts wrote it: no quadnet.* metadata, no doc string, the close graphs at
    onnx's newest IR, the prefix graphs' state outputs with the batch symbol on their time axis."""
    set_prop("", None)(model)
    model.doc_string = ""
    if name.endswith("_close.onnx"):
        model.ir_version = 14
    if name.endswith("_prefix.onnx"):
        for out in model.graph.output[:-1]:
            out.type.tensor_type.shape.dim[2].dim_param = "N"


def test_trainer_stamp_writes_the_shipped_files_from_unstamped_copies(models_copy: Path) -> None:
    """`trainer stamp` on copies without their contract (and with the old IR and prefix shapes) writes the
    shipped files byte for byte and the shipped manifest, its outputs checked on real windows."""
    from quadnet.trainer.cli import main

    flights = ROOT / "data" / "flights"
    need_flight(flights / "horizontal" / "path_04.mcap")
    shipped = manifest(need_models())
    # The scalar models and the displacement model were trained at different commits: each entry's
    # is what the manifest says (stamp's default); --commit then records one for all.
    commits = {e["name"]: e.get("commit") for e in shipped["models"]}
    assert None not in commits.values(), commits
    for path in sorted(models_copy.glob("*.onnx")):
        rewrite(models_copy, path.name, lambda m, n=path.name: unstamped(m, n))
    assert all((models_copy / p.name).read_bytes() != p.read_bytes() for p in need_models().glob("*.onnx"))
    args = ["stamp", "--models", str(models_copy), "--flights", str(flights)]
    with contextlib.redirect_stdout(io.StringIO()) as out:
        assert main(args) == 0
    for path in sorted(need_models().glob("*.onnx")):
        assert (models_copy / path.name).read_bytes() == path.read_bytes(), path.name
    assert (models_copy / "manifest.json").read_text() == (need_models() / "manifest.json").read_text()
    printed = out.getvalue().splitlines()
    assert len(printed) == len(shipped["models"]) + 1 and all(
        "bit-identical" in line for line in printed[:-1]
    )
    one = sorted(c for c in commits.values() if c)[0]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main([*args, "--commit", one]) == 0
    assert {e["commit"] for e in manifest(models_copy)["models"]} == {one}
