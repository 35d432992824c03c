"""A flight in memory: every IMU's samples and the ground truth as numpy arrays, with the flight's metadata.

What ``quadnet.runtime.flightlog.read_flight`` gives from an MCAP log, and what the labels, the scoring and
the trainer's windows are computed from. numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ImuArrays:
    """One IMU's samples, in log-time order. Optional channels are None when no sample carries them
    (NaN rows where only some do)."""

    imu_id: int
    log_time_ns: np.ndarray  # int64 [n]
    sensor_time_us: np.ndarray  # uint32 [n]
    packet_counter: np.ndarray  # uint32 [n]
    acc: np.ndarray  # float64 [n, 3], m/s^2
    gyr: np.ndarray  # float64 [n, 3], deg/s
    euler_deg: np.ndarray | None = None  # float64 [n, 3]
    quat: np.ndarray | None = None  # float64 [n, 4], w x y z
    mag: np.ndarray | None = None  # float64 [n, 3]

    def __len__(self) -> int:
        return int(self.log_time_ns.size)


@dataclass(frozen=True)
class TruthArrays:
    """Ground truth rows in log-time order, float64 [n] each, NaN where a row does not carry the field."""

    log_time_ns: np.ndarray  # int64 [n]
    north_m: np.ndarray
    east_m: np.ndarray
    down_m: np.ndarray
    height_m: np.ndarray
    speed_mps: np.ndarray
    heading_deg: np.ndarray
    roll_deg: np.ndarray
    pitch_deg: np.ndarray
    home_distance_m: np.ndarray
    # From GTExtended.csv (StraightLine flights); NaN elsewhere.
    latitude_deg: np.ndarray
    longitude_deg: np.ndarray
    altitude_msl_m: np.ndarray
    velocity_ned_mps: np.ndarray  # float64 [n, 3]
    source_time_ms: np.ndarray  # float64 [n] (whole ms)

    def __len__(self) -> int:
        return int(self.log_time_ns.size)


@dataclass(frozen=True)
class FlightLog:
    path: Path
    meta: dict[str, Any]  # the `flight` metadata record, JSON values decoded
    imus: dict[int, ImuArrays]  # sorted by IMU id
    truth: TruthArrays | None

    @property
    def folder(self) -> str:
        return str(self.meta.get("folder", ""))

    @property
    def trajectory(self) -> str:
        """horizontal | vertical | straight (the dataset folder), or what the metadata says."""
        return str(self.meta.get("trajectory", self.folder))

    @property
    def name(self) -> str:
        """``horizontal/path_04`` for an imported flight, else the file stem."""
        path = self.meta.get("path")
        if self.folder and isinstance(path, int):
            return f"{self.folder}/path_{path:02d}"
        return self.path.stem

    @property
    def imu_to_truth_offset_s(self) -> float:
        """Positive: an event at truth time tau appears at IMU time tau + offset. 0 when not estimated."""
        return float(self.meta.get("imu_to_truth_offset_s", 0.0))
