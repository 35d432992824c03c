"""What the runtime did, apart from what it estimated: counters, latency stages, and the one structured
record of a run that the benchmark, the tests and a user's tooling read (``runtime --diagnostics FILE``).

The record (JSON, ``SCHEMA``):

    {"schema": "quadnet.runtime.diagnostics/1", "counters": {imu_samples, truth_samples, malformed, ...},
     "dropped": {reason: count}, "fleet": {unroutable, too_many_drones, drones_evicted}, "drones": N,
 "received": N, "behind_batches": N, "unprocessed": N,
     "stages_p50_ms": {close, batch, models, heading_position, publish}, "batches": N,
     "latency_ms": {"p50", "p99", "max", "epochs"}, "signal": "SIGINT" | null}

It is written once at exit (atomically: a reader never sees half a file) and its counters also close the
run's stderr in one line, for a person.
"""

from __future__ import annotations

import json
import os
import statistics
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.runtime.core.errors import QuadnetError

SCHEMA = "quadnet.runtime.diagnostics/1"
DROP_REASONS = (
    "oversize",
    "malformed",
    "out_of_range",
    "non_finite",
    "unknown_imu_id",
    "duplicate",
    "out_of_order",
    "clock_jump",
    "truth_excess",
)
# An epoch's latency, stage by stage: last sample's publish -> its window closed (Zenoh in, decoding the
# batch up to it, the windows) -> the rest of the batch -> models -> heading and dead reckoning -> encoded
# and handed to Zenoh. The subscriber's hop comes after.
STAGES = ("close", "batch", "models", "heading_position", "publish")


@dataclass
class Counters:
    """One drone's counters (a fleet adds them up). Drop reasons as in ``DROP_REASONS``."""

    imu_samples: int = 0  # accepted into the ring buffers
    truth_samples: int = 0
    oversize: int = 0  # payload past the size limit, not parsed
    malformed: int = 0  # does not parse, lacks a field, another IMU or drone than its key
    out_of_range: int = 0  # a value no sensor gives (past full scale, a timestamp past 2^63, a fix too far)
    non_finite: int = 0
    unknown_imu_id: int = 0  # an IMU id past the configured count
    duplicate: int = 0
    out_of_order: int = 0
    clock_jump: int = 0  # samples of a clock jump that the IMU's next samples did not confirm
    # fixes past what a GNSS gives: closer than min_truth_interval_s on the IMU clock, or past the
    # max_pending_truth held before the first IMU sample (the oldest go)
    truth_excess: int = 0
    clock_rebased: int = 0  # confirmed jumps that re-based an IMU onto the others' clock
    epochs_skipped: int = 0  # epochs a clock jump left without data, skipped at once
    epochs: int = 0  # closed epochs, with or without an estimate
    estimates: int = 0
    epochs_without_imu: int = 0  # closed with no IMU covering the window: no estimate
    streamed_epochs: int = 0  # epochs finished by the models' close graphs (most of the inference ahead)
    imus_left_out: int = 0  # (epoch, IMU) pairs where a known IMU did not contribute
    imus_disagreeing: int = 0  # of which its window disagreed with the others' (clock, rate)
    imus_drifting: int = 0  # (epoch, IMU) pairs flagged: its clock drifts against the others' (still used)
    # The navigation filter's GNSS fixes (quadnet.runtime.edge.navigation.gnss): fused, rejected by its
    # innovation gate, stale (too late, too far ahead or over the buffer), and resets on rejected fixes that
    # agreed.
    gnss_fused: int = 0
    gnss_rejected: int = 0
    gnss_stale: int = 0
    gnss_resets: int = 0

    def dropped(self) -> dict[str, int]:
        return {reason: getattr(self, reason) for reason in DROP_REASONS}

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def add(self, other: Counters) -> None:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


def total(counters: Iterable[Counters]) -> Counters:
    out = Counters()
    for c in counters:
        out.add(c)
    return out


def stages_p50_ms(rows: Iterable[tuple[float, ...]]) -> dict[str, float]:
    """The p50 of each stage over the batches that closed epochs."""
    rows = list(rows)
    if not rows:
        return {}
    columns = list(zip(*rows, strict=True))
    return {name: statistics.median(c) for name, c in zip(STAGES, columns, strict=True)}


def latency_summary(latency_ms: Iterable[float]) -> dict[str, float]:
    lat = np.asarray(list(latency_ms), np.float64)
    if lat.size == 0:
        return {}
    return {
        "p50": float(np.percentile(lat, 50)),
        "p99": float(np.percentile(lat, 99)),
        "max": float(lat.max()),
        "epochs": int(lat.size),
    }


def record(
    counters: Counters,
    fleet: Mapping[str, int],
    drones: int,
    received: int,
    behind_batches: int,
    unprocessed: int,
    stages: Iterable[tuple[float, ...]],
    latency_ms: Iterable[float],
    signal: str | None,
) -> dict[str, Any]:
    stage_rows = list(stages)
    return {
        "schema": SCHEMA,
        "counters": counters.as_dict(),
        "dropped": counters.dropped(),
        "fleet": dict(fleet),
        "drones": drones,
        "received": received,
        "behind_batches": behind_batches,
        "unprocessed": unprocessed,
        "stages_p50_ms": stages_p50_ms(stage_rows),
        "batches": len(stage_rows),
        "latency_ms": latency_summary(latency_ms),
        "signal": signal,
    }


def counters_line(rec: Mapping[str, Any]) -> str:
    values = {**rec["counters"], "drones": rec["drones"], "received": rec["received"]}
    values["behind_batches"] = rec["behind_batches"]
    return " ".join(f"{k}={v}" for k, v in values.items())


def stages_line(rec: Mapping[str, Any]) -> str | None:
    stages = rec["stages_p50_ms"]
    if not stages:
        return None
    parts = " ".join(f"{name}={value:.3f}" for name, value in stages.items())
    return f"latency stages p50 ms: {parts} batches={rec['batches']}"


def check_record_path(path: Path) -> None:
    """Before anything runs: the record can go there (else the run would fail only at its end)."""
    path = Path(path)
    if path.is_dir():
        raise QuadnetError(f"--diagnostics {path} is a directory; give a file name, e.g. {path / 'run.json'}")
    parent = path.resolve().parent
    if not parent.is_dir():
        raise QuadnetError(f"--diagnostics {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK):
        raise QuadnetError(f"--diagnostics {path}: cannot write in {parent}")


def write_record(path: Path, rec: Mapping[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(rec, indent=1) + "\n")
        os.replace(tmp, path)
    except OSError as exc:
        raise QuadnetError(f"cannot write the diagnostics record {path}: {exc.strerror}") from exc


def read_record(path: Path) -> dict[str, Any]:
    """A diagnostics record written by a runtime (the benchmark's and the tests' reader)."""
    try:
        rec = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise QuadnetError(f"no readable diagnostics record at {path} ({exc})") from exc
    if not isinstance(rec, dict) or rec.get("schema") != SCHEMA:
        raise QuadnetError(f"{path} is not a {SCHEMA} record")
    return rec
