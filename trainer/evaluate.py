"""Per-epoch evaluation on a flight's non-overlapping 1 s epochs, exactly as the live runtime forms them.

The epochs, their windows and the RDA/ARA model input are ``quadnet.runtime.core.windows``'
(``epoch_windows``, ``EpochWindows.inputs``), the labels ``quadnet.runtime.core.labels``', the metrics
``quadnet.runtime.core.scoring``'.

Metrics (the paper's Tables 3-8): per-epoch RMSE, max |error| and STD of the error, for every IMU count n,
averaged over all combinations of n IMUs (two IMUs = the mean over the six pairs).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from itertools import combinations
from pathlib import Path

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog
from quadnet.runtime.core.labels import task_labels
from quadnet.runtime.core.scoring import metrics
from quadnet.runtime.core.windows import (
    DEFAULT_WINDOW,
    MODES,
    EpochWindows,
    WindowSpec,
    epoch_outputs,
    epoch_windows,
)
from quadnet.runtime.edge.inference import onnx_session

Predictor = Callable[[np.ndarray], np.ndarray]  # float32 [N, 6, T] -> [N] metres ([N, 6] displacement)
# Offline evaluation runs whole flights in one batch: both cores.
EVAL_THREADS = 2


def as_predictor(session_or_model: object) -> Predictor:
    """An onnxruntime session, an ONNX file path, a torch module, or already a callable on numpy."""
    if isinstance(session_or_model, str | Path):
        session_or_model = onnx_session(session_or_model, EVAL_THREADS)
    if hasattr(session_or_model, "get_inputs") and hasattr(session_or_model, "run"):
        sess = session_or_model
        name = sess.get_inputs()[0].name

        def run_onnx(x: np.ndarray) -> np.ndarray:
            return _rows(np.asarray(sess.run(None, {name: x})[0], np.float32))

        return run_onnx
    if hasattr(session_or_model, "state_dict"):
        import torch

        module = session_or_model.eval()

        def run_torch(x: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return _rows(module(torch.from_numpy(x)).numpy().astype(np.float32))

        return run_torch
    if callable(session_or_model):
        return session_or_model
    raise QuadnetError(f"cannot predict with a {type(session_or_model).__name__}")


def _rows(out: np.ndarray) -> np.ndarray:
    """A scalar model's [N] (or [N, 1]) as [N]; a displacement model's [N, 6] as it is."""
    return out if out.ndim == 2 and out.shape[1] > 1 else out.reshape(-1)


def predict_windows(ew: EpochWindows, predictor: Predictor, mode: str, imu_ids: Sequence[int]) -> tuple:
    """(epoch_start_s, predictions) over the epochs where at least one of ``imu_ids`` is healthy."""
    if mode not in MODES:
        raise QuadnetError(f"unknown mode {mode!r}; choose one of {MODES}")
    keep, x, rows = ew.inputs(mode, imu_ids)
    if not rows:
        return np.zeros(0), np.zeros(0, np.float32)
    return ew.start_s[keep], epoch_outputs(predictor(x), rows)


def predict_epochs(
    flight_log: FlightLog, session_or_model: object, mode: str, imu_ids: Sequence[int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Offline twin of the live runtime: (epoch_start_s [K], predicted delta per epoch [K], metres)."""
    ids = tuple(sorted(flight_log.imus if imu_ids is None else imu_ids))
    ew = epoch_windows(flight_log, ids)
    return predict_windows(ew, as_predictor(session_or_model), mode, ids)


def mean_metrics(items: list[dict[str, float]]) -> dict[str, float]:
    out = {k: float(np.mean([m[k] for m in items])) for k in ("rmse", "max", "std")}
    out["epochs"] = round(np.mean([m["epochs"] for m in items]))
    out["combinations"] = len(items)
    return out


def evaluate_flight(
    log: FlightLog,
    session_or_model: object,
    task: str,
    imu_ids: Sequence[int] | None = None,
    correct_offset: bool = True,
    modes: Sequence[str] = MODES,
    spec: WindowSpec = DEFAULT_WINDOW,
) -> dict:
    """{mode: {n_imus: averaged metrics}} plus per-epoch series for plots (all IMUs RDA, first IMU), on the
    epochs of the window ``spec`` the model eats."""
    predictor = as_predictor(session_or_model)
    ids = tuple(sorted(log.imus if imu_ids is None else imu_ids))
    ew = epoch_windows(log, ids, spec)
    label = task_labels(log, ew.start_s, task, correct_offset, spec)
    by_start = dict(zip(np.round(ew.start_s, 9), label, strict=True))
    table: dict[str, dict[int, dict[str, float]]] = {}
    for mode in modes:
        table[mode] = {}
        for n in range(1, len(ids) + 1):
            rows = []
            for combo in combinations(ids, n):
                starts, pred = predict_windows(ew, predictor, mode, combo)
                truth = np.array([by_start[s] for s in np.round(starts, 9)])
                rows.append(metrics(pred, truth, skip_missing=True).row())
            table[mode][n] = mean_metrics(rows)
    starts, pred_all = predict_windows(ew, predictor, "rda", ids)
    _, pred_one = predict_windows(ew, predictor, "rda", ids[:1])
    series = {"start_s": ew.start_s, "truth": label, "rda_all": pred_all, f"imu{ids[0]}": pred_one}
    return {"imu_ids": list(ids), "table": table, "series": series}


def decimated(log: FlightLog, factor: int = 2, mean: bool = True) -> FlightLog:
    """The flight as a slower stream delivers it (factor 2: the 60 Hz of a live Xsens DOT BLE link).

    ``mean``: each block of ``factor`` samples becomes its mean at the block's mean time (the yaw's as an
    angle), as a sensor that integrates its fast internal samples outputs; otherwise every ``factor``-th
    sample (plain decimation, the worst case: vibration aliases). The runtime's windows then interpolate
    back onto the model's grid."""
    import dataclasses

    if factor < 1:
        raise QuadnetError(f"decimation factor must be >= 1, got {factor}")

    def cut(imu):
        n = (len(imu) // factor) * factor
        changes = {}
        for f in dataclasses.fields(imu):
            v = getattr(imu, f.name)
            if not isinstance(v, np.ndarray):
                continue
            if not mean or f.name in ("packet_counter", "log_time_ns"):
                changes[f.name] = v[:n:factor]
            elif f.name == "sensor_time_us":
                block = v[:n].astype(np.int64).reshape(-1, factor)
                changes[f.name] = np.rint(block.mean(1)).astype(v.dtype)
            elif f.name == "euler_deg":  # angles: the yaw's mean as an angle (179 and -179 average to 180)
                block = v[:n].reshape(-1, factor, 3)
                yaw = np.radians(block[..., 2])
                changes[f.name] = np.concatenate(
                    [
                        block[..., :2].mean(1),
                        np.degrees(np.arctan2(np.sin(yaw).mean(1), np.cos(yaw).mean(1)))[:, None],
                    ],
                    axis=1,
                )
            else:
                changes[f.name] = v[:n].reshape(-1, factor, *v.shape[1:]).mean(1)
        return dataclasses.replace(imu, **changes)

    return dataclasses.replace(log, imus={k: cut(v) for k, v in log.imus.items()})
