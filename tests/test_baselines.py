"""Epoch labels and baselines (quadnet.runtime.core.labels, quadnet.trainer.baselines, .strapdown) on the real
logs in data/flights."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog
from quadnet.runtime.core.labels import epoch_labels
from quadnet.runtime.core.scoring import metrics
from quadnet.runtime.flightlog import read_flight
from quadnet.trainer.baselines import (
    QdrParams,
    constant_baseline,
    find_peaks,
    qdr_calibrate,
    qdr_predict,
    weinberg_features,
)
from quadnet.trainer.strapdown import ins_table, strapdown_ins

FLIGHTS = Path(__file__).resolve().parents[1] / "data" / "flights"
TINY_GRID = {"smooth_s": (0.1, 0.25), "min_peak_distance_s": (0.8, 1.6), "min_height_mps2": (0.0,)}


@functools.cache
def flight(folder: str, path: int) -> FlightLog:
    return read_flight(FLIGHTS / folder / f"path_{path:02d}.mcap")


def folder_flights(folder: str) -> dict[int, FlightLog]:
    files = sorted((FLIGHTS / folder).glob("path_*.mcap"))
    assert files, f"no flight logs in {FLIGHTS / folder}: run `trainer import-dataset` first"
    return {int(f.stem.split("_")[1]): flight(folder, int(f.stem.split("_")[1])) for f in files}


def row_labels(log: FlightLog) -> np.ndarray:
    """DATA.md: epoch k spans GT rows 10k..10k+10, so the uncorrected label is a difference of two rows."""
    tr = log.truth
    k = np.arange((len(tr) - 1) // 10)
    return np.hypot(tr.north_m[10 * k + 10] - tr.north_m[10 * k], tr.east_m[10 * k + 10] - tr.east_m[10 * k])


def test_epoch_labels_without_correction_are_the_truth_rows_of_each_second():
    log = flight("horizontal", 4)
    labels = epoch_labels(log, offset_correction=False)
    assert len(labels) == 40  # the paper's 40 test epochs
    assert labels.offset_s == 0.0
    np.testing.assert_array_equal(labels.epoch, np.arange(40))
    np.testing.assert_allclose(labels.start_s, np.arange(40.0))
    np.testing.assert_allclose(labels.distance_m, row_labels(log)[:40], atol=1e-9)
    height = log.truth.height_m
    np.testing.assert_allclose(labels.task("height"), height[10:401:10] - height[0:391:10], atol=1e-9)


@pytest.mark.parametrize(("path", "dropped"), [(1, "first"), (22, "last")])
def test_epoch_labels_shift_the_truth_by_the_offset(path: int, dropped: str):
    log = flight("horizontal", path)
    offset = log.imu_to_truth_offset_s
    assert abs(offset) > 0.5  # DATA.md: +0.66 s on path 1, -0.65 s on paths 22-27
    plain = epoch_labels(log, offset_correction=False)
    shifted = epoch_labels(log, offset_correction=True)
    assert shifted.offset_s == offset
    # the epoch whose label would need truth before its start (offset > 0) or after its end (< 0) is left out
    expected = plain.epoch[1:] if dropped == "first" else plain.epoch[:-1]
    np.testing.assert_array_equal(shifted.epoch, expected)
    assert shifted.distance_m.shape == shifted.height_m.shape == shifted.start_s.shape == (len(expected),)
    # an IMU window [k, k+1] is labelled with the truth at [k - offset, k + 1 - offset] (IMU lags truth)
    t = np.asarray(log.truth.log_time_ns) / 1e9  # imported logs: the IMU clock starts at 0
    assert min(int(imu.sensor_time_us[0]) for imu in log.imus.values()) == 0
    k = shifted.epoch.astype(float)
    north = np.interp(k + 1 - offset, t, log.truth.north_m) - np.interp(k - offset, t, log.truth.north_m)
    east = np.interp(k + 1 - offset, t, log.truth.east_m) - np.interp(k - offset, t, log.truth.east_m)
    np.testing.assert_allclose(shifted.distance_m, np.hypot(north, east), atol=1e-9)
    common = np.isin(plain.epoch, shifted.epoch)
    rms_change = np.sqrt(np.mean((plain.distance_m[common] - shifted.distance_m) ** 2))
    assert rms_change > 0.3  # DATA.md: a 0.4-0.65 s offset moves the labels by 0.4-1.0 m RMS


def test_metrics_of_known_errors():
    m = metrics(np.array([1.0, 2.0, 3.0]), np.array([1.0, 1.0, 1.0]))
    assert m.rmse_m == pytest.approx(np.sqrt(5 / 3))
    assert (m.max_error_m, m.bias_m, m.epochs) == (2.0, 1.0, 3)
    assert m.std_m == pytest.approx(np.std([0.0, 1.0, 2.0]))
    with pytest.raises(QuadnetError):
        metrics(np.array([1.0, np.nan]), np.array([1.0, 1.0]))
    with pytest.raises(QuadnetError):
        metrics(np.array([1.0]), np.array([1.0, 1.0]))


def test_constant_baseline_reproduces_the_data_md_figures():
    # DATA.md: 0.95 m (Horizontal 4), 1.92 m and height 1.17 m (Vertical 9), made before some flights were
    # withheld, which moves the training mean (Vertical 9's 1.92 m implies 4.34 m; the flights here give
    # 4.22 m): hence 0.08 m of tolerance. The figures match the uncorrected labels, as the paper's.
    tolerance_m = 0.08
    for folder, test, task, reference in [
        ("horizontal", 4, "distance", 0.95),
        ("vertical", 9, "distance", 1.92),
        ("vertical", 9, "height", 1.17),
    ]:
        flights = folder_flights(folder)
        train = [f for n, f in flights.items() if n != test]
        result = constant_baseline(train, flights[test], task, offset_correction=False)
        assert abs(result.metrics.rmse_m - reference) < tolerance_m, (folder, task, result.metrics)
        assert np.ptp(result.pred_m) == 0.0
        assert result.metrics.epochs == (40 if folder == "horizontal" else 31)


def test_weinberg_features_of_a_clean_periodic_signal():
    rate_hz, period_s, amplitude = 120.0, 2.0, 3.0
    t = np.arange(10 * 120) / rate_hz
    mag = 9.8 + amplitude * np.cos(2 * np.pi * t / period_s + 0.3)
    peaks = find_peaks(mag, min_distance=60, min_height=0.0)
    np.testing.assert_allclose(np.diff(peaks), period_s * rate_hz, atol=1)
    term = (2 * amplitude) ** 0.25
    spread = weinberg_features(mag, 120, QdrParams(0.0, 1.0, spread=True), rate_hz)
    np.testing.assert_allclose(spread, term / period_s, rtol=2e-3)  # half a cycle in every 1 s epoch
    counted = weinberg_features(mag, 120, QdrParams(0.0, 1.0, spread=False), rate_hz)
    assert counted.sum() == pytest.approx((len(peaks) - 1) * term, rel=1e-3)
    # whole cycles, each credited to the epoch of its closing peak
    assert set(np.round(counted / term, 3)) == {0.0, 1.0}


def test_qdr_gain_reproduces_the_training_mean_distance():
    train = [flight("horizontal", n) for n in (2, 3, 5, 6)]
    for imu_ids in [(1,), (1, 2)]:
        model = qdr_calibrate(train, imu_ids, grid=TINY_GRID)
        assert model.trajectory == "horizontal" and model.imu_ids == imu_ids and model.gain_m > 0
        preds = [qdr_predict(model, f) for f in train]
        pred = np.concatenate([p.pred_m for p in preds])
        truth = np.concatenate([p.truth_m for p in preds])
        assert np.all(np.isfinite(pred)) and np.all(pred >= 0)
        assert pred.mean() == pytest.approx(truth.mean(), rel=1e-9)
        assert model.train_rmse_m == pytest.approx(metrics(pred, truth).rmse_m, rel=1e-9)
        assert model.train_epochs == truth.size
    test = qdr_predict(model, flight("horizontal", 4))
    assert test.metrics.epochs == len(epoch_labels(flight("horizontal", 4), True, (1, 2)))
    assert np.isfinite(test.metrics.rmse_m)


def test_qdr_calibration_refuses_mixed_trajectories_and_missing_imus():
    with pytest.raises(QuadnetError, match="per trajectory"):
        qdr_calibrate([flight("horizontal", 2), flight("vertical", 2)], (1,), grid=TINY_GRID)
    with pytest.raises(QuadnetError, match="no training flight"):
        qdr_calibrate([flight("vertical", 21)], (2,), grid=TINY_GRID)


def test_strapdown_ins_on_a_straight_flight():
    log = flight("straight", 3)
    one = strapdown_ins(log, (1,))
    assert one.imu_ids == (1,) and one.lags_samples == {1: 0}
    assert np.all(np.isfinite(one.position_ned_m)) and one.position_ned_m.shape == one.truth_ned_m.shape
    assert one.error_m[0] < 1e-9  # starts on the truth
    quarter = len(one.error_m) // 4
    assert one.error_m[:quarter].mean() < 2.0  # the initial alignment follows the truth at first...
    assert one.error_m[-quarter:].mean() > 5 * one.error_m[:quarter].mean()  # ...then it drifts away
    assert one.final_error_m > 10.0
    four = strapdown_ins(log, (1, 2, 3, 4))
    # DATA.md: in StraightLine the files are offset by 4-13 samples; the gyro correlation finds them
    assert all(1 <= four.lags_samples[k] <= 15 for k in (2, 3, 4)), four.lags_samples
    assert np.max(np.linalg.norm(four.position_ned_m - one.position_ned_m, axis=1)) > 1.0
    assert four.rmse_m != pytest.approx(one.rmse_m, abs=0.1)


def test_ins_table_of_two_straight_flights():
    table = ins_table([flight("straight", 2), flight("straight", 3)])
    assert [r.flight for r in table.rows] == ["straight/path_02", "straight/path_03"]
    for row in table.rows:
        assert sorted(row.single_rmse_m) == [1, 2, 3, 4] and np.isfinite(row.averaged_rmse_m)
    assert table.mean_single_m == pytest.approx(np.mean([r.single_rmse_m[1] for r in table.rows]))
    assert table.mean_averaged_m != pytest.approx(table.mean_single_m, abs=0.1)
