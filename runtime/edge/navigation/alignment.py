"""The calibration's closed-form start: the complex least squares of the fixes' displacements on the model's.

The angle between the model's frame and the true course is strongly non-linear for a filter that starts
from nothing (the sensors' yaws differ by 30-60 deg, a flight may go tail-first), so the filter does not
learn it from scratch: over the first epochs with fixes at both ends, with D_k the fixes' displacement
(interpolated at the epoch's start and end) and M_k the model's (``quadnet.runtime.edge.navigation.motion``),

    g = sum D conj(M) / sum |M|^2

gives the angle arg g and the speed scale |g| (DATA.md: no single fix's course is the nose; the least
squares over epochs is the best constant), with the variance of a least squares whose epoch noise is the
model's own variance (scaled: the epochs' errors are correlated). The scale's prior (1 +- its sigma) pulls
a short window's scale towards 1; on vertical flights the mean up error gives the up-rate bias the same way.
Then the filter (``quadnet.runtime.edge.navigation.state``) takes over and refines all of them fix by fix.
"""

from __future__ import annotations

import bisect
import cmath
import math
from dataclasses import dataclass

from quadnet.runtime.edge.navigation.motion import EpochMotion
from quadnet.runtime.edge.settings import NavigationSettings

# Below this aligned displacement the fixes say nothing about the course (as the 5 s alignment had it).
MIN_ALIGNMENT_DISPLACEMENT_M = 0.5
_MAX_PENDING = 16
_MAX_FIXES = 1024
_EPS_S = 1e-6


@dataclass(frozen=True)
class Calibration:
    angle_rad: float
    var_angle: float
    log_scale: float
    var_log_scale: float
    up_rate_mps: float
    var_up_rate: float


class Alignment:
    """The sums of the least squares, fed the accepted fixes and the epochs until the filter is calibrated."""

    def __init__(self, settings: NavigationSettings, up_rate_prior_sigma_mps: float) -> None:
        self.settings = settings
        self.up_rate_prior_var = up_rate_prior_sigma_mps**2
        self._t: list[float] = []  # the fixes, sorted by time (north, east, down alongside)
        self._n: list[float] = []
        self._e: list[float] = []
        self._d: list[float] = []
        self._pending: list[EpochMotion] = []
        self.epochs = 0
        self._dm = 0j  # sum D conj(M)
        self._mm = 0.0  # sum |M|^2
        self._aligned = 0j  # sum D exp(-i arg M): the displacement the fixes show along the model's
        self._up_error = 0.0  # sum (fix up - model up)
        self._var = 0.0  # sum of the epochs' per-axis planar variance
        self._var_up = 0.0
        self._window_s = 0.0
        self._latest: tuple[float, float, float, float, float, float] | None = None

    def latest_fix(self) -> tuple[float, float, float, float, float, float] | None:
        """The latest fix in (as buffered: time, north, east, down and its variances)."""
        return self._latest

    def add_fix(
        self, t_s: float, north_m: float, east_m: float, down_m: float, var_h: float, var_v: float
    ) -> None:
        if not self._latest or t_s >= self._latest[0]:
            self._latest = (t_s, north_m, east_m, down_m, var_h, var_v)
        i = bisect.bisect_right(self._t, t_s)
        for col, v in ((self._t, t_s), (self._n, north_m), (self._e, east_m), (self._d, down_m)):
            col.insert(i, v)
        if len(self._t) > _MAX_FIXES:
            for col in (self._t, self._n, self._e, self._d):
                del col[0]

    def add_epoch(self, motion: EpochMotion) -> None:
        self._pending.append(motion)
        if len(self._pending) > _MAX_PENDING:
            del self._pending[0]
        self._resolve()

    def _at(self, t_s: float) -> tuple[float, float, float]:
        t = self._t
        i = min(max(bisect.bisect_left(t, t_s), 1), len(t) - 1)
        t0, t1 = t[i - 1], t[i]
        w = 0.0 if t1 <= t0 else (t_s - t0) / (t1 - t0)
        return tuple(  # type: ignore[return-value]
            col[i - 1] + w * (col[i] - col[i - 1]) for col in (self._n, self._e, self._d)
        )

    def _resolve(self) -> None:
        """The pending epochs that fixes now cover at both ends go into the sums; those that began before
        the first fix never will."""
        if len(self._t) < 2:
            return
        first, last = self._t[0], self._t[-1]
        keep = []
        for m in self._pending:
            if m.start_s < first - _EPS_S:
                continue
            if m.end_s > last + _EPS_S:
                keep.append(m)
                continue
            n0, e0, d0 = self._at(m.start_s)
            n1, e1, d1 = self._at(m.end_s)
            d = complex(n1 - n0, e1 - e0)
            mm = abs(m.model_ne) ** 2
            self._dm += d * m.model_ne.conjugate()
            self._mm += mm
            if mm > 0:
                self._aligned += d * m.model_ne.conjugate() / math.sqrt(mm)
            self._up_error += (d0 - d1) - m.up_m
            self._var += 0.5 * (m.var_nn + m.var_ee)
            self._var_up += m.var_up
            self._window_s = m.end_s - m.start_s
            self.epochs += 1
        self._pending = keep
        if keep:  # the fixes the pending epochs still need: one before the oldest's start onwards
            i = max(bisect.bisect_left(self._t, keep[0].start_s) - 1, 0)
            if i > 0:
                for col in (self._t, self._n, self._e, self._d):
                    del col[:i]

    @property
    def aligned_m(self) -> float:
        return abs(self._aligned)

    def ready(self) -> bool:
        """Enough epochs and displacement for the filter to take over."""
        s = self.settings
        if self.epochs < s.init_min_epochs or self.aligned_m < max(
            s.init_min_m, MIN_ALIGNMENT_DISPLACEMENT_M
        ):
            return False
        # A gain the scale limits exclude: the fixes do not show the model's motion yet (a hover).
        return s.scale_min <= abs(self._dm / self._mm) <= s.scale_max

    def calibration(self) -> Calibration | None:
        """The least squares so far (None: the fixes do not show a course yet)."""
        if self.aligned_m < MIN_ALIGNMENT_DISPLACEMENT_M or self._mm <= 0:
            return None
        s = self.settings
        g = self._dm / self._mm
        scale = min(max(abs(g), s.scale_min), s.scale_max)
        # Per-component variance of g: the epochs' mean planar variance over sum |M|^2 (scaled: correlated).
        var_g = (self._var / self.epochs) / self._mm
        var_rel = s.init_variance_scale * var_g / (scale * scale)  # of the log scale
        var_angle = s.init_angle_variance_scale * var_g / (scale * scale)  # rad^2
        prior = s.scale_prior_sigma**2
        if prior > 0:
            var_l = 1.0 / (1.0 / prior + 1.0 / var_rel)
            log_scale = var_l / var_rel * math.log(scale)
        else:
            var_l, log_scale = 0.0, 0.0
        dt = self._window_s
        var_u_data = s.init_variance_scale * (self._var_up / self.epochs) / (self.epochs * dt * dt)
        prior_u = self.up_rate_prior_var
        if prior_u > 0:
            var_u = 1.0 / (1.0 / prior_u + 1.0 / var_u_data)
            up_rate = var_u / var_u_data * (self._up_error / self.epochs / dt)
        else:
            var_u, up_rate = 0.0, 0.0
        return Calibration(cmath.phase(g), var_angle, log_scale, var_l, up_rate, var_u)
