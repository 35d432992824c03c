"""quadnet.runtime.edge.inference: the manifest and the ONNX files are validated before anything runs (on the
scalar path's entries, ``model="distance"``; the displacement entry's own checks are in
test_displacement.py)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from _runtime_support import manifest, need_models

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.manifest import ModelEntry, read_manifest
from quadnet.runtime.edge.inference import load_models


@pytest.fixture
def models_copy(tmp_path: Path) -> Path:
    src = need_models()
    dst = tmp_path / "models"
    shutil.copytree(src, dst)
    return dst


def write_manifest(models_dir: Path, data: dict) -> None:
    (models_dir / "manifest.json").write_text(json.dumps(data, indent=1))


def test_the_shipped_models_load_with_the_manifests_window() -> None:
    models_dir = need_models()
    entries = read_manifest(models_dir)
    for trajectory in ("horizontal", "vertical"):
        ms = load_models(models_dir, trajectory, model="distance")
        first = next(e for e in entries if e.trajectory == trajectory and e.task == "distance")
        assert (
            ms.spec.sample_rate_hz == first.sample_rate_hz and ms.spec.window_samples == first.window_samples
        )
        x = np.zeros((3, 6, ms.spec.window_samples), np.float32)
        assert ms.models["distance"](x).shape == (3,)
    assert load_models(models_dir, "vertical", model="distance").has_height


def test_int8_picks_the_int8_entries() -> None:
    models_dir = need_models()
    precisions = {e.precision for e in read_manifest(models_dir)}
    if "int8" not in precisions:
        with pytest.raises(QuadnetError, match="int8"):
            load_models(models_dir, "horizontal", "int8", model="distance")
        return
    ms = load_models(models_dir, "horizontal", "int8", model="distance")
    int8_names = {e.name for e in read_manifest(models_dir) if e.precision == "int8"}
    assert set(ms.names) <= int8_names


def one_line(exc: pytest.ExceptionInfo) -> str:
    message = str(exc.value)
    assert "\n" not in message
    return message


def test_missing_directory_and_manifest(tmp_path: Path) -> None:
    with pytest.raises(QuadnetError) as exc:
        load_models(tmp_path / "nowhere", "horizontal", model="distance")
    assert "does not exist" in one_line(exc)
    with pytest.raises(QuadnetError) as exc:
        load_models(tmp_path, "horizontal", model="distance")
    assert "manifest.json not found" in one_line(exc)


def test_sha256_mismatch(models_copy: Path) -> None:
    target = models_copy / manifest(models_copy)["models"][0]["file"]
    target.write_bytes(target.read_bytes() + b"\0")
    with pytest.raises(QuadnetError) as exc:
        load_models(models_copy, "horizontal", model="distance")
    assert "sha256" in one_line(exc) and target.name in one_line(exc)


def test_missing_and_unlisted_files(models_copy: Path) -> None:
    data = manifest(models_copy)
    first = models_copy / data["models"][0]["file"]
    shutil.copy(first, models_copy / "stray.onnx")
    with pytest.raises(QuadnetError) as exc:
        load_models(models_copy, "horizontal", model="distance")
    assert "stray.onnx not listed" in one_line(exc)
    (models_copy / "stray.onnx").unlink()
    first.unlink()
    with pytest.raises(QuadnetError) as exc:
        load_models(models_copy, "horizontal", model="distance")
    assert "is missing" in one_line(exc)


def test_streaming_pair_is_checked_like_the_model(models_copy: Path) -> None:
    data = manifest(models_copy)
    entry = next(e for e in data["models"] if "streaming" in e and e["trajectory"] == "horizontal")
    assert load_models(models_copy, "horizontal", model="distance").streaming
    assert not load_models(models_copy, "horizontal", streaming=False, model="distance").streaming
    close = models_copy / entry["streaming"]["close"]["file"]
    original = close.read_bytes()
    close.write_bytes(original + b"\0")
    with pytest.raises(QuadnetError) as exc:
        load_models(models_copy, "horizontal", model="distance")
    assert "sha256" in one_line(exc) and close.name in one_line(exc)
    close.write_bytes(original)
    # A manifest whose state count disagrees with the graphs is refused before anything runs.
    entry["streaming"]["states"] += 1
    write_manifest(models_copy, data)
    with pytest.raises(QuadnetError) as exc:
        load_models(models_copy, "horizontal", model="distance")
    assert "prefix graph" in one_line(exc)
    entry["streaming"]["states"] -= 1
    # Another model's pair (the same shapes, other weights) is refused on what it says about itself ...
    vertical = {e["task"]: e for e in data["models"] if e["trajectory"] == "vertical" and "streaming" in e}
    d, h = vertical["distance"], vertical["height"]
    d["streaming"], h["streaming"] = h["streaming"], d["streaming"]  # swapped: every file still listed
    write_manifest(models_copy, data)
    with pytest.raises(QuadnetError) as exc:
        load_models(models_copy, "vertical", model="distance")
    assert "quadnet.manifest_name='vertical-height'" in one_line(exc) and "'vertical-distance'" in one_line(
        exc
    )
    # ... and, stamped to lie about that, on what it computes.
    restamp_as(models_copy, data, d)
    with pytest.raises(QuadnetError) as exc:
        load_models(models_copy, "vertical", model="distance")
    assert "does not give the model's outputs" in one_line(exc)
    d["streaming"], h["streaming"] = h["streaming"], d["streaming"]
    for e in (d, h):
        restamp_as(models_copy, data, e)
    del entry["streaming"]
    write_manifest(models_copy, data)
    with pytest.raises(QuadnetError) as exc:
        load_models(models_copy, "horizontal", model="distance")
    assert "not listed" in one_line(exc) and close.name in one_line(exc)


def restamp_as(models_dir: Path, data: dict, item: dict) -> None:
    """The manifest entry ``item``'s streaming files stamped with its contract (whatever they hold), and
    the manifest's sha256s updated."""
    pytest.importorskip("onnx")
    import onnx

    from quadnet.trainer.contract import stamp_contract

    entry = ModelEntry.from_json(item, "test entry 0")
    for role in ("prefix", "close"):
        ref = item["streaming"][role]
        path = models_dir / ref["file"]
        stamped = stamp_contract(onnx.load(str(path)), entry, role).SerializeToString()
        path.write_bytes(stamped)
        ref["sha256"] = hashlib.sha256(stamped).hexdigest()
    write_manifest(models_dir, data)


def wrong_window_onnx(path: Path, window: int) -> None:
    """A real ONNX graph whose input is [N, 6, window]: mean over the window."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    inp = helper.make_tensor_value_info("imu", TensorProto.FLOAT, ["N", 6, window])
    out = helper.make_tensor_value_info("delta", TensorProto.FLOAT, ["N"])
    axes = numpy_helper.from_array(np.array([1, 2], np.int64), "axes")
    node = helper.make_node("ReduceMean", ["imu", "axes"], ["delta"], keepdims=0)
    model = helper.make_model(
        helper.make_graph([node], "w", [inp], [out], [axes]), opset_imports=[helper.make_opsetid("", 18)]
    )
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def test_a_graph_whose_shape_disagrees_with_the_manifest(models_copy: Path) -> None:
    data = manifest(models_copy)
    entry = next(
        e
        for e in data["models"]
        if e["trajectory"] == "horizontal" and e["task"] == "distance" and e["precision"] == "float32"
    )
    path = models_copy / entry["file"]
    wrong_window_onnx(path, entry["window"] - 20)
    entry["sha256"] = hashlib.sha256(
        path.read_bytes()
    ).hexdigest()  # the manifest is consistent, the graph is not
    write_manifest(models_copy, data)
    with pytest.raises(QuadnetError) as exc:
        load_models(models_copy, "horizontal", model="distance")
    assert "graph input shape" in one_line(exc)


def test_manifest_shape_or_channels_that_the_runtime_cannot_feed(models_copy: Path) -> None:
    data = manifest(models_copy)
    data["models"][0]["input"]["shape"] = ["N", 6, 100]
    write_manifest(models_copy, data)
    with pytest.raises(QuadnetError, match=r"input shape"):
        load_models(models_copy, "horizontal", model="distance")
    data = manifest(models_copy)
    data["models"][0]["input"]["shape"] = ["N", 6, data["models"][0]["window"]]
    data["models"][0]["channels"] = list(reversed(data["models"][0]["channels"]))
    write_manifest(models_copy, data)
    with pytest.raises(QuadnetError, match="channels"):
        load_models(models_copy, "horizontal", model="distance")
