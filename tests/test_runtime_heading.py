"""quadnet.runtime.core.heading: circular means across the +-180 wrap, per-sensor offsets, and the imufusion
AHRS."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadnet.runtime.core.heading import (
    AhrsHeading,
    SensorHeading,
    circular_mean_deg,
    wrap_deg,
    yaw_from_quat_deg,
    yaw_sums,
)


def epoch(heading: SensorHeading, yaw_by_imu: dict[int, np.ndarray]) -> float:
    return heading.epoch({i: yaw_sums(y) for i, y in yaw_by_imu.items()})


def test_circular_mean_across_the_wrap() -> None:
    assert abs(abs(circular_mean_deg([179.0, -179.0])) - 180.0) < 1e-9
    assert abs(circular_mean_deg([350.0, 10.0])) < 1e-9
    assert circular_mean_deg([170.0, -170.0, np.nan]) == pytest.approx(180.0) or circular_mean_deg(
        [170.0, -170.0]
    ) == pytest.approx(-180.0)
    assert math.isnan(circular_mean_deg([]))
    assert math.isnan(circular_mean_deg([0.0, 180.0]))  # opposite directions: no mean
    assert wrap_deg(-30.0) == 330.0 and wrap_deg(725.0) == 5.0


def test_yaw_from_quaternion() -> None:
    half = math.radians(30.0) / 2
    assert yaw_from_quat_deg(math.cos(half), 0.0, 0.0, math.sin(half)) == pytest.approx(30.0)


def test_sensor_offsets_are_removed_and_the_sensors_combined_circularly() -> None:
    """Two sensors whose own yaw references differ by 40 deg, one sitting right on the +-180 wrap: a raw
    average of their yaws would be meaningless, the relative heading must be -(yaw change)."""
    heading = SensorHeading()
    base = {1: 175.0, 2: -145.0}
    first = epoch(heading, {i: np.full(10, b) for i, b in base.items()})
    assert first == pytest.approx(0.0, abs=1e-9)
    assert heading.reference_deg == pytest.approx(circular_mean_deg([90 - 175.0, 90 + 145.0]))
    for turn in (10.0, 20.0, -50.0):  # ENU yaw grows counter-clockwise: the NED heading falls
        yaws = {i: np.linspace(b + turn - 1, b + turn + 1, 11) for i, b in base.items()}
        assert epoch(heading, yaws) == pytest.approx(-turn, abs=1e-6)


def test_a_late_sensor_starts_at_the_others_heading() -> None:
    heading = SensorHeading()
    epoch(heading, {1: np.full(5, 0.0)})
    assert epoch(heading, {1: np.full(5, -30.0)}) == pytest.approx(30.0)
    # Sensor 2 appears with its own, unrelated yaw reference: it must not pull the mean to zero.
    assert epoch(heading, {1: np.full(5, -30.0), 2: np.full(5, 100.0)}) == pytest.approx(30.0)
    assert epoch(heading, {1: np.full(5, -40.0), 2: np.full(5, 90.0)}) == pytest.approx(40.0)


def test_sums_built_while_the_window_fills_are_the_windows_sums() -> None:
    """The streaming path's sums (a window's first samples, then the last few added one by one) give the
    heading of the whole window: across the wrap, with NaN yaws, a sensor without any."""
    rng = np.random.default_rng(4)
    a, b = SensorHeading(), SensorHeading()
    starts = {1: 179.0, 2: -120.0, 3: 10.0}
    for h in (a, b):
        epoch(h, {i: np.full(5, y0) for i, y0 in starts.items()})  # sets each sensor's start yaw
    for _ in range(20):
        yaws = {i: y0 + rng.normal(0, 40) + rng.normal(0, 2, 121) for i, y0 in starts.items()}
        yaws[1] = (yaws[1] + 180.0) % 360.0 - 180.0  # wrapped like a sensor's output
        yaws[2][rng.integers(0, 121, 10)] = np.nan
        yaws[3][:] = np.nan if rng.random() < 0.2 else yaws[3]
        built = {i: yaw_sums(y[:-2]).extend([float(v) for v in y[-2:]]) for i, y in yaws.items()}
        for i, y in yaws.items():
            whole = yaw_sums(y)
            assert built[i].n == whole.n
            assert (built[i].sin, built[i].cos) == pytest.approx((whole.sin, whole.cos), abs=1e-9)
        got, expected = a.epoch(built), epoch(b, yaws)
        assert got == pytest.approx(expected, abs=1e-9) or (math.isnan(got) and math.isnan(expected))


def test_no_orientation_gives_nan() -> None:
    assert math.isnan(epoch(SensorHeading(), {1: np.full(5, np.nan)}))


def test_ahrs_follows_a_turn_about_the_vertical() -> None:
    """Gyro z +10 deg/s for 3 s, level: the AHRS yaw turns counter-clockwise, the heading by -30 deg."""
    rate = 120.0
    ahrs = AhrsHeading(rate)
    n = int(3 * rate)
    t_s = np.arange(n + 1) / rate
    values = np.zeros((n + 1, 6))
    values[:, 2] = 9.80665
    values[1:, 5] = 10.0
    yaw = ahrs.advance(1, t_s, values)
    assert yaw[-1] - yaw[0] == pytest.approx(30.0, abs=0.5)
    assert ahrs.epoch({1: yaw[:1]}) == pytest.approx(0.0)
    assert ahrs.epoch({1: yaw[-1:]}) == pytest.approx(-30.0, abs=0.5)
