"""quadnet.runtime.edge.navigation: the filter on a synthetic flight whose model is off by a known angle and
scale.

The truth flies a curve at 4 m/s; the "model" gives each epoch's true displacement turned by -40 deg and
under-predicted by 0.8 (the per-flight gain the filter must learn: 40 deg, scale 1.25), plus noise of its
stated variance; fixes come at 10 Hz. Each case drives the filter the way the navigator does (one motion
per epoch, fixes as they arrive).
"""

from __future__ import annotations

import cmath
import math
import random
from dataclasses import replace

import numpy as np
import pytest

from quadnet.contract.messages_pb2 import GroundTruth
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.windows import WindowSpec
from quadnet.runtime.edge.codec import Decoder
from quadnet.runtime.edge.navigation.motion import rotated
from quadnet.runtime.edge.navigation.navigator import Navigator
from quadnet.runtime.edge.navigation.state import DEAD_RECKONING, GNSS, INITIALIZING, NavigationFilter
from quadnet.runtime.edge.settings import DEFAULTS, NavigationSettings
from quadnet.runtime.edge.tracker import Tracker

ANGLE_DEG, SCALE = 40.0, 0.8
NOISE_M = 0.2  # the model's per-axis epoch noise (its variance is what it says)
FIX_SIGMA_M = 0.1  # the fixes say they are this accurate (they are exact)
SETTINGS = DEFAULTS.tracker.navigation


def truth(t: float) -> complex:
    """North + i east of the true path at time t (s): a wide curve at 4 m/s."""
    return 60.0 * cmath.exp(1j * (t * 4.0 / 60.0)) - 60.0


def truth_down(t: float) -> float:
    return -0.5 * t  # climbing at 0.5 m/s


class Flight:
    """Epochs of 1 s, the model's motions and the fixes of a synthetic flight."""

    def __init__(self, epochs: int = 40, seed: int = 1) -> None:
        rng = random.Random(seed)
        self.epochs = epochs
        self.motions = []
        for k in range(epochs):
            d = truth(k + 1.0) - truth(float(k))
            m = d * cmath.exp(-1j * math.radians(ANGLE_DEG)) * SCALE
            m += complex(rng.gauss(0, NOISE_M), rng.gauss(0, NOISE_M))
            up = truth_down(k) - truth_down(k + 1.0) + rng.gauss(0, 0.05)
            self.motions.append(
                rotated(k, k + 1.0, m.real, -m.imag, up, NOISE_M**2, NOISE_M**2, 0.05**2, 0.0)
            )

    def fixes(self, k: int) -> list[tuple[float, float, float, float]]:
        """The epoch's fixes (t, north, east, down) at 10 Hz: t in (k, k+1]."""
        out = []
        for j in range(1, 11):
            t = k + j / 10.0
            p = truth(t)
            out.append((t, p.real, p.imag, truth_down(t)))
        return out


def run(
    flight: Flight,
    fix_epochs=lambda k: True,
    change=lambda k, fixes: fixes,
    settings: NavigationSettings = SETTINGS,
    nav: NavigationFilter | None = None,
):
    """The filter over the flight: the fixes of each epoch ``fix_epochs`` keeps (``change``d) come in
    before its close. Returns (filter, snapshots)."""
    nav = nav or NavigationFilter(settings)
    snaps = []
    for k, motion in enumerate(flight.motions):
        if fix_epochs(k):
            for t, n, e, d in change(k, flight.fixes(k)):
                nav.add_fix(t, n, e, d, FIX_SIGMA_M, FIX_SIGMA_M)
        snaps.append(nav.step(motion, reference_deg=10.0))
    return nav, snaps


def error_m(snap, t: float) -> float:
    return abs(complex(snap.north_m, snap.east_m) - truth(t))


def sigmas_of(snap, t: float) -> float:
    """The planar error's Mahalanobis distance in the snapshot's covariance."""
    nn, ne, ee = snap.cov_ne_m2
    e = complex(snap.north_m, snap.east_m) - truth(t)
    v = np.array([e.real, e.imag])
    return float(np.sqrt(v @ np.linalg.solve(np.array([[nn, ne], [ne, ee]]), v)))


def test_without_fixes_it_dead_reckons_from_the_origin_with_the_sensors_heading() -> None:
    flight = Flight(10)
    _, snaps = run(flight, fix_epochs=lambda k: False)
    want = sum(m.model_ne for m in flight.motions) * cmath.exp(1j * math.radians(10.0))
    assert complex(snaps[-1].north_m, snaps[-1].east_m) == pytest.approx(want)
    assert all(s.source == INITIALIZING and math.isnan(s.gnss_age_s) for s in snaps)
    assert snaps[-1].scale == 1.0 and snaps[-1].angle_rad == pytest.approx(math.radians(10.0))
    assert snaps[-1].sigma_m[0] > snaps[0].sigma_m[0] > 0 and snaps[-1].reset_counter == 0
    assert snaps[-1].gnss_fused == snaps[-1].gnss_rejected == 0


def test_fixes_are_followed_and_the_models_angle_and_scale_learned() -> None:
    flight = Flight(40)
    _, snaps = run(flight, fix_epochs=lambda k: k < 20)
    s = snaps[19]
    assert s.source == GNSS and s.gnss_age_s == pytest.approx(0.0) and s.gnss_fused == 200
    assert all(error_m(snaps[k], k + 1.0) < 0.3 for k in range(2, 20))  # within the fixes' noise
    assert math.degrees(s.angle_rad) == pytest.approx(ANGLE_DEG, abs=2.0)
    assert s.scale == pytest.approx(1 / SCALE, rel=0.04)
    # Then 20 s of dead reckoning from that state: a few % of the 80 m flown, inside the covariance.
    end = snaps[-1]
    assert end.source == DEAD_RECKONING and end.gnss_age_s == pytest.approx(20.0)
    assert error_m(end, 40.0) < 3.0 and sigmas_of(end, 40.0) < 3.0
    assert end.sigma_m[0] > s.sigma_m[0] and end.sigma_m[2] > s.sigma_m[2]
    # The climb: the fixes' down followed, then the up-rate and the model's up carry on.
    assert abs(end.down_m - truth_down(40.0)) < 1.5


def test_an_outlier_fix_is_rejected_and_counted_not_followed() -> None:
    """One fix in ten 30 m off (spoofed, multipath): each rejected by the innovation gate."""
    flight = Flight(30)

    def jump(k, fixes):
        t, n, e, d = fixes[4]
        fixes[4] = (t, n + 30.0 * math.cos(k), e + 30.0 * math.sin(k), d)
        return fixes

    nav, snaps = run(flight, change=jump)
    assert snaps[-1].gnss_rejected == nav.counters.gnss_rejected == 30
    assert snaps[-1].gnss_fused == 270 and nav.counters.gnss_resets == 0
    assert max(error_m(s, k + 1.0) for k, s in enumerate(snaps) if k >= 2) < 0.3


def test_the_fixes_return_after_an_outage_without_a_jump_larger_than_the_covariance() -> None:
    """GNSS for 12 s, lost for 16 s, back: dead reckoning meanwhile, then re-anchored on the first fixes
    back (reset_counter bumped once) by a jump within 3 sigma of the covariance the epoch before, and every
    fix after it fused."""
    flight = Flight(40)
    _, snaps = run(flight, fix_epochs=lambda k: not 12 <= k < 28)
    sources = [s.source for s in snaps]
    assert sources[11] == GNSS and sources[14:28] == [DEAD_RECKONING] * 14 and sources[28:] == [GNSS] * 12
    before, back = snaps[27], snaps[28]
    assert before.reset_counter == 0 and back.reset_counter == 1 and snaps[-1].reset_counter == 1
    # The jump: the fused position minus the filter's own prediction for the epoch.
    g = before.scale * cmath.exp(1j * before.angle_rad)
    prior = complex(before.north_m, before.east_m) + g * flight.motions[28].model_ne
    jump = complex(back.north_m, back.east_m) - prior
    nn, ne, ee = before.cov_ne_m2
    v = np.array([jump.real, jump.imag])
    assert 0.5 < abs(jump) and float(np.sqrt(v @ np.linalg.solve(np.array([[nn, ne], [ne, ee]]), v))) < 3.0
    assert error_m(back, 29.0) < 0.3 and snaps[-1].gnss_rejected == 0 and snaps[-1].gnss_fused == 240


def test_fixes_that_disagree_with_an_over_confident_filter_but_agree_among_themselves_reset_it() -> None:
    """From epoch 15 every fix is 60 m off the filter's track (the filter, not GNSS, is wrong here): they
    are rejected for three epochs, then the position is re-anchored on them (a reset)."""
    flight = Flight(25)
    shift = complex(60.0, -20.0)

    def moved(k, fixes):
        if k < 15:
            return fixes
        return [(t, n + shift.real, e + shift.imag, d) for t, n, e, d in fixes]

    nav, snaps = run(flight, change=moved)
    assert [s.reset_counter for s in snaps[14:19]] == [0, 0, 0, 1, 1]
    assert snaps[17].gnss_rejected == 30 and snaps[-1].gnss_rejected == 30 and nav.counters.gnss_resets == 1
    assert abs(complex(snaps[-1].north_m, snaps[-1].east_m) - truth(25.0) - shift) < 0.3


def test_late_and_out_of_order_fixes_are_placed_at_their_own_time() -> None:
    """Every fix 2 s late (a slow link), then every epoch's fixes in reverse order: each is moved to the
    epoch it is fused at by the model's displacement since its time; the track stays the in-order one's."""
    flight = Flight(30)
    _, clean = run(flight)
    nav = NavigationFilter(SETTINGS)
    late = []
    snaps = []
    for k, motion in enumerate(flight.motions):
        late += [(k + 2.0, f) for f in flight.fixes(k)]
        for f in [f for due, f in late if due <= k]:
            nav.add_fix(*f, FIX_SIGMA_M, FIX_SIGMA_M)
        late = [(due, f) for due, f in late if due > k]
        snaps.append(nav.step(motion, reference_deg=10.0))
    assert [s.source for s in snaps[:2]] == [INITIALIZING] * 2 and {s.source for s in snaps[2:]} == {GNSS}
    assert snaps[-1].gnss_age_s == pytest.approx(2.0) and nav.counters.gnss_stale == 0
    # The first fixes re-anchor the two epochs dead-reckoned from the origin: one reset.
    assert snaps[-1].reset_counter == 1 and snaps[-1].gnss_rejected == 0
    # Fixes 2 s old leave 2 s of dead reckoning in every epoch: within the covariance that says so.
    assert max(error_m(s, k + 1.0) for k, s in enumerate(snaps) if k >= 8) < 2.5
    assert max(sigmas_of(s, k + 1.0) for k, s in enumerate(snaps) if k >= 8) < 3.0
    assert math.degrees(snaps[-1].angle_rad) == pytest.approx(ANGLE_DEG, abs=3.0)
    _, reversed_ = run(flight, change=lambda k, fixes: fixes[::-1])
    for a, b in zip(clean, reversed_, strict=True):
        assert (a.north_m, a.east_m, a.down_m, a.angle_rad) == pytest.approx(
            (b.north_m, b.east_m, b.down_m, b.angle_rad)
        )


def test_fixes_too_old_or_far_ahead_are_stale_and_the_buffer_is_bounded() -> None:
    flight = Flight(12)
    nav, _ = run(flight, fix_epochs=lambda k: k < 10)
    fused = nav.gnss_fused
    nav.add_fix(2.0, 0.0, 0.0, 0.0, math.nan, math.nan)  # 10 s old
    nav.add_fix(1e6, 0.0, 0.0, 0.0, math.nan, math.nan)  # a clock far ahead
    for j in range(5 * SETTINGS.fix_buffer):  # a flood just ahead of the clock
        nav.add_fix(12.5 + j * 1e-4, 0.0, 0.0, 0.0, math.nan, math.nan)
    assert len(nav.fixes.fixes) == SETTINGS.fix_buffer
    assert nav.counters.gnss_stale == 2 + 4 * SETTINGS.fix_buffer and nav.gnss_fused == fused


def test_a_fix_with_its_own_accuracy_is_weighted_by_it() -> None:
    """A fix 0.5 m off that says it is 20 m accurate moves the filter less than one that says 0.1 m."""
    flight = Flight(6)

    def with_sigma(sigma: float) -> float:
        nav, _ = run(Flight(5))
        p = truth(6.0) + 0.5
        nav.add_fix(6.0, p.real, p.imag, truth_down(6.0), sigma, sigma)
        s = nav.step(flight.motions[5], 10.0)
        return abs(complex(s.north_m, s.east_m) - p)

    assert with_sigma(0.1) < 0.2 < 0.4 < with_sigma(20.0)


def test_the_fix_accuracy_fields_are_checked_at_the_boundary() -> None:
    """GroundTruth.horizontal_sigma_m / vertical_sigma_m: NaN or inf (non_finite), zero, negative or past
    the limit (out_of_range) drop the fix; a good one reaches the filter."""
    settings = DEFAULTS.tracker
    spec = WindowSpec(sample_rate_hz=120.0, window_samples=120)
    nav = Navigator(settings, spec)
    tracker = Tracker(settings, spec, [], nav.add_truth, nav.counters)
    decoder = Decoder(tracker)
    tracker.add_imu(1, 0, 1, 0.0, 0.0, 9.8, 0.0, 0.0, 0.0, 0.0)  # the clock, so that fixes are placed
    bad = [
        ({"horizontal_sigma_m": math.nan}, "non_finite"),
        ({"vertical_sigma_m": math.inf}, "non_finite"),
        ({"horizontal_sigma_m": 0.0}, "out_of_range"),
        ({"vertical_sigma_m": -1.0}, "out_of_range"),
        ({"horizontal_sigma_m": 1e4}, "out_of_range"),
    ]
    for fields, reason in bad:
        before = getattr(nav.counters, reason)
        decoder.truth_payload(GroundTruth(timestamp_ns=1, north_m=1.0, **fields).SerializeToString())
        assert getattr(nav.counters, reason) == before + 1, fields
    assert nav.counters.truth_samples == 0 and not nav.filter.fixes.fixes
    good = GroundTruth(timestamp_ns=1, north_m=1.0, horizontal_sigma_m=2.0, vertical_sigma_m=3.0)
    decoder.truth_payload(good.SerializeToString())
    assert nav.counters.truth_samples == 1
    (fix,) = nav.filter.fixes.fixes
    assert fix[1] == 1.0 and fix[4:] == (4.0, 9.0)


def test_navigation_settings_are_checked() -> None:
    with pytest.raises(QuadnetError, match="scale_min"):
        NavigationSettings(scale_min=1.5)
    with pytest.raises(QuadnetError, match="> 0"):
        NavigationSettings(gate_chi2=0.0)
    with pytest.raises(QuadnetError, match=">= 0"):
        NavigationSettings(angle_walk_deg=-1.0)
    assert replace(SETTINGS, gate_chi2=9.0).gate_chi2 == 9.0
