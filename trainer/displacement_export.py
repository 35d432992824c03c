"""A displacement run -> ``models/any_displacement.onnx`` (+ its streaming pair and int8 copy) and their
manifest entries, as ``quadnet.trainer.export`` does for the scalar runs.

Input ``imu`` float32 [N, 6, 120] raw SI; output ``displacement`` float32 [N, 6]: forward, left, up (m) in
the label frame (``quadnet.runtime.core.labels.DISPLACEMENT_FRAME``, written into the entry) and their
log-variances (ln m^2), the members' mixture. Checked against torch on real windows of the training
flights (whole graph, streaming pair, int8 on the test flights), then stamped with the entry's contract.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from quadnet.runtime.core.labels import DISPLACEMENT
from quadnet.runtime.core.manifest import ANY_TRAJECTORY, DISPLACEMENT_OUTPUT, ModelEntry, model_name
from quadnet.runtime.core.windows import WindowSpec
from quadnet.runtime.edge.sessions import onnx_session
from quadnet.trainer.contract import stamp_entry
from quadnet.trainer.export import (
    export_onnx,
    export_streaming,
    file_ref,
    int8_entry,
    onnx_vs_torch,
    quantize_int8,
    sampled_rows,
)
from quadnet.trainer.splits import flight_file


def calibration_windows(
    split_train: dict[str, tuple[int, ...]], flights_dir: Path, spec: WindowSpec, n: int, seed: int = 0
) -> np.ndarray:
    """Real windows of the training flights of every folder (single IMUs and all-IMU averages)."""
    paths = [flight_file(flights_dir, folder, p) for folder, ps in split_train.items() for p in ps]
    return sampled_rows(paths, spec, n, seed)


def export_displacement_run(
    run_dir: Path, models_dir: Path, flights_dir: Path, int8: bool, command: str, calib_windows: int = 512
) -> list[ModelEntry]:
    from quadnet.runtime.flightlog import read_flight
    from quadnet.trainer.displacement import evaluate_displacement
    from quadnet.trainer.displacement_run import RUN, load_displacement_run
    from quadnet.trainer.evaluate import as_predictor

    model, s = load_displacement_run(run_dir)
    trained_by = s.command or f"trainer reproduce --only {DISPLACEMENT} ({RUN})"
    command = trained_by if command == trained_by else f"{trained_by} && {command}"
    spec = s.window
    name = model_name(ANY_TRAJECTORY, DISPLACEMENT, "float32")
    onnx_path = export_onnx(model, Path(models_dir) / f"{name.replace('-', '_')}.onnx", DISPLACEMENT_OUTPUT)
    calib = calibration_windows(s.split.train, flights_dir, spec, calib_windows)
    metrics = {**s.manifest_metrics(), "onnx_vs_torch_max_rel": onnx_vs_torch(model, onnx_path, calib)}
    entry = ModelEntry(
        name=name,
        model=file_ref(onnx_path),
        task=DISPLACEMENT,
        trajectory=ANY_TRAJECTORY,
        precision="float32",
        sample_rate_hz=spec.sample_rate_hz,
        window_samples=spec.window_samples,
        output_name=DISPLACEMENT_OUTPUT,
        split=s.manifest_split(),
        metrics=metrics,
        command=command,
        config=s.settings.config,
        streaming=export_streaming(model, onnx_path, calib, DISPLACEMENT_OUTPUT),
        commit=s.commit,
    )
    entries = [entry]
    if int8:
        q_name = model_name(ANY_TRAJECTORY, DISPLACEMENT, "int8")
        q_path = quantize_int8(onnx_path, Path(models_dir) / f"{q_name.replace('-', '_')}.onnx", calib)
        q_metrics = {}
        predictor = as_predictor(onnx_session(q_path, 2))
        for folder, paths in s.split.test.items():
            for p in paths:
                log = read_flight(flight_file(flights_dir, folder, p))
                rda = evaluate_displacement(log, predictor, spec=spec)["table"]["rda"]
                m = rda[max(rda)]
                q_metrics[log.name] = {
                    "rmse_vector_m": round(m["rmse_vector"], 4),
                    "float32_rmse_vector_m": metrics[log.name]["rmse_vector_m"],
                    "within_1sigma": [round(v, 3) for v in m["within_1sigma"]],
                }
        entries.append(int8_entry(entry, q_name, q_path, q_metrics))
    return [stamp_entry(models_dir, e, calib) for e in entries]
