"""Train one QuadNet on sliding windows of the training flights, select the best epoch on validation flights.

Augmentation (so that more IMUs are never worse than fewer): each training example is the per-sample mean
of a random subset of the IMUs healthy in that window (subset size uniform in 1..available, then a uniform
subset of that size), i.e. the RDA input of a random IMU count; size 1 is a random single IMU, the ARA input.
Optional per-example bias and white noise, because the sensors differ by constant biases that averaging
does not remove.

Validation is on whole flights held out of training (never the test flight), on their non-overlapping
evaluation epochs, with the RDA input of every healthy IMU (the shipped mode) and with single IMUs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from quadnet.runtime.core.errors import QuadnetError
from quadnet.trainer.model import QuadNet, build_model, get_config
from quadnet.trainer.recipe import TrainSettings
from quadnet.trainer.samples import FlightWindows


@dataclass
class TrainResult:
    model: QuadNet
    settings: TrainSettings
    train_flights: list[str]
    val_flights: list[str]
    best_epoch: int
    best_val: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    seconds: float = 0.0


@dataclass(frozen=True)
class Pool:
    """Training windows of many flights stacked, padded to the largest IMU count."""

    windows: torch.Tensor  # [M, K, 6, T] float32
    healthy: torch.Tensor  # [M, K] bool
    labels: torch.Tensor  # [M] float32 ([M, 3] for displacement)


def restrict(flights: Sequence[FlightWindows], imu_ids: tuple[int, ...] | None) -> list[FlightWindows]:
    if imu_ids is None:
        return list(flights)
    return [f.select_imus(imu_ids) for f in flights if set(imu_ids) & set(f.imu_ids)]


def make_pool(flights: Sequence[FlightWindows], task: str, epochs_only: bool = False) -> Pool:
    if not flights:
        raise QuadnetError("no training flight")
    k_max = max(len(f.imu_ids) for f in flights)
    wins, oks, ys = [], [], []
    for f in flights:
        label = f.labels[task]
        keep = np.isfinite(label).reshape(len(label), -1).all(axis=1) & f.healthy.any(axis=1)
        if epochs_only:
            keep &= f.epoch_mask
        w = f.windows[keep]
        h = f.healthy[keep]
        pad = k_max - w.shape[1]
        if pad:
            w = np.concatenate([w, np.zeros((w.shape[0], pad, *w.shape[2:]), np.float32)], axis=1)
            h = np.concatenate([h, np.zeros((h.shape[0], pad), bool)], axis=1)
        wins.append(w)
        oks.append(h)
        ys.append(f.labels[task][keep])
    return Pool(
        windows=torch.from_numpy(np.concatenate(wins)),
        healthy=torch.from_numpy(np.concatenate(oks)),
        labels=torch.from_numpy(np.concatenate(ys).astype(np.float32)),
    )


def normalization(pool: Pool) -> tuple[torch.Tensor, torch.Tensor, float, float]:
    """Per-channel mean/std over every healthy single-IMU window sample; target mean/std."""
    return (*input_statistics(pool), float(pool.labels.mean()), float(pool.labels.std()))


def input_statistics(pool: Pool) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and std over every healthy single-IMU window sample."""
    w = pool.windows[pool.healthy]  # [n, 6, T]
    x = w.permute(1, 0, 2).reshape(w.shape[1], -1).double()
    return x.mean(1).float(), x.std(1).float()


def subset_mask(healthy: torch.Tensor, augment: str, gen: torch.Generator) -> torch.Tensor:
    """Which IMUs each example averages: [B, K] bool, never empty."""
    b, k = healthy.shape
    n_ok = healthy.sum(1)
    if augment == "all":
        return healthy
    if augment == "single":
        size = torch.ones(b, dtype=torch.long)
    else:
        size = (torch.rand(b, generator=gen) * n_ok).long().clamp_max(n_ok - 1) + 1
    scores = torch.rand(b, k, generator=gen)
    scores[~healthy] = 2.0  # unhealthy IMUs rank last
    ranks = scores.argsort(1).argsort(1)
    return ranks < size[:, None]


def augmented_batch(pool: Pool, idx: torch.Tensor, s: TrainSettings, gen: torch.Generator) -> torch.Tensor:
    win = pool.windows[idx]
    mask = subset_mask(pool.healthy[idx], "rda" if s.augment == "mix" else s.augment, gen)
    weight = mask.float()
    if s.augment == "mix":
        weight = weight * -torch.log(torch.rand(weight.shape, generator=gen).clamp_min(1e-6))  # Dirichlet(1)
    weight = weight / weight.sum(1, keepdim=True)
    if s.shift_samples:
        shifts = torch.randint(-s.shift_samples, s.shift_samples + 1, win.shape[:2], generator=gen)
        t = torch.arange(win.shape[-1])
        src = (t[None, None, :] - shifts[:, :, None]).clamp(0, win.shape[-1] - 1)  # edge samples repeat
        win = torch.gather(win, 3, src[:, :, None, :].expand(-1, -1, win.shape[2], -1))
    x = (win * weight[:, :, None, None]).sum(1)
    b = x.shape[0]
    if s.half_rate_share > 0:
        pick = torch.rand(b, generator=gen) < s.half_rate_share
        phase = torch.randint(0, 2, (b,), generator=gen)
        x = torch.where(pick[:, None, None], half_rate(x, phase), x)
    if s.bias_acc_mps2 or s.bias_gyr_dps:
        scale = torch.tensor([s.bias_acc_mps2] * 3 + [s.bias_gyr_dps] * 3)
        x = x + (torch.randn(b, 6, 1, generator=gen) * scale[None, :, None])
    if s.noise_acc_mps2 or s.noise_gyr_dps:
        scale = torch.tensor([s.noise_acc_mps2] * 3 + [s.noise_gyr_dps] * 3)
        x = x + torch.randn(x.shape, generator=gen) * scale[None, :, None]
    return x


def half_rate(x: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
    """Windows [B, C, T] as a half-rate stream gives them after resampling back to the full rate: each
    pair of samples (pairs start at parity ``phase`` [B]) becomes its mean at the pair's centre time (what
    a strapdown-integrating sensor outputs), then linear interpolation onto the original sample times
    (edge pairs repeat at the window's ends)."""
    shifted = torch.where(phase[:, None, None] == 1, torch.cat([x[..., :1], x[..., :-1]], -1), x)
    m = 0.5 * (shifted[..., 0::2] + shifted[..., 1::2])  # [B, C, T/2], centred between 2j and 2j+1
    m_prev = torch.cat([m[..., :1], m[..., :-1]], -1)
    m_next = torch.cat([m[..., 1:], m[..., -1:]], -1)
    out = torch.empty_like(x)
    out[..., 0::2] = 0.75 * m + 0.25 * m_prev
    out[..., 1::2] = 0.75 * m + 0.25 * m_next
    return torch.where(phase[:, None, None] == 1, torch.cat([out[..., 1:], out[..., -1:]], -1), out)


@torch.no_grad()
def predict(model: QuadNet, x: torch.Tensor, batch: int = 1024) -> torch.Tensor:
    model.eval()
    return (
        torch.cat([model(x[i : i + batch]) for i in range(0, x.shape[0], batch)]) if len(x) else x[:0, 0, 0]
    )


@torch.no_grad()
def validate(model: QuadNet, val: Pool) -> dict[str, float]:
    """Pooled per-epoch RMSE over the validation epochs: RDA of all healthy IMUs, and single IMUs."""
    h = val.healthy
    rda_in = (val.windows * h[:, :, None, None]).sum(1) / h.sum(1)[:, None, None]
    rda = predict(model, rda_in)
    single = predict(model, val.windows[h])
    y_single = val.labels[:, None].expand_as(h)[h]
    return {
        "val_rmse_rda": float(torch.sqrt(torch.mean((rda - val.labels) ** 2))),
        "val_rmse_single": float(torch.sqrt(torch.mean((single - y_single) ** 2))),
        "val_epochs": int(val.labels.numel()),
    }


def seed_everything(seed: int, threads: int) -> torch.Generator:
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    np.random.seed(seed)
    torch.use_deterministic_algorithms(True)
    return torch.Generator().manual_seed(seed)


def train(
    train_flights: Sequence[FlightWindows],
    val_flights: Sequence[FlightWindows],
    settings: TrainSettings,
    progress: bool = True,
) -> TrainResult:
    """Train with early stopping on ``val_flights``; the returned model holds the best epoch's weights
    (``quadnet.trainer.runs.write_run`` keeps them)."""
    t_start = time.perf_counter()
    gen = seed_everything(settings.seed, settings.threads)
    train_fl = restrict(train_flights, settings.imu_ids)
    val_fl = restrict(val_flights, settings.imu_ids)
    if not val_fl:
        raise QuadnetError("no validation flight with the requested IMUs")
    overlap = {f.flight for f in train_fl} & {f.flight for f in val_fl}
    if overlap:
        raise QuadnetError(f"flights in both training and validation: {sorted(overlap)}")
    pool = make_pool(train_fl, settings.task)
    val = make_pool(val_fl, settings.task, epochs_only=True)
    overrides = dict(settings.model_overrides)
    if settings.dropout is not None:
        overrides["dropout"] = settings.dropout
    model = build_model(get_config(settings.config, **overrides))
    model.set_normalization(*normalization(pool))
    opt = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    steps_per_epoch = math.ceil(len(pool.labels) / settings.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=settings.lr, total_steps=settings.max_epochs * steps_per_epoch, pct_start=0.15
    )
    y_norm = (pool.labels - model.target_mean) / model.target_std
    ema = None
    if settings.ema_decay > 0:
        ema = torch.optim.swa_utils.AveragedModel(
            model,
            multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(settings.ema_decay),
            use_buffers=True,
        )
    best_state, best_val, best_epoch, history = None, {"val_rmse_rda": math.inf}, -1, []
    bar = tqdm(range(settings.max_epochs), desc=f"train {settings.task}", unit="epoch", disable=not progress)
    for epoch in bar:
        model.train()
        order = torch.randperm(len(pool.labels), generator=gen)
        total = 0.0
        for i in range(0, len(order), settings.batch_size):
            idx = order[i : i + settings.batch_size]
            x = augmented_batch(pool, idx, settings, gen)
            loss = torch.mean((model.normalized(x) - y_norm[idx]) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if ema is not None:
                ema.update_parameters(model)
            total += float(loss.detach()) * len(idx)
        scored = model if ema is None else ema.module
        metrics = {"epoch": epoch, "train_loss": total / len(order), **validate(scored, val)}
        history.append(metrics)
        bar.set_postfix(val=f"{metrics['val_rmse_rda']:.3f}", single=f"{metrics['val_rmse_single']:.3f}")
        if metrics["val_rmse_rda"] < best_val["val_rmse_rda"]:
            best_val, best_epoch = metrics, epoch
            best_state = {k: v.detach().clone() for k, v in scored.state_dict().items()}
        if epoch - best_epoch >= settings.patience:
            break
    assert best_state is not None
    model.load_state_dict(best_state)
    model.eval()
    return TrainResult(
        model=model,
        settings=settings,
        train_flights=[f.flight for f in train_fl],
        val_flights=[f.flight for f in val_fl],
        best_epoch=best_epoch,
        best_val={k: v for k, v in best_val.items() if k.startswith("val_")},
        history=history,
        seconds=time.perf_counter() - t_start,
    )
