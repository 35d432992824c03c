"""Dead reckoning on the displacement path: each epoch's displacement vector, rotated by the heading.

The displacement model gives the epoch's (forward, left) in the frame of the runtime's relative heading psi
plus one constant per flight (``runtime.core.labels``, the label frame); b = forward - i left, and with
g = the flight's complex alignment (angle and scale),

    p_north + i p_east += g * b * exp(i psi),    p_down -= up (+ the up offset),

as ``runtime.edge.position`` does for the scalar path (same truth window, same position reset at its end,
same waiting for late fixes). Over the alignment epochs, with D_k their truth displacements and
P_k = b_k exp(i psi_k), g is the complex least squares sum D conj(P) / sum |P|^2: its angle whole (it is the
label frame's constant c, exactly for perfect predictions), its scale correction only in part
(``VectorSettings.scale_share``). Never the heading alone: the course over the first seconds is not the
nose. On vertical flights, a share of the alignment epochs' mean (truth up - predicted up) is added to
every later epoch's up. Without truth: g = exp(i reference), the sensors' own heading at start.

Uncertainty: each epoch's variances (the model's log-variances) rotated into NED and summed from the
position's last reset, plus per-flight biases the independent sum cannot show (a speed scale along the
displacement since then, a heading error across it, an up rate on vertical flights): ``VectorSettings``.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import numpy as np

from runtime.core.heading import wrap_deg
from runtime.edge.position import MIN_ALIGNMENT_DISPLACEMENT_M, DeadReckoning
from runtime.edge.settings import VectorSettings

# One epoch's step inputs: (b = forward - i left, up, relative heading deg, variances forward/left/up)
Item = tuple[complex, float, float, tuple[float, float, float]]
Calibration = tuple[complex, float]  # (g, up offset m per epoch)


@dataclass(frozen=True)
class VectorStep:
    north_m: float
    east_m: float
    down_m: float
    heading_deg: float  # the forward axis in NED, [0, 360): psi + angle(g)
    status: str  # as ``runtime.edge.position.Step``
    up_m: float  # the up the position moved by (the model's, plus the up offset once aligned)
    sigma_m: tuple[float, float, float]  # 1-sigma of north, east, down
    cov_ne_m2: tuple[float, float, float]  # the planar covariance: north-north, north-east, east-east


class VectorDeadReckoning(DeadReckoning):
    def __init__(
        self, alignment_s: float, window_s: float, settings: VectorSettings, up_offset: bool
    ) -> None:
        super().__init__(alignment_s, window_s)
        self.settings = settings
        self.up_offset = up_offset
        self._gain: Calibration = (complex(math.nan), 0.0)
        self._no_truth = False  # aligned without a truth course: the heading is the sensors' own
        self._last_up_m = 0.0
        self._reset_uncertainty()

    @property
    def gain(self) -> complex:
        """The alignment's complex gain (NaN until the window ends)."""
        return self._gain[0]

    def _reset_uncertainty(self) -> None:
        self._cov = np.zeros((2, 2))
        self._net = 0j  # the displacement since the position's last reset
        self._var_down = 0.0
        self._elapsed_s = 0.0

    def step_vector(
        self,
        start_s: float,
        forward_m: float,
        left_m: float,
        up_m: float,
        variances: tuple[float, float, float],
        rel_heading_deg: float,
        reference_deg: float,
    ) -> VectorStep:
        """Advance by one epoch (window starting at ``start_s``); returns the position at its end."""
        item = (complex(forward_m, -left_m), up_m, self._held(rel_heading_deg), variances)
        heading = self._epoch(start_s, item, reference_deg)
        s = self.settings
        net = self._net
        along = np.array([net.real, net.imag])
        across = np.array([-net.imag, net.real])
        no_truth = self._no_truth if self._aligned else not self._truth
        angle_sigma = s.no_truth_angle_sigma_rad if no_truth else s.angle_sigma_rad
        cov = (
            self._cov + s.scale_sigma**2 * np.outer(along, along) + angle_sigma**2 * np.outer(across, across)
        )
        var_down = self._var_down
        if self.up_offset:
            var_down += (s.up_rate_sigma_mps * self._elapsed_s) ** 2
        return VectorStep(
            self.north_m,
            self.east_m,
            self.down_m,
            heading,
            self._state,
            self._last_up_m,
            (math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1]), math.sqrt(var_down)),
            (float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])),
        )

    def _from_truth(self) -> Calibration | None:  # type: ignore[override]
        got = self._alignment_truth()
        if got is None:
            return None
        displacement, down_change, items = got
        p = np.array([b * cmath.exp(1j * math.radians(rel)) for b, _, rel, _ in items])
        if abs(np.sum(displacement * np.exp(-1j * np.angle(p)))) < MIN_ALIGNMENT_DISPLACEMENT_M:
            return None
        power = float(np.sum(np.abs(p) ** 2))
        if power <= 0:
            return None
        g = complex(np.sum(displacement * np.conj(p))) / power
        s = self.settings
        scale = 1.0 + s.scale_share * (min(max(abs(g), s.scale_min), s.scale_max) - 1.0)
        up = np.array([u for _, u, _, _ in items])
        up_offset = s.up_offset_share * float(np.mean(-down_change - up)) if self.up_offset else 0.0
        return scale * cmath.exp(1j * cmath.phase(g)), up_offset

    def _fallback(self, reference_deg: float) -> Calibration:  # type: ignore[override]
        return cmath.exp(1j * math.radians(super()._fallback(reference_deg))), 0.0

    def _usable(self, calibration: Calibration | None) -> bool:  # type: ignore[override]
        return calibration is not None

    def _set_calibration(self, calibration: Calibration) -> None:  # type: ignore[override]
        self._gain = calibration
        self._no_truth = self._state != "aligned"
        if self._truth:
            self._reset_uncertainty()  # the position was reset to the truth fix

    def _calibration(self) -> Calibration:  # type: ignore[override]
        return self._gain

    def _provisional(self, reference_deg: float) -> Calibration:  # type: ignore[override]
        got = self._from_truth()
        g = got[0] if got is not None else self._fallback(reference_deg)[0]
        return g, 0.0  # no up offset before the window is over

    def _redo(self, item: Item) -> None:  # type: ignore[override]
        self._apply(item, self._gain)

    def _apply(self, item: Item, calibration: Calibration) -> float:  # type: ignore[override]
        b, up_m, rel, (var_f, var_l, var_up) = item
        g, up_offset = calibration
        theta = math.radians(rel) + cmath.phase(g)
        move = abs(g) * b * cmath.exp(1j * theta)
        self.north_m += move.real
        self.east_m += move.imag
        self._last_up_m = up_m + up_offset
        self.down_m -= self._last_up_m
        forward = np.array([math.cos(theta), math.sin(theta)])
        left = np.array([math.sin(theta), -math.cos(theta)])
        self._cov += abs(g) ** 2 * (var_f * np.outer(forward, forward) + var_l * np.outer(left, left))
        self._net += move
        self._var_down += var_up
        self._elapsed_s += self.window_s
        return wrap_deg(math.degrees(theta))
