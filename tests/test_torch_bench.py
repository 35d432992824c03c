"""quadnet.trainer.torch_bench builds the torch side of `runtime bench` from quadnet.trainer.model and the
ONNX file's initializers by name: the weights come back bit for bit from a fresh export, and the shipped
models give onnxruntime's outputs on real windows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from _runtime_support import HORIZONTAL_04, need_flight, need_models

from quadnet.runtime.bench.inference_timing import flight_windows
from quadnet.runtime.bench.plan import TEST_FLIGHTS
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.manifest import (
    RTOL,
    FileRef,
    ModelEntry,
    max_relative_error,
    read_manifest,
    sha256_hex,
)
from quadnet.runtime.edge.inference import OnnxModel
from quadnet.runtime.flightlog import read_flight
from quadnet.trainer.export import export_onnx
from quadnet.trainer.model import QuadNet, QuadNetEnsemble, get_config
from quadnet.trainer.torch_bench import torch_model

ROOT = Path(__file__).resolve().parents[1]


def exported_entry(model: torch.nn.Module, path: Path, config: str, members: int) -> ModelEntry:
    export_onnx(model, path)
    data = path.read_bytes()
    return ModelEntry(
        name="horizontal-distance",
        model=FileRef(path.name, sha256_hex(data), data),
        task="distance",
        trajectory="horizontal",
        precision="float32",
        sample_rate_hz=120.0,
        window_samples=model.config.window_samples,
        split={"members": members},
        config=config,
    )


def randomized(model: torch.nn.Module) -> torch.nn.Module:
    """Every parameter and normalization buffer random (none left at its default)."""
    gen = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for name, value in model.state_dict().items():
            noise = torch.rand(value.shape, generator=gen)
            value.copy_(noise + 0.5 if name.endswith("_std") else noise - 0.5)
    return model.eval()


@pytest.mark.parametrize("members", [1, 3])
def test_the_torch_model_gets_every_weight_of_a_fresh_export_by_name(tmp_path: Path, members: int) -> None:
    config = get_config("tiny")
    original = randomized(QuadNet(config) if members == 1 else QuadNetEnsemble(config, members))
    entry = exported_entry(original, tmp_path / "m.onnx", "tiny", members)
    rebuilt = torch_model(entry)
    assert type(rebuilt) is type(original)
    want, got = original.state_dict(), rebuilt.state_dict()
    assert list(got) == list(want)
    for key in want:
        assert torch.equal(got[key], want[key]), key


def test_a_file_that_does_not_fit_the_entrys_config_or_members_is_refused(tmp_path: Path) -> None:
    entry = exported_entry(randomized(QuadNet(get_config("tiny"))), tmp_path / "m.onnx", "edge", 1)
    with pytest.raises(QuadnetError, match="does not fit config 'edge'"):
        torch_model(entry)
    two = exported_entry(randomized(QuadNetEnsemble(get_config("tiny"), 2)), tmp_path / "e.onnx", "tiny", 1)
    with pytest.raises(QuadnetError, match=r"holds input_mean \(the file has members\.0\."):  # an ensemble
        torch_model(two)


def test_the_shipped_models_in_torch_give_onnxruntimes_outputs_on_real_windows() -> None:
    need_flight(HORIZONTAL_04)
    # The scalar models (the bench compares those; the displacement model's members share one input
    # normalization, which the TorchScript exporter folds into one constant, so it is not rebuilt here).
    entries = [
        e for e in read_manifest(need_models()) if e.precision == "float32" and e.task != "displacement"
    ]
    assert {e.trajectory for e in entries} == set(TEST_FLIGHTS)
    for entry in entries:
        x = flight_windows(read_flight(ROOT / TEST_FLIGHTS[entry.trajectory]), entry.spec)
        net = torch_model(entry)
        assert isinstance(net, QuadNetEnsemble) and len(net.members) == entry.split["members"]
        with torch.no_grad():
            ref = net(torch.from_numpy(x)).numpy()
        got = OnnxModel(entry, threads=1)(x)
        assert len(x) > 20 and np.ptp(got) > 0.5  # real, varied windows
        assert max_relative_error(got, ref) <= RTOL, entry.name
