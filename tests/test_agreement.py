"""The IMU agreement check alone: its written-out medians against numpy's, and assessing apart from accepting
(the tracker assesses on the prefixes, one sample before the close, and accepts at the close)."""

from __future__ import annotations

import numpy as np
import pytest

from quadnet.runtime.edge.agreement import Agreement


def _reference(
    windows: dict[int, np.ndarray], counts: dict[int, int], smoothed: dict[int, float], ratio: float
) -> tuple[dict[int, str], dict[int, float]]:
    """The check as first written, with np.median throughout."""
    ids = sorted(windows)
    if len(ids) < 3:
        return {}, {}
    out = {}
    median_count = float(np.median([counts[i] for i in ids]))
    for i in ids:
        if abs(counts[i] - median_count) > 0.25 * median_count:
            out[i] = "rate"
    gyr = {i: windows[i][3:6] - windows[i][3:6].mean(axis=1, keepdims=True) for i in ids}
    errors = {}
    for i in ids:
        ref = np.median(np.stack([gyr[j] for j in ids if j != i]), axis=0)
        errors[i] = float(np.sqrt(np.mean((gyr[i] - ref) ** 2)))
    new = {}
    for i in ids:
        spread = max(float(np.median([errors[j] for j in ids if j != i])), 0.5)
        r = errors[i] / spread
        new[i] = r if i not in smoothed else 0.5 * (smoothed[i] + r)
        if new[i] > ratio and i not in out:
            out[i] = "gyro"
    if len(out) * 2 >= len(ids):
        out = {}
    return out, new


@pytest.mark.parametrize("n", [3, 4, 5, 6])
def test_agreement_matches_the_numpy_medians_over_epochs(n: int) -> None:
    rng = np.random.default_rng(n)
    agreement, smoothed = Agreement(3.0), {}
    flagged = 0
    for _ in range(300):
        windows = {
            i: rng.standard_normal((6, 120)) * (8.0 if rng.random() < 0.1 else 1.0) for i in range(1, n + 1)
        }
        counts = {i: int(rng.choice([120, 120, 120, 60])) for i in windows}
        want, smoothed_want = _reference(windows, counts, smoothed, 3.0)
        got = agreement.check(windows, counts)
        assert sorted(got) == sorted(want)
        assert all(got[i].startswith(want[i]) for i in got)
        smoothed.update(smoothed_want)
        assert agreement._smoothed == pytest.approx(smoothed, rel=1e-9)
        flagged += len(got)
    assert flagged > 20  # the case where IMUs are left out was exercised


def test_assessing_changes_nothing_until_accepted() -> None:
    rng = np.random.default_rng(0)
    windows = {i: rng.standard_normal((6, 120)) for i in range(1, 5)}
    windows[3] = windows[3] * 10.0
    counts = {i: 120 for i in windows}
    agreement = Agreement(3.0)
    first = agreement.assess(windows, counts)
    again = agreement.assess(windows, counts)
    assert first == again and 3 in first.out and agreement.excluded == set()
    assert agreement.accept(first) == first.out and agreement.excluded == {3}
    # accepted once, the smoothing moved: assessing the same epoch now gives the smoothed ratio
    assert agreement.assess(windows, counts).smoothed[3] == pytest.approx(first.smoothed[3])
    assert Agreement(3.0).check(windows, counts) == first.out
