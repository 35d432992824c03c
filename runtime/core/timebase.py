"""The common time base: each sensor's own clock, unwrapped, in seconds from the flight's origin.

Each Xsens DOT stamps its samples with ``SampleTimeFine`` (microseconds, a uint32 that wraps every 71.6
min). Sensors that were synchronised share this clock, so it aligns the IMUs on sample time, whatever order
or delay their packets arrive with. Inside a flight, times are seconds from the origin: the earliest
unwrapped sample time of any IMU, every IMU unwrapped on the branch of the lowest id's first sample so that
sensors on either side of a wrap stay aligned.

The truth (GNSS) is placed on the same base: in an imported flight its log time is flight time on the
sensor clock; in a recording (``recorded_by`` in the metadata) log time is arrival, and a fix sits at the
latest IMU sample that arrived before it, as the live tracker places it.
"""

from __future__ import annotations

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog

WRAP_US = 1 << 32
HALF_WRAP_US = 1 << 31


def unwrap_us(sensor_time_us: np.ndarray, reference_us: int | None = None) -> np.ndarray:
    """Unwrap a uint32 microsecond counter into int64, monotonic across wraps.

    The first sample is placed on the branch nearest ``reference_us`` (another sensor's unwrapped clock),
    so that sensors whose counters sit on either side of a wrap stay aligned.
    """
    raw = np.asarray(sensor_time_us, dtype=np.int64)
    if raw.size == 0:
        return raw
    step = np.diff(raw)
    step = (step + HALF_WRAP_US) % WRAP_US - HALF_WRAP_US  # each step taken as the shortest signed one
    out = np.empty_like(raw)
    out[0] = raw[0] if reference_us is None else nearest_branch_us(int(raw[0]), reference_us)
    np.cumsum(step, out=out[1:])
    out[1:] += out[0]
    return out


def nearest_branch_us(raw_us: int, reference_us: int) -> int:
    """The unwrapped value of counter reading ``raw_us`` closest to ``reference_us``."""
    return reference_us + ((raw_us - reference_us + HALF_WRAP_US) % WRAP_US - HALF_WRAP_US)


def imu_clocks_us(flight: FlightLog) -> dict[int, np.ndarray]:
    """Each IMU's unwrapped sensor clock (int64 us), all on the branch of the lowest id's first sample."""
    clocks: dict[int, np.ndarray] = {}
    reference: int | None = None
    for imu_id in sorted(flight.imus):
        us = unwrap_us(flight.imus[imu_id].sensor_time_us, reference)
        if us.size and reference is None:
            reference = int(us[0])
        clocks[imu_id] = us
    if reference is None:
        raise QuadnetError(f"{flight.path}: the flight log holds no IMU sample")
    return clocks


def origin_us(clocks: dict[int, np.ndarray]) -> int:
    """The flight's origin: the earliest unwrapped sample time of any IMU."""
    return min(int(us[0]) for us in clocks.values() if us.size)


def imu_times_s(flight: FlightLog) -> dict[int, np.ndarray]:
    """IMU id -> sample times in seconds on the common time base."""
    clocks = imu_clocks_us(flight)
    origin = origin_us(clocks)
    return {k: (us - origin) / 1e6 for k, us in clocks.items()}


def truth_times_s(flight: FlightLog) -> np.ndarray:
    """Truth sample times on the common time base (see the module's docstring for recordings)."""
    if flight.truth is None or len(flight.truth) == 0:
        raise QuadnetError(f"{flight.path}: the flight log has no ground truth")
    clocks = imu_clocks_us(flight)
    origin = origin_us(clocks)
    truth_log_ns = np.asarray(flight.truth.log_time_ns, np.int64)
    if "recorded_by" not in flight.meta:
        return truth_log_ns / 1e9 - origin / 1e6
    ids = [i for i in clocks if clocks[i].size]
    log_ns = np.concatenate([flight.imus[i].log_time_ns for i in ids])
    t_s = np.concatenate([(clocks[i] - origin) / 1e6 for i in ids])
    order = np.argsort(log_ns, kind="stable")
    leader = np.maximum.accumulate(t_s[order])
    idx = np.searchsorted(log_ns[order], truth_log_ns, side="right") - 1
    return np.where(idx >= 0, leader[np.maximum(idx, 0)], 0.0)


def truth_sensor_time_us(log_time_ns: int, imu_to_truth_offset_s: float) -> int:
    """An imported flight's truth fix on the IMUs' sensor clock (its log time is that clock), the flight's
    IMU-to-truth offset applied: what a replay stamps on it, and what the offline runner places it at."""
    return (log_time_ns // 1000 + round(imu_to_truth_offset_s * 1e6)) % WRAP_US
