"""One drone's navigation filter: an extended Kalman filter on the models' epoch displacements and GNSS fixes.

State, at each epoch's end (NED, from the flight start):

    planar   x = [north m, east m, angle rad, log scale]     covariance P (4 x 4)
    vertical y = [down m, up-rate bias m/s]                   covariance (2 x 2)

The planar and vertical parts share nothing (neither the propagation nor a fix couples them), so they are
kept apart, which is the same filter at a third of the cost. Each epoch's motion
(``runtime.edge.navigation.motion``: the displacement model's vector, or the scalar distance along the
heading) propagates it, TLIO- and AirIO-style, with its covariance as the process noise:

    north + i east += exp(log scale + i angle) * M,     down -= up + bias * dt,

so the Jacobians are d/d angle = i * step and d/d log scale = step; angle, log scale and bias walk randomly.
Each epoch's fixes then update it (``runtime.edge.navigation.gnss``). The phases, as ``source`` says them:

- "initializing": no fix yet. The angle is the sensors' own heading at start (``no_fix_angle_sigma_deg``),
  the scale 1, the position from the origin: the runtime without GNSS, as before.
- the first fixes anchor the position; until the calibration's closed-form start
  (``runtime.edge.navigation.alignment``) has enough epochs, the fixes move the position only;
- then the filter proper: every fix refines position, angle, scale and up rate ("gnss"), and when fixes
  stop it dead-reckons from that state with its covariance growing ("dead_reckoning"); the first fix fused
  after that re-anchors it (``reset_counter``).
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import numpy as np

from runtime.edge.diagnostics import Counters
from runtime.edge.navigation.alignment import Alignment, Calibration
from runtime.edge.navigation.gnss import (
    EpochHistory,
    FixBuffer,
    Measurement,
    chi2,
    combine,
    consistent,
    moved_fixes,
)
from runtime.edge.navigation.motion import EpochMotion
from runtime.edge.settings import NavigationSettings

INITIALIZING, GNSS, DEAD_RECKONING = "initializing", "gnss", "dead_reckoning"
SOURCES = (INITIALIZING, GNSS, DEAD_RECKONING)
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Snapshot:
    """What the filter publishes after an epoch."""

    north_m: float
    east_m: float
    down_m: float
    angle_rad: float  # from the model's frame to the true course, clockwise
    scale: float
    up_m: float  # the up the position moved by this epoch (the model's plus the bias)
    sigma_m: tuple[float, float, float]  # north, east, down
    cov_ne_m2: tuple[float, float, float]  # north-north, north-east, east-east
    source: str
    gnss_age_s: float  # NaN before the first fused fix
    gnss_fused: int
    gnss_rejected: int
    reset_counter: int


class NavigationFilter:
    def __init__(
        self, settings: NavigationSettings, counters: Counters | None = None, up_rate: bool = False
    ) -> None:
        """``up_rate``: a vertical flight's up-rate bias (its prior is the wide one)."""
        self.settings = settings
        self.counters = counters or Counters()
        s = settings
        self.x = np.zeros(4)
        self.P = np.zeros((4, 4))
        self.P[2, 2] = math.radians(s.no_fix_angle_sigma_deg) ** 2
        self.P[3, 3] = s.scale_prior_sigma**2
        u_sigma = s.up_rate_prior_sigma_mps if up_rate else s.level_up_rate_prior_sigma_mps
        self.down_m = 0.0
        self.up_rate_mps = 0.0
        self.p_dd, self.p_du, self.p_uu = 0.0, 0.0, u_sigma**2
        self.alignment = Alignment(s, u_sigma)
        self.fixes = FixBuffer(s.fix_buffer)
        self.history = EpochHistory(max(2, math.ceil(s.fix_max_age_s) + 2))
        self.anchored = False
        self.calibrated = False
        self.last_fused_s = math.nan
        self.last_end_s = 0.0
        self.epochs = 0
        self.source = INITIALIZING
        self.gnss_fused = 0
        self.gnss_rejected = 0
        self.reset_counter = 0
        # The times of rejected fixes, where an evaluation asks for them (a list; None: not kept).
        self.rejected_times: list[float] | None = None
        self._rejected_run: list[tuple[Measurement, np.ndarray, tuple[float, float, float]]] = []
        self._up_m = 0.0
        self._log_min, self._log_max = math.log(s.scale_min), math.log(s.scale_max)
        self._walk = (math.radians(s.angle_walk_deg) ** 2, s.scale_walk**2, s.up_rate_walk_mps**2)

    # ------------------------------------------------------------------------------------------ input

    def add_fix(
        self, t_s: float, north_m: float, east_m: float, down_m: float, sigma_h_m: float, sigma_v_m: float
    ) -> None:
        """One GNSS fix at ``t_s`` on the IMU time base (NaN sigma: the default fix noise)."""
        s = self.settings
        if not (self.last_end_s - s.fix_max_age_s <= t_s <= self.last_end_s + 2 * s.fix_max_age_s):
            self.counters.gnss_stale += 1  # too old to place, or a clock far ahead of the IMUs'
            return
        vh = (sigma_h_m if sigma_h_m == sigma_h_m else s.default_fix_sigma_m) ** 2
        vv = (sigma_v_m if sigma_v_m == sigma_v_m else s.default_fix_vertical_sigma_m) ** 2
        if not self.fixes.add((t_s, north_m, east_m, down_m, vh, vv)):
            self.counters.gnss_stale += 1

    # ------------------------------------------------------------------------------------------ epoch

    def step(self, motion: EpochMotion, reference_deg: float) -> Snapshot:
        """Propagate by one epoch's motion, fuse the fixes up to its end; the state at its end."""
        if not self.anchored and not self.calibrated:
            # No fix yet: the sensors' own heading at start, as the runtime without GNSS.
            self.x[2] = math.radians(reference_deg) if math.isfinite(reference_deg) else 0.0
        q = self._propagate(motion)
        self._fuse(motion.end_s, q)
        if not self.calibrated and self.anchored:
            self.alignment.add_epoch(motion)
            self._calibrate(motion.end_s)
        self.last_end_s = motion.end_s
        self.epochs += 1
        return self._snapshot(motion.end_s)

    def _propagate(self, m: EpochMotion) -> tuple[float, float, float]:
        x, P = self.x, self.P
        a, log_s = float(x[2]), float(x[3])
        scale = math.exp(log_s)
        ca, sa = math.cos(a), math.sin(a)
        step = scale * complex(ca, sa) * m.model_ne
        x[0] += step.real
        x[1] += step.imag
        F = np.eye(4)
        F[0, 2], F[1, 2] = -step.imag, step.real
        F[0, 3], F[1, 3] = step.real, step.imag
        P[:] = F @ P @ F.T
        s2 = scale * scale
        nn, ne, ee = m.var_nn, m.cov_ne, m.var_ee
        q = (
            s2 * (ca * ca * nn - 2.0 * ca * sa * ne + sa * sa * ee),
            s2 * (ca * sa * (nn - ee) + (ca * ca - sa * sa) * ne),
            s2 * (sa * sa * nn + 2.0 * ca * sa * ne + ca * ca * ee),
        )
        P[0, 0] += q[0]
        P[0, 1] += q[1]
        P[1, 0] += q[1]
        P[1, 1] += q[2]
        dt = m.end_s - m.start_s
        elapsed = max(m.end_s - self.last_end_s, dt) if self.epochs else dt
        walk_a, walk_s, walk_u = self._walk
        P[2, 2] += walk_a * elapsed
        P[3, 3] += walk_s * elapsed
        # Vertical: down -= up + bias * dt.
        up = m.up_m + self.up_rate_mps * dt
        self.down_m -= up
        self._up_m = up
        pdd, pdu, puu = self.p_dd, self.p_du, self.p_uu
        self.p_dd = pdd - 2.0 * dt * pdu + dt * dt * puu + m.var_up
        self.p_du = pdu - dt * puu
        self.p_uu = puu + walk_u * elapsed
        self.history.push(m.start_s, m.end_s, step, q, up, m.var_up)
        return q

    # ------------------------------------------------------------------------------------------ fixes

    def _fuse(self, end_s: float, q: tuple[float, float, float]) -> None:
        rows = self.fixes.take(end_s)
        if not len(rows):
            return
        s = self.settings
        old = rows[:, 0] < end_s - s.fix_max_age_s
        if old.any():
            self.counters.gnss_stale += int(old.sum())
            rows = rows[~old]
            if not len(rows):
                return
        moved = moved_fixes(rows, self.history, end_s, s)
        north, east, down, r_nn, r_ne, r_ee, r_dd, _ = moved
        if self.anchored:
            ref_n, ref_e, ref_d = self.x[0], self.x[1], self.down_m
            P = self.P
            p_nn, p_ne, p_ee, p_dd = P[0, 0], P[0, 1], P[1, 1], self.p_dd
        else:  # the first fixes: checked against their own median
            ref_n, ref_e, ref_d = float(np.median(north)), float(np.median(east)), float(np.median(down))
            p_nn = p_ne = p_ee = p_dd = 0.0
        dn, de, dd = north - ref_n, east - ref_e, down - ref_d
        score = chi2(dn, de, dd, p_nn + r_nn, p_ne + r_ne, p_ee + r_ee, p_dd + r_dd)
        keep = score <= s.gate_chi2
        rejected = len(rows) - int(keep.sum())
        if rejected and self.rejected_times is not None:
            self.rejected_times.extend(rows[~keep, 0].tolist())
        self.gnss_rejected += rejected
        self.counters.gnss_rejected += rejected
        if not keep.any():
            self._rejected(combine(moved, np.ones(len(rows), bool)), q)
            return
        self._rejected_run.clear()
        if not self.calibrated:
            for t, n, e, d in rows[keep, :4]:
                self.alignment.add_fix(float(t), float(n), float(e), float(d))
        m = combine(moved, keep)
        self.gnss_fused += m.count
        self.counters.gnss_fused += m.count
        if not self.anchored:
            self._anchor(m)
        else:
            self._update(m)
        if self.source == DEAD_RECKONING or (self.source == INITIALIZING and self.epochs):
            self.reset_counter += 1  # the position jumps to the fixes: a consumer must not integrate it
        if not self.last_fused_s >= m.latest_s:  # NaN before the first
            self.last_fused_s = m.latest_s

    def _anchor(self, m: Measurement) -> None:
        """The position set on the fixes (the first ones, or a reset)."""
        self.x[0], self.x[1] = m.north_m, m.east_m
        P = self.P
        P[:2, :] = 0.0
        P[:, :2] = 0.0
        P[0, 0], P[0, 1], P[1, 0], P[1, 1] = m.r_nn, m.r_ne, m.r_ne, m.r_ee
        self.down_m, self.p_dd, self.p_du = m.down_m, m.r_dd, 0.0
        self.anchored = True

    def _update(self, m: Measurement) -> None:
        """The Kalman update on one combined fix (Joseph form); before the calibration, position only."""
        x, P = self.x, self.P
        nu = np.array([m.north_m - x[0], m.east_m - x[1]])
        R = np.array([[m.r_nn, m.r_ne], [m.r_ne, m.r_ee]])
        S = P[:2, :2] + R
        K = P[:, :2] @ np.linalg.inv(S)
        if not self.calibrated:
            K[2:] = 0.0
        x += K @ nu
        A = np.eye(4)
        A[:, :2] -= K
        P[:] = A @ P @ A.T + K @ R @ K.T
        x[2] = (x[2] + math.pi) % _TWO_PI - math.pi
        x[3] = min(max(x[3], self._log_min), self._log_max)
        # Vertical: a scalar update of (down, bias).
        s = self.p_dd + m.r_dd
        k0 = self.p_dd / s
        k1 = self.p_du / s if self.calibrated else 0.0
        nu_d = m.down_m - self.down_m
        self.down_m += k0 * nu_d
        self.up_rate_mps += k1 * nu_d
        pdd, pdu, puu = self.p_dd, self.p_du, self.p_uu
        a = 1.0 - k0
        self.p_dd = a * a * pdd + k0 * k0 * m.r_dd
        self.p_du = a * (pdu - k1 * pdd) + k0 * k1 * m.r_dd
        self.p_uu = puu - 2.0 * k1 * pdu + k1 * k1 * pdd + k1 * k1 * m.r_dd

    def _rejected(self, m: Measurement, q: tuple[float, float, float]) -> None:
        """An epoch whose every fix was rejected: a run of them that agree re-anchors the position."""
        nu = np.array([m.north_m - self.x[0], m.east_m - self.x[1]])
        run = self._rejected_run
        run.append((m, nu, q))
        if len(run) > self.settings.reset_after_epochs:
            del run[0]
        if len(run) == self.settings.reset_after_epochs and consistent(run):
            run.clear()
            self._anchor(m)
            self.reset_counter += 1
            self.counters.gnss_resets += 1
            self.last_fused_s = m.latest_s

    # ------------------------------------------------------------------------------------ calibration

    def _calibrate(self, end_s: float) -> None:
        """The closed-form start once the alignment is ready, or when the fixes stop before it is."""
        stopped = end_s - self.last_fused_s > self.settings.gnss_timeout_s
        got = self.alignment.calibration()
        if got is not None:
            self._set(got)
        if self.alignment.ready() or (stopped and got is not None):
            self.calibrated = True
            self.alignment = None  # type: ignore[assignment]

    def _set(self, c: Calibration) -> None:
        x, P = self.x, self.P
        x[2], x[3] = c.angle_rad, c.log_scale
        P[2:, :] = 0.0
        P[:, 2:] = 0.0
        P[2, 2], P[3, 3] = c.var_angle, c.var_log_scale
        self.up_rate_mps, self.p_du, self.p_uu = c.up_rate_mps, 0.0, c.var_up_rate

    # ------------------------------------------------------------------------------------------ output

    def _snapshot(self, end_s: float) -> Snapshot:
        fused = self.last_fused_s
        age = end_s - fused if fused == fused else math.nan
        if fused != fused:
            self.source = INITIALIZING
        else:
            self.source = GNSS if age <= self.settings.gnss_timeout_s else DEAD_RECKONING
        P = self.P
        return Snapshot(
            float(self.x[0]),
            float(self.x[1]),
            self.down_m,
            float(self.x[2]),
            math.exp(float(self.x[3])),
            self._up_m,
            (math.sqrt(max(P[0, 0], 0.0)), math.sqrt(max(P[1, 1], 0.0)), math.sqrt(max(self.p_dd, 0.0))),
            (float(P[0, 0]), float(P[0, 1]), float(P[1, 1])),
            self.source,
            max(age, 0.0) if age == age else math.nan,
            self.gnss_fused,
            self.gnss_rejected,
            self.reset_counter,
        )

    @property
    def angle_deg(self) -> float:
        return math.degrees(cmath.phase(cmath.exp(1j * float(self.x[2]))))
