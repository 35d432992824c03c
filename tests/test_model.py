"""QuadNet configs: parameter counts, topology, normalization inside the model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.windows import epoch_windows, to_model_input
from quadnet.runtime.flightlog import read_flight
from quadnet.trainer.model import EDGE, PAPER, build_model, count_parameters, get_config

FLIGHTS = Path(__file__).resolve().parents[1] / "data" / "flights"


def real_windows(n: int = 16) -> np.ndarray:
    ew = epoch_windows(read_flight(FLIGHTS / "horizontal" / "path_04.mcap"))
    return to_model_input([w[1] for w in ew.windows[:n]])


def test_paper_config_has_the_published_254m_parameters():
    # Counted analytically and on the meta device: the real thing would need a gigabyte of weights.
    assert PAPER.param_count() == 254_537_217
    assert count_parameters(build_model(PAPER, device="meta")) == PAPER.param_count()
    assert PAPER.conv_channels == (64, 64, 128, 128, 256, 256, 512)
    assert PAPER.fc_hidden == (4096, 512)
    assert PAPER.flat_features == 512 * 120


def test_edge_config_is_the_same_topology_under_one_million_parameters():
    model = build_model(EDGE)
    n = count_parameters(model)
    assert n == EDGE.param_count()
    assert n < 1_000_000
    convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv1d)]
    linears = [m for m in model.modules() if isinstance(m, torch.nn.Linear)]
    assert len(convs) == 7 and len(linears) == 3
    assert convs[0].in_channels == 6 and linears[-1].out_features == 1


def test_output_is_one_number_per_window():
    model = build_model("tiny").eval()
    x = torch.from_numpy(real_windows(5))
    assert model(x).shape == (5,)


def test_normalization_lives_in_the_model():
    x = torch.from_numpy(real_windows())
    mean = x.mean(dim=(0, 2))
    std = x.std(dim=(0, 2))
    model = build_model("tiny").eval()
    model.set_normalization(mean, std, 3.5, 1.2)
    assert {"input_mean", "input_std", "target_mean", "target_std"} <= set(model.state_dict())
    with torch.no_grad():
        by_hand = model.head(model.features((x - mean[:, None]) / std[:, None])).squeeze(-1) * 1.2 + 3.5
        got = model(x)
    torch.testing.assert_close(got, by_hand)
    # Raw SI windows differ by two orders of magnitude between acc and gyro channels; a model without its
    # normalization gives different numbers.
    plain = build_model("tiny").eval()
    plain.load_state_dict(
        {k: v for k, v in model.state_dict().items() if not k.startswith(("input", "target"))}, strict=False
    )
    with torch.no_grad():
        assert not torch.allclose(plain(x), got)


def test_unknown_config_is_a_clear_error():
    with pytest.raises(QuadnetError, match="unknown model config"):
        get_config("huge")
