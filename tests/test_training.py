"""Training windows, labels and offset correction, augmentation, splits, determinism, on real logs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.timebase import imu_times_s
from quadnet.runtime.core.windows import channel_values, imu_window
from quadnet.runtime.flightlog import read_flight
from quadnet.trainer.recipe import TrainSettings
from quadnet.trainer.samples import SampleSettings, flight_paths, flight_windows, task_labels
from quadnet.trainer.splits import EXPERIMENTS, split_flights
from quadnet.trainer.training import subset_mask, train

FLIGHTS = Path(__file__).resolve().parents[1] / "data" / "flights"
TINY = TrainSettings(config="tiny", max_epochs=2, patience=2, batch_size=256)
FEW = SampleSettings(stride_samples=30)


@pytest.fixture(scope="module")
def path01():
    # Horizontal path 1: the largest IMU-to-truth offset of the dataset (about +0.69 s).
    return read_flight(FLIGHTS / "horizontal" / "path_01.mcap")


@pytest.fixture(scope="module")
def few_flights():
    return [
        flight_windows(read_flight(FLIGHTS / "horizontal" / f"path_{p:02d}.mcap"), FEW) for p in (1, 2, 3)
    ]


def test_offset_correction_shifts_labels_by_the_flight_offset(path01):
    offset = path01.imu_to_truth_offset_s
    assert offset > 0.5
    starts = np.arange(2.0, 15.0, 0.25)
    corrected = task_labels(path01, starts, "distance", correct_offset=True)
    # A corrected label of the window at s is the uncorrected label of the window at s - offset ...
    shifted = task_labels(path01, starts - offset, "distance", correct_offset=False)
    np.testing.assert_allclose(corrected, shifted, rtol=0, atol=1e-9)
    # ... and different enough from the uncorrected one to matter (DATA.md: 0.4-1.0 m RMS for 0.4-0.65 s).
    plain = task_labels(path01, starts, "distance", correct_offset=False)
    assert np.sqrt(np.mean((corrected - plain) ** 2)) > 0.3
    # Height labels shift the same way.
    h = task_labels(path01, starts, "height", correct_offset=True)
    np.testing.assert_allclose(h, task_labels(path01, starts - offset, "height", False), atol=1e-9)


def test_labels_outside_the_truth_are_nan_not_extrapolated(path01):
    # With a positive offset the first epoch needs truth from before the flight starts.
    labels = task_labels(path01, np.array([0.0, 5.0]), "distance", correct_offset=True)
    assert np.isnan(labels[0]) and np.isfinite(labels[1])


def test_training_windows_are_runtime_windows(path01):
    fw = flight_windows(path01, SampleSettings(stride_samples=10))
    assert fw.windows.shape[1:] == (4, 6, 120) and fw.imu_ids == (1, 2, 3, 4)
    assert np.allclose(np.diff(fw.start_s), 10 / 120)
    times = imu_times_s(path01)
    epochs = np.flatnonzero(fw.epoch_mask)
    assert len(epochs) >= 15
    for j in epochs[::4]:
        for k, imu_id in enumerate(fw.imu_ids):
            ref = imu_window(times[imu_id], channel_values(path01.imus[imu_id]), float(fw.start_s[j]))
            np.testing.assert_allclose(fw.windows[j, k], ref.astype(np.float32), rtol=0, atol=0)


def test_subset_augmentation_averages_only_healthy_imus_and_covers_every_count():
    healthy = torch.tensor([[True, True, True, True]] * 2000 + [[True, False, True, False]] * 2000)
    mask = subset_mask(healthy, "rda", torch.Generator().manual_seed(0))
    assert not (mask & ~healthy).any()
    assert (mask.sum(1) >= 1).all()
    counts = mask[:2000].sum(1)
    assert set(counts.tolist()) == {1, 2, 3, 4}
    assert abs(float((counts == 1).float().mean()) - 0.25) < 0.05
    single = subset_mask(healthy, "single", torch.Generator().manual_seed(0))
    assert (single.sum(1) == 1).all()


def test_validation_split_is_by_flight_and_never_the_test_flight():
    for exp in EXPERIMENTS.values():
        paths = sorted(flight_paths(FLIGHTS, exp.folder))
        split = split_flights(paths, exp.test)
        assert exp.test not in split.train and exp.test not in split.validation
        assert not set(split.train) & set(split.validation)
        assert sorted((*split.train, *split.validation, split.test)) == paths
        assert len(split.validation) >= 4
    with pytest.raises(QuadnetError, match="test flight"):
        split_flights([1, 2, 3], 9)


def test_tiny_training_is_deterministic(few_flights):
    train_w, val_w = few_flights[:2], few_flights[2:]
    a = train(train_w, val_w, TINY, progress=False)
    b = train(train_w, val_w, TINY, progress=False)
    c = train(train_w, val_w, TrainSettings(**{**TINY.__dict__, "seed": 1}), progress=False)
    sa, sb, sc = a.model.state_dict(), b.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert a.history == b.history and a.val_flights == ["horizontal/path_03"]
    # The target statistics in the model come from the training labels.
    y = np.concatenate([f.labels["distance"][np.isfinite(f.labels["distance"])] for f in train_w])
    assert abs(float(a.model.target_mean) - y.mean()) < 1e-4


def test_training_refuses_a_flight_in_both_sets(few_flights):
    with pytest.raises(QuadnetError, match="both training and validation"):
        train(few_flights[:2], few_flights[1:2], TINY, progress=False)
