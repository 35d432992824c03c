"""A QuadNet (ensemble) split in two graphs, so that most of an epoch's inference runs before it closes.

A window's last column (its last grid point, interpolated from the sample that closes the epoch) reaches
only a few columns of each convolution: with kernel 3 and the edge strides, 2 of 120, 1 of 60, 2 of 60,
1 of 30, 2 of 30, 1 of 15 and 1 of 8. Everything else is known one sample earlier, when the runtime has
built the first T-1 columns (``quadnet.runtime.edge.lookahead``). So:

- ``prefix`` graph: ``imu_head`` [N, C, T-1] raw -> ``state_0..state_7``: for each convolution, the part
  of its affected outputs that the unaffected input columns give (bias included), and the first fully
  connected layer's sum over the unaffected flatten positions (bias included).
- ``close`` graph: ``imu_last`` [N, C, 1] raw + the states -> ``delta`` [N]: layer by layer, the affected
  outputs = state + the kernel taps that reach the affected inputs only (2 of 3 taps, 1 of 3 in the
  last convolution: the close is bound by reading weights, so fewer taps is less time), then the rest of
  the first fully connected layer and the head. About 4 % of the multiply-adds.

``close(prefix(x[..., :-1]), x[..., -1:])`` equals the whole model on ``x`` up to float rounding (checked
at export on real windows). The members of an ensemble run as grouped convolutions (one chain instead of
one per member) and their output de-normalization and mean are folded into the last layer. A displacement
model's 6 outputs per member (3 means, 3 log-variances) are de-normalized in the last layer too, and the
members combined after it as their mixture (the log of mean variance + variance of the means: not linear).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from quadnet.runtime.core.errors import QuadnetError
from quadnet.trainer.model import ModelConfig, QuadNet, QuadNetEnsemble, gaussian_mixture

Model = QuadNetEnsemble | QuadNet  # the displacement models are their subclasses

HEAD_INPUT = "imu_head"
LAST_INPUT = "imu_last"


def state_names(n: int) -> list[str]:
    return [f"state_{i}" for i in range(n)]


@dataclass(frozen=True)
class LayerTail:
    """One convolution's part in the close graph."""

    in_length: int
    out_length: int
    stride: int
    in_affected_from: int  # first input column that depends on the window's last column
    out_affected_from: int  # first output column that does
    read_from: int  # first input column the recomputed outputs read (< 0: left zero padding)
    right_pad: int  # zero columns past the input's end that the last output reads
    # The close's convolution over the affected inputs only: kernel taps [tap_from, tap_to) and its pads.
    tap_from: int
    tap_to: int
    close_pads: tuple[int, int]

    @property
    def state_from(self) -> int:
        return max(self.read_from, 0)


def tail_plan(config: ModelConfig) -> list[LayerTail]:
    """The affected columns of every convolution of ``config`` (output j reads inputs j*s-p .. j*s-p+k-1)."""
    if config.input_pool != 1 or config.batch_norm:
        raise QuadnetError(
            f"model config {config.name!r}: the streaming split needs input_pool 1, no batch norm"
        )
    k, p = config.kernel_size, config.kernel_size // 2
    affected, length = config.window_samples - 1, config.window_samples
    plan = []
    for stride, out_length in zip(config.conv_strides, config.conv_lengths(), strict=True):
        first = max(0, -(-(affected - k + 1 + p) // stride))
        if first >= out_length:
            raise QuadnetError(f"model config {config.name!r}: a layer ignores the last column; no split")
        read_from = first * stride - p
        last_read = (out_length - 1) * stride - p + k - 1
        # Affected output j' (from 0) reads affected input j'*s + offset + t with tap t.
        n_new, n_out, offset = length - affected, out_length - first, read_from - affected
        tap_from = max(0, -offset - (n_out - 1) * stride)
        tap_to = min(k, n_new - offset)
        left = -(offset + tap_from)
        right = max(0, (n_out - 1) * stride + (tap_to - tap_from) - n_new - left)
        if left < 0 or (n_new + left + right - (tap_to - tap_from)) // stride + 1 != n_out:
            raise QuadnetError(f"model config {config.name!r}: no streaming split for this layer geometry")
        plan.append(
            LayerTail(
                length,
                out_length,
                stride,
                affected,
                first,
                read_from,
                max(0, last_read - length + 1),
                tap_from,
                tap_to,
                (left, right),
            )
        )
        affected, length = first, out_length
    return plan


class FusedEnsemble(nn.Module):
    """The members of a QuadNetEnsemble (or one QuadNet) as one chain of grouped convolutions; the fully
    connected layers as convolutions too (the first one a kernel over the whole last feature map)."""

    def __init__(self, model: Model) -> None:
        super().__init__()
        members = list(model.members) if isinstance(model, QuadNetEnsemble) else [model]
        cfg = members[0].config
        self.config, self.k = cfg, len(members)
        self.plan = tail_plan(cfg)
        k = self.k
        self.register_buffer("mean", torch.cat([m.input_mean for m in members])[None, :, None].clone())
        self.register_buffer("inv_std", (1.0 / torch.cat([m.input_std for m in members]))[None, :, None])
        convs = [[layer for layer in m.features if isinstance(layer, nn.Conv1d)] for m in members]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for layer in range(len(cfg.conv_channels)):
            self.weights.append(nn.Parameter(torch.cat([c[layer].weight for c in convs]).detach().clone()))
            self.biases.append(nn.Parameter(torch.cat([c[layer].bias for c in convs]).detach().clone()))
        fcs = [[layer for layer in m.head if isinstance(layer, nn.Linear)] for m in members]
        c_last, l_last = cfg.conv_channels[-1], cfg.conv_lengths()[-1]
        # Linear over the flatten (c * L + t) == a convolution whose kernel spans the whole feature map.
        self.fc1_w = nn.Parameter(
            torch.cat([f[0].weight for f in fcs]).reshape(-1, c_last, l_last).detach().clone()
        )
        self.fc1_b = nn.Parameter(torch.cat([f[0].bias for f in fcs]).detach().clone())
        self.fc2_w = nn.Parameter(torch.cat([f[1].weight for f in fcs])[:, :, None].detach().clone())
        self.fc2_b = nn.Parameter(torch.cat([f[1].bias for f in fcs]).detach().clone())
        self.width = fcs[0][2].out_features
        if self.width == 1:
            # The mean of the members' de-normalized outputs: one dense layer over their concatenated hidden.
            w3 = torch.cat([f[2].weight * m.target_std / k for f, m in zip(fcs, members, strict=True)], 1)
            b3 = sum(
                (f[2].bias * m.target_std + m.target_mean) / k for f, m in zip(fcs, members, strict=True)
            )
            self.fc3_w = nn.Parameter(w3[:, :, None].detach().clone())
            self.fc3_b = nn.Parameter(torch.as_tensor(b3).reshape(1).detach().clone())
        else:
            # Each member's outputs de-normalized (means * std + mean, log-variances + 2 log std): a grouped
            # layer; the mixture follows it.
            w3, b3 = [], []
            for f, m in zip(fcs, members, strict=True):
                scale = torch.cat([m.target_std, torch.ones_like(m.target_std)])
                shift = torch.cat([m.target_mean, 2.0 * torch.log(m.target_std)])
                w3.append(f[2].weight * scale[:, None])
                b3.append(f[2].bias * scale + shift)
            self.fc3_w = nn.Parameter(torch.cat(w3)[:, :, None].detach().clone())
            self.fc3_b = nn.Parameter(torch.cat(b3).detach().clone())

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x.repeat(1, self.k, 1) - self.mean) * self.inv_std

    def head(self, fc1_pre: torch.Tensor) -> torch.Tensor:
        h = F.relu(F.conv1d(F.relu(fc1_pre), self.fc2_w, self.fc2_b, groups=self.k))
        if self.width == 1:
            return F.conv1d(h, self.fc3_w, self.fc3_b).reshape(-1)
        out = F.conv1d(h, self.fc3_w, self.fc3_b, groups=self.k).reshape(-1, self.k, self.width)
        return gaussian_mixture(out.transpose(0, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The whole model (the reference the split is checked against)."""
        h = self.normalize(x)
        pad = self.config.kernel_size // 2
        for w, b, tail in zip(self.weights, self.biases, self.plan, strict=True):
            h = F.relu(F.conv1d(h, w, b, stride=tail.stride, padding=pad, groups=self.k))
        return self.head(F.conv1d(h, self.fc1_w, self.fc1_b, groups=self.k))


class StreamingPrefix(nn.Module):
    def __init__(self, fused: FusedEnsemble) -> None:
        super().__init__()
        self.fused = fused

    def forward(self, head: torch.Tensor) -> tuple[torch.Tensor, ...]:
        f = self.fused
        # Any last column gives the same states (they never read it): zeros.
        h = f.normalize(torch.cat([head, torch.zeros_like(head[:, :, :1])], dim=2))
        pad = f.config.kernel_size // 2
        states = []
        for w, b, tail in zip(f.weights, f.biases, f.plan, strict=True):
            # The affected outputs with the affected inputs zeroed: what the unaffected ones give.
            known = h[:, :, tail.state_from : tail.in_affected_from]
            cols = torch.cat([known, torch.zeros_like(h[:, :, tail.in_affected_from :])], dim=2)
            cols = F.pad(cols, (max(0, -tail.read_from), tail.right_pad))
            states.append(F.conv1d(cols, w, b, stride=tail.stride, groups=f.k))
            h = F.relu(F.conv1d(h, w, b, stride=tail.stride, padding=pad, groups=f.k))
        a = f.plan[-1].out_affected_from
        states.append(F.conv1d(h[:, :, :a], f.fc1_w[:, :, :a], f.fc1_b, groups=f.k))
        return tuple(states)


class StreamingClose(nn.Module):
    def __init__(self, fused: FusedEnsemble) -> None:
        super().__init__()
        self.fused = fused

    def forward(self, last: torch.Tensor, *states: torch.Tensor) -> torch.Tensor:
        f = self.fused
        h = f.normalize(last)
        for w, tail, state in zip(f.weights, f.plan, states, strict=False):
            taps = w[:, :, tail.tap_from : tail.tap_to]
            h = F.relu(state + F.conv1d(F.pad(h, tail.close_pads), taps, stride=tail.stride, groups=f.k))
        a = f.plan[-1].out_affected_from
        return f.head(states[-1] + F.conv1d(h, f.fc1_w[:, :, a:], groups=f.k))


def close_graph(fused: FusedEnsemble, opset: int, output_name: str):
    """The close graph written node by node: torch's exporter turns an asymmetric zero padding into a
    dozen shape-computing nodes per layer, while ONNX's Conv takes begin/end pads itself."""
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    f = fused
    n_states = len(f.plan) + 1
    names = state_names(n_states)
    init: list = []

    def const(name: str, value: torch.Tensor | np.ndarray) -> str:
        array = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value
        init.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    channels = f.config.in_channels
    nodes = [
        helper.make_node("Tile", [LAST_INPUT, const("repeats", np.array([1, f.k, 1], np.int64))], ["tiled"]),
        helper.make_node("Sub", ["tiled", const("mean", f.mean)], ["centered"]),
        helper.make_node("Mul", ["centered", const("inv_std", f.inv_std)], ["h0"]),
    ]
    h = "h0"
    for i, (w, tail) in enumerate(zip(f.weights, f.plan, strict=True)):
        nodes += [
            helper.make_node(
                "Conv",
                [h, const(f"w{i}", w[:, :, tail.tap_from : tail.tap_to])],
                [f"conv{i}"],
                group=f.k,
                kernel_shape=[tail.tap_to - tail.tap_from],
                strides=[tail.stride],
                pads=list(tail.close_pads),
            ),
            helper.make_node("Add", [names[i], f"conv{i}"], [f"sum{i}"]),
            helper.make_node("Relu", [f"sum{i}"], [f"h{i + 1}"]),
        ]
        h = f"h{i + 1}"
    a = f.plan[-1].out_affected_from
    nodes += [
        helper.make_node("Conv", [h, const("fc1_w", f.fc1_w[:, :, a:])], ["fc1_rest"], group=f.k),
        helper.make_node("Add", [names[-1], "fc1_rest"], ["fc1"]),
        helper.make_node("Relu", ["fc1"], ["fc1_relu"]),
        helper.make_node(
            "Conv", ["fc1_relu", const("fc2_w", f.fc2_w), const("fc2_b", f.fc2_b)], ["fc2"], group=f.k
        ),
        helper.make_node("Relu", ["fc2"], ["fc2_relu"]),
    ]
    if f.width == 1:
        nodes += [
            helper.make_node("Conv", ["fc2_relu", const("fc3_w", f.fc3_w), const("fc3_b", f.fc3_b)], ["fc3"]),
            helper.make_node("Reshape", ["fc3", const("flat", np.array([-1], np.int64))], [output_name]),
        ]
        out_shape: list = ["N"]
    else:
        nodes += _mixture_nodes(f, const, output_name)
        out_shape = ["N", f.width]
    with torch.no_grad():
        shapes = [
            s.shape[1:] for s in StreamingPrefix(f)(torch.zeros(1, channels, f.config.window_samples - 1))
        ]
    inputs = [helper.make_tensor_value_info(LAST_INPUT, TensorProto.FLOAT, ["N", channels, 1])]
    inputs += [
        helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", *map(int, shape)])
        for name, shape in zip(names, shapes, strict=True)
    ]
    graph = helper.make_graph(
        nodes,
        "quadnet_close",
        inputs,
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, out_shape)],
        initializer=init,
    )
    # The lowest IR version the opset allows (8 for opset 17, what torch's exporter writes), not the newest
    # one onnx knows (make_model's default), which older onnxruntime releases refuse.
    opsets = [helper.make_opsetid("", opset)]
    model = helper.make_model(
        graph,
        opset_imports=opsets,
        producer_name="trainer",
        ir_version=helper.find_min_ir_version_for(opsets),
    )
    onnx.checker.check_model(model, full_check=True)
    return model


def _mixture_nodes(f: FusedEnsemble, const, output_name: str) -> list:
    """The close graph's tail for a displacement model: each member's de-normalized outputs, then their
    mixture (``quadnet.trainer.model.gaussian_mixture``) as [N, 2m]."""
    import numpy as np
    from onnx import helper

    m = f.width // 2
    i64 = np.int64
    return [
        helper.make_node(
            "Conv", ["fc2_relu", const("fc3_w", f.fc3_w), const("fc3_b", f.fc3_b)], ["fc3"], group=f.k
        ),
        helper.make_node(
            "Reshape", ["fc3", const("members", np.array([-1, f.k, f.width], i64))], ["per_member"]
        ),
        helper.make_node(
            "Slice",
            [
                "per_member",
                const("lo", np.array([0], i64)),
                const("mid", np.array([m], i64)),
                const("ax", np.array([2], i64)),
            ],
            ["means"],
        ),
        helper.make_node(
            "Slice",
            ["per_member", "mid", const("hi", np.array([f.width], i64)), "ax"],
            ["log_vars"],
        ),
        helper.make_node("ReduceMean", ["means"], ["mu_keep"], axes=[1], keepdims=1),
        helper.make_node("ReduceMean", ["means"], ["mu"], axes=[1], keepdims=0),
        helper.make_node("Sub", ["means", "mu_keep"], ["spread"]),
        helper.make_node("Mul", ["spread", "spread"], ["spread2"]),
        helper.make_node("ReduceMean", ["spread2"], ["var_of_means"], axes=[1], keepdims=0),
        helper.make_node("Exp", ["log_vars"], ["vars"]),
        helper.make_node("ReduceMean", ["vars"], ["mean_var"], axes=[1], keepdims=0),
        helper.make_node("Add", ["mean_var", "var_of_means"], ["var"]),
        helper.make_node("Log", ["var"], ["log_var"]),
        helper.make_node("Concat", ["mu", "log_var"], [output_name], axis=1),
    ]


def split(model: Model) -> tuple[StreamingPrefix, StreamingClose, int]:
    """The prefix and close modules of ``model`` (eval mode) and their number of states."""
    fused = FusedEnsemble(model.eval()).eval()
    return StreamingPrefix(fused).eval(), StreamingClose(fused).eval(), len(fused.plan) + 1
