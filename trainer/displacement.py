"""The displacement model: training and its per-epoch evaluation.

The edge QuadNet with a 6-wide head (``quadnet.trainer.model.DisplacementNet``) learns each window's
displacement in the label frame (``quadnet.runtime.core.labels.displacement_labels``: forward, left, up,
metres) and each axis' uncertainty, as learned inertial odometry does (TLIO): mean-squared error for
``warmup_epochs`` (the log-variance head learning on the detached means meanwhile), then the Gaussian negative
log-likelihood. Inputs and augmentations are the scalar models' (``quadnet.trainer.training.augmented_batch``:
random IMU subsets averaged, each IMU shifted by up to 3 samples, half the examples as a 60 Hz stream), on the
raw body-frame windows (rotating them into a gravity-aligned yaw frame first was much worse on validation: it
removes the body tilt that tells nose-first from tail-first flight). No early stopping: every member runs its
epochs, so an out-of-fold figure carries no selection. The members (seeds) make one model, their mixture.

``evaluate_displacement`` scores a model on a flight's evaluation epochs, as the runtime forms them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import replace
from itertools import combinations

import numpy as np
import torch
from tqdm import tqdm

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog
from quadnet.runtime.core.labels import DISPLACEMENT, displacement_labels, task_labels
from quadnet.runtime.core.scoring import rmse
from quadnet.runtime.core.windows import DEFAULT_WINDOW, WindowSpec, epoch_mixtures, epoch_windows
from quadnet.trainer.model import DisplacementEnsemble, DisplacementNet, get_config
from quadnet.trainer.recipe import Recipe, TrainSettings
from quadnet.trainer.samples import FlightWindows
from quadnet.trainer.training import augmented_batch, input_statistics, make_pool, seed_everything

LOG_VAR_LIMITS = (-12.0, 8.0)  # of the normalized targets: keeps the NLL finite on outliers


def displacement_loss(z: torch.Tensor, target: torch.Tensor, nll: bool) -> torch.Tensor:
    """The loss on normalized outputs ``z`` [B, 6] and targets [B, 3]: Gaussian NLL, or (warm-up) MSE on
    the means plus the NLL of the log-variances on the detached means."""
    mu, log_var = z[:, :3], z[:, 3:].clamp(*LOG_VAR_LIMITS)
    err2 = (mu - target) ** 2
    if nll:
        return torch.mean(0.5 * (log_var + err2 * torch.exp(-log_var)))
    return torch.mean(err2) + torch.mean(0.5 * (log_var + err2.detach() * torch.exp(-log_var)))


def train_member(
    flights: Sequence[FlightWindows], settings: TrainSettings, progress: bool = True
) -> tuple[DisplacementNet, list[dict[str, float]], float]:
    """One member on every window of ``flights``; (model in eval mode, loss per epoch, seconds)."""
    t0 = time.perf_counter()
    gen = seed_everything(settings.seed, settings.threads)
    pool = make_pool(list(flights), DISPLACEMENT)
    overrides = dict(settings.model_overrides)
    if settings.dropout is not None:
        overrides["dropout"] = settings.dropout
    model = DisplacementNet(get_config(settings.config, **overrides))
    model.set_normalization(*input_statistics(pool), pool.labels.mean(0), pool.labels.std(0))
    opt = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    n = len(pool.labels)
    steps = math.ceil(n / settings.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=settings.lr, total_steps=settings.max_epochs * steps, pct_start=0.15
    )
    target = (pool.labels - model.target_mean) / model.target_std
    history = []
    bar = tqdm(range(settings.max_epochs), desc="train displacement", unit="epoch", disable=not progress)
    for epoch in bar:
        model.train()
        nll = epoch >= settings.warmup_epochs
        order = torch.randperm(n, generator=gen)
        total = 0.0
        for i in range(0, n, settings.batch_size):
            idx = order[i : i + settings.batch_size]
            loss = displacement_loss(
                model.normalized(augmented_batch(pool, idx, settings, gen)), target[idx], nll
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        history.append({"epoch": epoch, "loss": "nll" if nll else "mse", "train_loss": total / n})
        bar.set_postfix(loss=f"{total / n:.3f}")
    return model.eval(), history, time.perf_counter() - t0


def train_ensemble(
    flights: Sequence[FlightWindows], recipe: Recipe, progress: bool = True
) -> tuple[DisplacementEnsemble, list[list[dict[str, float]]], float]:
    """``recipe.members`` members, member i with seed + i; (the ensemble, histories, seconds)."""
    if recipe.train.task != DISPLACEMENT:
        raise QuadnetError(f"a displacement recipe is needed, got task {recipe.train.task!r}")
    members = [
        train_member(flights, replace(recipe.train, seed=recipe.train.seed + i), progress)
        for i in range(recipe.members)
    ]
    ensemble = DisplacementEnsemble(members[0][0].config, len(members))
    for slot, (member, _, _) in zip(ensemble.members, members, strict=True):
        slot.load_state_dict(member.state_dict())
    return ensemble.eval(), [h for _, h, _ in members], sum(s for _, _, s in members)


def evaluate_displacement(
    log: FlightLog, predictor, modes: Sequence[str] = ("rda",), spec: WindowSpec = DEFAULT_WINDOW
) -> dict:
    """Per-epoch figures of a displacement model (``predictor``: float32 [N, 6, T] -> [N, 6]) on a
    flight's evaluation epochs (labels offset-corrected, in the label frame), for every IMU count n
    (averaged over the combinations of n IMUs, as the scalar tables): per-axis RMSE, the vector error's
    RMSE, the planar norm's RMSE against the scalar distance label, and the share of epochs within
    1 sigma per axis; plus per-epoch series of the all-IMU RDA for plots."""
    ids = tuple(sorted(log.imus))
    ew = epoch_windows(log, ids, spec)
    labels = displacement_labels(log, ew.start_s, spec=spec).values
    distance = task_labels(log, ew.start_s, "distance", spec=spec)
    table: dict[str, dict[int, dict[str, float]]] = {}
    series: dict[str, list] = {}
    for mode in modes:
        table[mode] = {}
        for n in range(1, len(ids) + 1):
            rows = []
            for combo in combinations(ids, n):
                keep, x, counts = ew.inputs(mode, combo)
                out = epoch_mixtures(predictor(x), counts) if counts else np.zeros((0, 6))
                rows.append(_figures(out, labels[keep], distance[keep]))
                if mode == "rda" and n == len(ids):
                    series = {
                        "start_s": ew.start_s[keep].tolist(),
                        "label": labels[keep].tolist(),
                        "mean": out[:, :3].tolist(),
                        "sigma": np.exp(0.5 * out[:, 3:]).tolist(),
                    }
            table[mode][n] = {k: _mean(r[k] for r in rows) for k in rows[0]}
            table[mode][n]["combinations"] = len(rows)
    return {"imu_ids": list(ids), "table": table, "series": series}


def _mean(values) -> float | list[float]:
    v = np.array(list(values), np.float64)
    return v.mean(0).tolist() if v.ndim > 1 else float(v.mean())


def _figures(out: np.ndarray, labels: np.ndarray, distance: np.ndarray) -> dict:
    ok = np.all(np.isfinite(labels), axis=1) & np.isfinite(distance)
    err = out[ok, :3] - labels[ok]
    sigma = np.exp(0.5 * out[ok, 3:])
    return {
        "epochs": int(ok.sum()),
        "rmse_axis": [rmse(err[:, j]) for j in range(3)],
        "rmse_vector": rmse(np.hypot(err[:, 0], err[:, 1])),
        "rmse_norm": rmse(np.hypot(out[ok, 0], out[ok, 1]) - distance[ok]),
        "within_1sigma": np.mean(np.abs(err) <= sigma, axis=0).tolist() if ok.any() else [math.nan] * 3,
    }
