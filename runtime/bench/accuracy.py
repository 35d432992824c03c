"""int8 next to float32: per-epoch RMSE against the truth labels on each trajectory's test flight, RDA on
all IMUs (the offline runner, the same pipeline as the service)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from quadnet.runtime.bench.plan import TEST_FLIGHTS, flight_name
from quadnet.runtime.core.errors import QuadnetError


def int8_accuracy(models_dir: Path, say: Callable[[str], None]) -> dict:
    from quadnet.runtime.edge.runner import run_log_detailed, summarize

    out: dict = {}
    for trajectory, flight in TEST_FLIGHTS.items():
        row: dict = {}
        for precision in ("float32", "int8"):
            try:
                summary = summarize(flight, run_log_detailed(flight, models_dir, "rda", precision=precision))
            except QuadnetError as exc:
                row[precision] = {"skipped": str(exc)}
                continue
            row[precision] = {
                "distance_rmse_m": summary.distance_rmse_m,
                "height_rmse_m": summary.height_rmse_m,
                "final_error_m": summary.final_error_m,
                "epochs": summary.labelled_epochs,
            }
        f32, i8 = row.get("float32", {}), row.get("int8", {})
        if "distance_rmse_m" in i8 and "distance_rmse_m" in f32:
            row["distance_rmse_change_m"] = i8["distance_rmse_m"] - f32["distance_rmse_m"]
            if f32["height_rmse_m"] is not None:
                row["height_rmse_change_m"] = i8["height_rmse_m"] - f32["height_rmse_m"]
            say(
                f"int8 accuracy {flight_name(flight)}: distance RMSE float32 {f32['distance_rmse_m']:.3f} m, "
                f"int8 {i8['distance_rmse_m']:.3f} m"
            )
        out[flight_name(flight)] = {"trajectory": trajectory, "imus": "all (RDA)", **row}
    return out
