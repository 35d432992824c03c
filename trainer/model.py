"""QuadNet: seven Conv1d layers, flatten, three fully connected layers; one window in, one number out.

Two named configurations share the topology. ``paper`` is the network as the lab published it (about 254M
parameters, almost all in the first fully connected layer); it is a reference for the parameter count only
and is never trained or shipped. ``edge`` is the shipped default: strided convolutions shrink the sequence
before the flatten, so the whole network stays far under 1M parameters and trains on two CPU cores.

Input and output normalization live in the model as buffers (filled from the training set), so the exported
ONNX graph eats raw SI windows and returns metres.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.windows import CHANNELS, DEFAULT_WINDOW


@dataclass(frozen=True)
class ModelConfig:
    name: str
    conv_channels: tuple[int, ...]  # output channels of the seven Conv1d layers
    conv_strides: tuple[int, ...]
    fc_hidden: tuple[int, ...]  # the two hidden fully connected widths (the third layer outputs 1)
    kernel_size: int = 3
    dropout: float = 0.0
    batch_norm: bool = False
    # Mean over non-overlapping blocks of this many samples before the first convolution (a fixed low-pass
    # and decimation inside the graph); 1 = none.
    input_pool: int = 1
    in_channels: int = len(CHANNELS)
    window_samples: int = DEFAULT_WINDOW.window_samples

    def __post_init__(self) -> None:
        if len(self.conv_channels) != 7 or len(self.conv_strides) != 7 or len(self.fc_hidden) != 2:
            raise QuadnetError(f"model config {self.name!r}: QuadNet has 7 conv and 3 fully connected layers")
        if self.input_pool < 1 or self.window_samples % self.input_pool:
            raise QuadnetError(f"model config {self.name!r}: input_pool must divide window_samples")
        if self.kernel_size % 2 != 1:
            raise QuadnetError(f"model config {self.name!r}: kernel_size must be odd ('same' padding)")

    def conv_lengths(self) -> list[int]:
        """Sequence length after each conv layer (padding kernel//2)."""
        pad = self.kernel_size // 2
        lengths, n = [], self.window_samples // self.input_pool
        for s in self.conv_strides:
            n = (n + 2 * pad - self.kernel_size) // s + 1
            lengths.append(n)
        return lengths

    @property
    def flat_features(self) -> int:
        return self.conv_channels[-1] * self.conv_lengths()[-1]

    def param_count(self) -> int:
        """Parameters, counted analytically (the paper config is too big to build just to count it)."""
        total, c_in = 0, self.in_channels
        for c_out in self.conv_channels:
            total += c_in * c_out * self.kernel_size + c_out
            if self.batch_norm:
                total += 2 * c_out
            c_in = c_out
        f_in = self.flat_features
        for f_out in (*self.fc_hidden, 1):
            total += f_in * f_out + f_out
            f_in = f_out
        return total


# As published: 'same' padding and no pooling, so the flatten holds 512 x 120 features.
PAPER = ModelConfig(
    name="paper",
    conv_channels=(64, 64, 128, 128, 256, 256, 512),
    conv_strides=(1, 1, 1, 1, 1, 1, 1),
    fc_hidden=(4096, 512),
)
EDGE = ModelConfig(
    name="edge",
    conv_channels=(32, 32, 64, 64, 96, 96, 128),
    conv_strides=(1, 2, 1, 2, 1, 2, 2),
    fc_hidden=(128, 32),
    dropout=0.1,
)
TINY = ModelConfig(
    name="tiny",
    conv_channels=(8, 8, 8, 8, 16, 16, 16),
    conv_strides=(2, 1, 2, 1, 2, 1, 2),
    fc_hidden=(16, 8),
)
CONFIGS = {c.name: c for c in (PAPER, EDGE, TINY)}


def get_config(name: str, **overrides: object) -> ModelConfig:
    if name not in CONFIGS:
        raise QuadnetError(f"unknown model config {name!r}; choose one of {sorted(CONFIGS)}")
    return replace(CONFIGS[name], **overrides) if overrides else CONFIGS[name]


class QuadNet(nn.Module):
    """Raw [N, 6, T] window (SI units) -> [N] metres. Normalization buffers default to identity."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        layers: list[nn.Module] = []
        c_in = config.in_channels
        for c_out, stride in zip(config.conv_channels, config.conv_strides, strict=True):
            pad = config.kernel_size // 2
            layers.append(nn.Conv1d(c_in, c_out, config.kernel_size, stride=stride, padding=pad))
            if config.batch_norm:
                layers.append(nn.BatchNorm1d(c_out))
            layers.append(nn.ReLU())
            c_in = c_out
        self.features = nn.Sequential(*layers)
        f1, f2 = config.fc_hidden
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Dropout(config.dropout),
            nn.Linear(config.flat_features, f1),
            nn.ReLU(),
            nn.Dropout(config.dropout),
            nn.Linear(f1, f2),
            nn.ReLU(),
            nn.Linear(f2, 1),
        )
        self.register_buffer("input_mean", torch.zeros(config.in_channels))
        self.register_buffer("input_std", torch.ones(config.in_channels))
        self.register_buffer("target_mean", torch.zeros(()))
        self.register_buffer("target_std", torch.ones(()))

    def set_normalization(
        self, input_mean: torch.Tensor, input_std: torch.Tensor, target_mean: float, target_std: float
    ) -> None:
        """Per-channel input statistics and target statistics, from the training set."""
        self.input_mean.copy_(torch.as_tensor(input_mean, dtype=torch.float32))
        self.input_std.copy_(torch.as_tensor(input_std, dtype=torch.float32).clamp_min(1e-6))
        self.target_mean.fill_(float(target_mean))
        self.target_std.fill_(max(float(target_std), 1e-6))

    def normalized(self, x: torch.Tensor) -> torch.Tensor:
        """The network's output before de-normalization (what the loss sees)."""
        x = (x - self.input_mean[:, None]) / self.input_std[:, None]
        if self.config.input_pool > 1:
            x = nn.functional.avg_pool1d(x, self.config.input_pool)
        return self.head(self.features(x)).squeeze(-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalized(x) * self.target_std + self.target_mean


class QuadNetEnsemble(nn.Module):
    """The mean of several QuadNets of one config (members trained with different validation folds).

    Still one ONNX graph in, one number out; each member carries its own normalization buffers."""

    member_type: type[QuadNet] = QuadNet

    def __init__(self, config: ModelConfig, members: int) -> None:
        super().__init__()
        if members < 1:
            raise QuadnetError(f"an ensemble needs at least one member, got {members}")
        self.config = config
        self.members = nn.ModuleList(self.member_type(config) for _ in range(members))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(x) for m in self.members]).mean(0)


def build_model(config: ModelConfig | str, device: str | torch.device | None = None) -> QuadNet:
    cfg = get_config(config) if isinstance(config, str) else config
    if device is None:
        return QuadNet(cfg)
    with torch.device(device):
        return QuadNet(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


class DisplacementNet(QuadNet):
    """QuadNet with a 6-wide last layer: the epoch's displacement (forward, left, up; metres) and each
    axis' log-variance (ln m^2). Normalization inside: per-channel input, per-axis target mean and std."""

    AXES = 3

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.head[-1] = nn.Linear(self.head[-1].in_features, 2 * self.AXES)
        self.register_buffer("target_mean", torch.zeros(self.AXES))
        self.register_buffer("target_std", torch.ones(self.AXES))

    def set_normalization(  # type: ignore[override]
        self,
        input_mean: torch.Tensor,
        input_std: torch.Tensor,
        target_mean: torch.Tensor,
        target_std: torch.Tensor,
    ) -> None:
        self.input_mean.copy_(torch.as_tensor(input_mean, dtype=torch.float32))
        self.input_std.copy_(torch.as_tensor(input_std, dtype=torch.float32).clamp_min(1e-6))
        self.target_mean.copy_(torch.as_tensor(target_mean, dtype=torch.float32))
        self.target_std.copy_(torch.as_tensor(target_std, dtype=torch.float32).clamp_min(1e-3))

    def normalized(self, x: torch.Tensor) -> torch.Tensor:
        """[N, 6]: the normalized means, then the log-variances of the normalized targets (the loss's)."""
        x = (x - self.input_mean[:, None]) / self.input_std[:, None]
        return self.head(self.features(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.normalized(x)
        mu = z[:, : self.AXES] * self.target_std + self.target_mean
        return torch.cat([mu, z[:, self.AXES :] + 2.0 * torch.log(self.target_std)], dim=1)


def gaussian_mixture(outputs: torch.Tensor) -> torch.Tensor:
    """Members' [K, N, 2m] outputs (m means, m log-variances) -> their equally weighted mixture [N, 2m]:
    the mean of the means and the log of (the mean of the variances + the variance of the means)."""
    m = outputs.shape[-1] // 2
    means, log_vars = outputs[..., :m], outputs[..., m:]
    mu = means.mean(0)
    var = torch.exp(log_vars).mean(0) + ((means - mu) ** 2).mean(0)
    return torch.cat([mu, torch.log(var)], dim=-1)


class DisplacementEnsemble(QuadNetEnsemble):
    """Several DisplacementNets (different seeds) as one graph: the mixture of their predictions."""

    member_type = DisplacementNet

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return gaussian_mixture(torch.stack([m(x) for m in self.members]))
