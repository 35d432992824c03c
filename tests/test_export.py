"""ONNX export of a real (tiny) trained run: checker, onnxruntime vs torch, manifest, int8, streaming pair,
offline epochs."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from _contract_support import check_files_describe_themselves
from onnx import numpy_helper

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.manifest import RTOL, ModelEntry, read_manifest, write_manifest
from quadnet.runtime.core.windows import WindowSpec
from quadnet.runtime.flightlog import read_flight
from quadnet.trainer.evaluate import evaluate_flight, onnx_session, predict_epochs
from quadnet.trainer.experiments import train_experiment
from quadnet.trainer.export import calibration_windows, export_run
from quadnet.trainer.model import QuadNet, get_config
from quadnet.trainer.recipe import recipe
from quadnet.trainer.runs import load_run, source_commit
from quadnet.trainer.splits import EXPERIMENTS, Split
from quadnet.trainer.streaming import HEAD_INPUT, LAST_INPUT, split, state_names, tail_plan

ROOT = Path(__file__).resolve().parents[1]
FLIGHTS = ROOT / "data" / "flights"
TEST_LOG = FLIGHTS / "horizontal" / "path_04.mcap"
MANIFEST_KEYS = {
    "name", "file", "task", "trajectory", "precision", "sample_rate_hz", "window", "channels", "units",
    "input", "output", "split", "metrics", "sha256", "command", "config", "commit",
}  # fmt: skip


@pytest.fixture(scope="module")
def export_result(tmp_path_factory):
    """A tiny two-member run exported with its int8 copy: (root, run folder, the entries export returned)."""
    root = tmp_path_factory.mktemp("export")
    run_dir = train_experiment(
        EXPERIMENTS["D3"], "distance", recipe("tiny", members=2), FLIGHTS, root / "runs",
        split=Split(train=(1, 2, 3), validation=(5,), test=4), progress=False,
    )  # fmt: skip
    entries = export_run(run_dir, root / "models", FLIGHTS, int8=True, command="pytest")
    write_manifest(root / "models", entries)
    return root, run_dir, entries


@pytest.fixture(scope="module")
def exported(export_result):
    root, run_dir, entries = export_result
    return root, run_dir, [e.to_json() for e in entries]


def test_what_export_writes_is_exactly_what_the_runtime_reads(export_result):
    """One type both ways: the entries export made, written and read back by the runtime, are equal; the
    shipped manifest reads and writes back byte for byte."""
    root, run_dir, entries = export_result
    read = read_manifest(root / "models")
    assert read == entries and [e.to_json() for e in read] == [e.to_json() for e in entries]
    assert all(e.model.data is not None for e in read)  # the runtime builds its sessions from checked bytes
    assert read[0].spec == load_run(run_dir).summary.window  # the run's window spec, not a default
    shipped = ROOT / "models" / "manifest.json"
    if not shipped.is_file():
        pytest.skip("models/manifest.json is missing: run `trainer export` first")
    text = shipped.read_text()
    items = json.loads(text)["models"]
    again = [ModelEntry.from_json(item, f"entry {i}").to_json() for i, item in enumerate(items)]
    assert json.dumps({"models": again}, indent=2) + "\n" == text
    assert [e.to_json() for e in read_manifest(shipped.parent)] == items


def test_every_exported_file_says_what_it_is_at_an_ir_version_onnxruntime_1_20_loads(export_result):
    """The files export writes are stamped like the shipped ones (and the manifest names the commit the
    run was trained at)."""
    root, run_dir, entries = export_result
    assert check_files_describe_themselves(root / "models", entries) == 4  # model, prefix, close, int8
    assert {e.commit for e in entries} == {load_run(run_dir).summary.commit} and source_commit()
    assert entries[0].commit.split("+")[0] == source_commit().split("+")[0]


def test_onnx_file_passes_the_checker_with_the_contract_io(exported):
    root, _, entries = exported
    model = onnx.load(str(root / "models" / entries[0]["file"]))
    onnx.checker.check_model(model, full_check=True)
    (inp,), (out,) = model.graph.input, model.graph.output
    assert inp.name == "imu" and out.name == "delta"
    dims = [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim]
    assert dims == ["N", 6, 120]
    assert [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim] == ["N"]
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT


def test_normalization_is_in_the_graph(exported):
    root, run_dir, entries = exported
    ensemble = load_run(run_dir).model
    assert len(ensemble.members) == 2
    graph = onnx.load(str(root / "models" / entries[0]["file"])).graph
    consts = [numpy_helper.to_array(t) for t in graph.initializer]
    for member in ensemble.members:
        mean = member.input_mean.numpy()
        assert any(c.size == mean.size and np.allclose(c.ravel(), mean) for c in consts)
        assert abs(mean[2]) > 5  # acc_z carries gravity: the graph's input really is raw SI
    # Every member normalizes the raw input first.
    subs = [n for n in graph.node if n.op_type == "Sub" and "imu" in n.input]
    assert len(subs) == 2


def test_onnxruntime_matches_torch_on_real_windows(exported):
    root, run_dir, entries = exported
    run = load_run(run_dir)
    x = calibration_windows(run.summary, FLIGHTS, 200)
    sess = onnx_session(root / "models" / entries[0]["file"])
    for n in (1, 7, len(x)):  # dynamic batch
        got = sess.run(None, {"imu": x[:n]})[0]
        with torch.no_grad():
            ref = run.model(torch.from_numpy(x[:n])).numpy()
        assert got.shape == (n,)
        np.testing.assert_allclose(got, ref, rtol=RTOL, atol=1e-5)
    assert entries[0]["metrics"]["onnx_vs_torch_max_rel"] <= RTOL


def test_manifest_schema_and_sha256(exported):
    root, _, _ = exported
    manifest = json.loads((root / "models" / "manifest.json").read_text())
    names = {e["name"]: e for e in manifest["models"]}
    assert set(names) == {"horizontal-distance", "horizontal-distance-int8"}
    for e in manifest["models"]:
        assert set(e) == MANIFEST_KEYS | ({"streaming"} if e["precision"] == "float32" else set())
        files = [e] + ([e["streaming"]["prefix"], e["streaming"]["close"]] if "streaming" in e else [])
        for f in files:
            path = root / "models" / f["file"]
            assert hashlib.sha256(path.read_bytes()).hexdigest() == f["sha256"]
            assert path.stat().st_size < 5 * 1024 * 1024
        assert e["input"] == {"name": "imu", "shape": ["N", 6, 120], "dtype": "float32"}
        assert e["output"] == {"name": "delta", "shape": ["N"], "dtype": "float32", "units": "m"}
        assert e["channels"] == ["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"]
        assert e["sample_rate_hz"] == 120.0 and e["window"] == 120
        validation = [p for fold in e["split"]["validation"] for p in fold]
        assert e["split"]["test"] == 4 and 4 not in e["split"]["train"] + validation
        assert sorted(validation) == [1, 2, 3, 5] and e["split"]["members"] == 2
    assert names["horizontal-distance-int8"]["precision"] == "int8"
    assert names["horizontal-distance"]["precision"] == "float32"


def test_int8_copy_is_quantized_and_close_to_float(exported):
    root, run_dir, entries = exported
    q = onnx.load(str(root / "models" / entries[1]["file"]))
    ops = {n.op_type for n in q.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    # Every member's first convolution eats the float normalized input (quantizing that tensor costs
    # metres on real models), the inner layers are quantized.
    producer = {o: n.op_type for n in q.graph.node for o in n.output}
    convs = [n for n in q.graph.node if n.op_type == "Conv"]
    first = [n for n in convs if producer.get(n.input[0]) == "Div"]
    assert len(first) == 2
    assert sum(producer.get(n.input[0]) == "DequantizeLinear" for n in convs) == len(convs) - 2
    x = calibration_windows(load_run(run_dir).summary, FLIGHTS, 200)
    f32 = onnx_session(root / "models" / entries[0]["file"]).run(None, {"imu": x})[0]
    i8 = onnx_session(root / "models" / entries[1]["file"]).run(None, {"imu": x})[0]
    assert np.sqrt(np.mean((i8 - f32) ** 2)) < 0.05 * max(float(np.std(f32)), 0.1)


def test_predict_epochs_onnx_equals_torch_and_covers_the_flight(exported):
    root, run_dir, entries = exported
    log = read_flight(TEST_LOG)
    model = load_run(run_dir).model
    sess = onnx_session(root / "models" / entries[0]["file"])
    for mode in ("rda", "ara"):
        t_onnx, p_onnx = predict_epochs(log, sess, mode, [1, 2, 3, 4])
        t_torch, p_torch = predict_epochs(log, model, mode, [1, 2, 3, 4])
        np.testing.assert_array_equal(t_onnx, t_torch)
        np.testing.assert_allclose(p_onnx, p_torch, atol=1e-4)
        assert len(t_onnx) == 40 and t_onnx[0] == 0.0 and np.allclose(np.diff(t_onnx), 1.0)
    # One IMU: RDA and ARA are the same thing.
    _, rda1 = predict_epochs(log, sess, "rda", [2])
    _, ara1 = predict_epochs(log, sess, "ara", [2])
    np.testing.assert_allclose(rda1, ara1, atol=1e-6)
    table = evaluate_flight(log, sess, "distance")["table"]
    assert table["rda"][2]["combinations"] == 6 and table["ara"][4]["combinations"] == 1


@pytest.mark.parametrize("config", ["tiny", "edge"])
def test_the_last_column_reaches_only_the_planned_columns(config):
    """The split's premise: changing a window's last column changes no conv output before each layer's
    ``out_affected_from`` (so the prefix states never depend on it)."""
    model = QuadNet(get_config(config)).eval()
    convs = [m for m in model.features if isinstance(m, torch.nn.Conv1d)]
    x = torch.randn(3, 6, 120)
    y = x.clone()
    y[:, :, -1] += 5.0
    with torch.no_grad():
        for conv, tail in zip(convs, tail_plan(model.config), strict=True):
            x, y = torch.relu(conv(x)), torch.relu(conv(y))
            changed = (x - y).abs().amax(dim=(0, 1)) > 0
            assert not changed[: tail.out_affected_from].any()
            assert changed[tail.out_affected_from :].any()


def test_streaming_pair_equals_the_whole_model_on_real_windows(exported):
    root, run_dir, entries = exported
    run = load_run(run_dir)
    x = calibration_windows(run.summary, FLIGHTS, 100)
    streaming = entries[0]["streaming"]
    assert streaming["states"] == len(tail_plan(run.model.config)) + 1
    prefix = onnx_session(root / "models" / streaming["prefix"]["file"])
    close = onnx_session(root / "models" / streaming["close"]["file"])
    assert [i.name for i in close.get_inputs()] == [LAST_INPUT, *state_names(streaming["states"])]
    states = prefix.run(None, {HEAD_INPUT: np.ascontiguousarray(x[:, :, :-1])})
    last = np.ascontiguousarray(x[:, :, -1:])
    got = close.run(None, {LAST_INPUT: last, **dict(zip(state_names(len(states)), states, strict=True))})[0]
    whole = onnx_session(root / "models" / entries[0]["file"]).run(None, {"imu": x})[0]
    np.testing.assert_allclose(got, whole, rtol=RTOL, atol=1e-5)
    # The torch modules behind the graphs: the same, and the states ignore the last column.
    prefix_t, close_t, _ = split(run.model)
    with torch.no_grad():
        xt = torch.from_numpy(x)
        s1 = prefix_t(xt[:, :, :-1])
        ref = run.model(xt).numpy()
        np.testing.assert_allclose(close_t(xt[:, :, -1:], *s1).numpy(), ref, rtol=RTOL, atol=1e-5)
    assert streaming["onnx_vs_torch_max_rel"] <= RTOL


def test_the_runs_window_spec_is_the_one_the_manifest_carries(tmp_path):
    """A run trained on a 100 Hz grid is listed at 100 Hz (not at a default); a spec the manifest cannot
    carry (another max gap) is refused before anything is written."""
    r = recipe("tiny", epochs=1)
    r = replace(r, samples=replace(r.samples, spec=WindowSpec(sample_rate_hz=100.0, window_samples=120)))
    run_dir = train_experiment(
        EXPERIMENTS["D3"],
        "distance",
        r,
        FLIGHTS,
        tmp_path / "runs",
        split=Split((1, 2), (3,), 4),
        progress=False,
    )
    write_manifest(tmp_path / "models", export_run(run_dir, tmp_path / "models", FLIGHTS, False, "pytest"))
    (entry,) = read_manifest(tmp_path / "models")
    assert entry.sample_rate_hz == 100.0 and entry.spec == load_run(run_dir).summary.window == r.samples.spec
    other = tmp_path / "runs" / "other-gap"
    shutil.copytree(run_dir, other)
    summary = json.loads((other / "summary.json").read_text())
    summary["window"]["max_gap_s"] = 0.5
    (other / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(QuadnetError, match="max gap the manifest cannot carry"):
        export_run(other, tmp_path / "other-models", FLIGHTS, False, "pytest")
    assert not (tmp_path / "other-models").exists()
