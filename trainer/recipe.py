"""What makes a run: the training settings, the window settings and the ensemble size, and the recipe
chosen on the validation flights (reports/tuning.md) per model config. No torch here: the settings are
read and written with the run folder (``quadnet.trainer.runs``) by commands that never train."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from typing import Any

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.labels import DISPLACEMENT, TASKS
from quadnet.trainer.samples import SampleSettings

AUGMENTS = ("rda", "mix", "single", "all")
# The shipped models are the mean of this many members, member i validated (early-stopped) on the i-th of
# as many folds of the training flights: every non-test flight trains three members and validates one.
EDGE_MEMBERS = 4


@dataclass(frozen=True)
class TrainSettings:
    config: str = "edge"
    task: str = "distance"
    imu_ids: tuple[int, ...] | None = None  # None: every IMU a flight has
    # rda: means of random IMU subsets; mix: random convex weights over a random subset (no two examples
    # alike, so the all-IMU mean cannot be memorised); single: one random IMU; all: mean of all healthy
    augment: str = "rda"
    shift_samples: int = 3  # each IMU's window rolled by a random -k..k samples (inter-IMU lags)
    # Share of examples seen as a half-rate stream would give them (every other sample, linearly
    # interpolated back): a live Xsens DOT link delivers 60 Hz, which the runtime resamples to 120 Hz.
    half_rate_share: float = 0.5
    bias_acc_mps2: float = 0.0  # std of a per-example constant bias added to the accelerometer channels
    bias_gyr_dps: float = 0.0
    noise_acc_mps2: float = 0.0  # std of per-sample white noise
    noise_gyr_dps: float = 0.0
    max_epochs: int = 10
    patience: int = 10
    batch_size: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-3
    dropout: float | None = None  # None: the config's
    model_overrides: tuple[tuple[str, Any], ...] = ()  # (ModelConfig field, value) pairs on top of the config
    ema_decay: float = 0.0  # > 0: validate and keep an exponential moving average of the weights
    seed: int = 0
    threads: int = 2
    # Displacement only: epochs of mean-squared error before the Gaussian negative log-likelihood (the
    # variance head learns on the detached means meanwhile); no early stopping, max_epochs are run.
    warmup_epochs: int = 3

    def __post_init__(self) -> None:
        if self.task not in (*TASKS, DISPLACEMENT):
            raise QuadnetError(f"unknown task {self.task!r}; choose one of {(*TASKS, DISPLACEMENT)}")
        if self.augment not in AUGMENTS:
            raise QuadnetError(f"unknown augment {self.augment!r}; choose one of {AUGMENTS}")
        if self.max_epochs < 1 or self.batch_size < 1 or not self.lr > 0:
            raise QuadnetError("max_epochs, batch_size and lr must be positive")

    @classmethod
    def from_json(cls, item: dict[str, Any]) -> TrainSettings:
        """The settings as ``dataclasses.asdict`` wrote them into a run's summary (lists back to tuples)."""
        imu_ids = item.get("imu_ids")
        return cls(
            **{
                **item,
                "imu_ids": None if imu_ids is None else tuple(imu_ids),
                "model_overrides": tuple(tuple(pair) for pair in item.get("model_overrides", ())),
            }
        )


@dataclass(frozen=True)
class Recipe:
    """Everything that makes a run: training settings, window settings, ensemble size."""

    train: TrainSettings
    samples: SampleSettings
    members: int = 1


def recipe(
    config: str = "edge",
    epochs: int | None = None,
    seed: int = 0,
    stride: int | None = None,
    correct_offset: bool = True,
    members: int | None = None,
) -> Recipe:
    """The settings chosen on the validation flights (reports/tuning.md), per model config."""
    if config == "tiny":
        r = Recipe(
            TrainSettings(config="tiny", max_epochs=2, patience=2, batch_size=256), SampleSettings(30), 1
        )
    else:
        # One recipe for every task: a height-specific input pool was no better on validation (tuning.md).
        r = Recipe(TrainSettings(config=config), SampleSettings(), EDGE_MEMBERS)
    return Recipe(
        replace(r.train, seed=seed, max_epochs=epochs or r.train.max_epochs),
        replace(r.samples, stride_samples=stride or r.samples.stride_samples, correct_offset=correct_offset),
        r.members if members is None else members,
    )


def displacement_recipe(config: str = "edge", seed: int = 0) -> Recipe:
    """The displacement model's recipe, chosen on validation flights (4-fold screening by flight over the
    non-test flights; reports/crossval.md, "Displacement path", lists what was tried): the scalar recipe's
    augmentations and optimizer, 10 fixed epochs (no early stopping: nothing is selected on held-out
    flights), MSE for the first 3 then Gaussian NLL, 4 members that differ by their seed only, each trained
    on every training flight."""
    if config == "tiny":
        train = TrainSettings(config="tiny", max_epochs=2, warmup_epochs=1, batch_size=256)
        return Recipe(replace(train, task=DISPLACEMENT, seed=seed), SampleSettings(30), 2)
    train = TrainSettings(config=config, task=DISPLACEMENT, max_epochs=10, warmup_epochs=3, seed=seed)
    return Recipe(train, SampleSettings(), EDGE_MEMBERS)


def displacement_recipe_from_args(args: argparse.Namespace) -> Recipe:
    """``displacement_recipe`` with the command line's --epochs, --seed, --stride, --members."""
    r = displacement_recipe(args.config, args.seed)
    return Recipe(
        replace(r.train, max_epochs=args.epochs or r.train.max_epochs),
        replace(r.samples, stride_samples=args.stride or r.samples.stride_samples),
        args.members or r.members,
    )


def add_recipe_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="edge", help="model config: edge (default) or tiny")
    p.add_argument("--epochs", type=int, default=None, help="maximum training epochs")
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument("--stride", type=int, default=None, help="training window stride in samples")
    p.add_argument("--no-offset-correction", action="store_true", help="labels at the IMU's own times")
    p.add_argument("--members", type=int, default=None, help="ensemble members (k validation folds)")


def recipe_from_args(args: argparse.Namespace) -> Recipe:
    return recipe(
        args.config, args.epochs, args.seed, args.stride, not args.no_offset_correction, args.members
    )
