"""One drone's navigation filter: an extended Kalman filter on the models' epoch displacements and GNSS fixes.

State, at each epoch's end (NED, from the flight start):

    planar   x = [north m, east m, angle rad, log scale]     covariance P (4 x 4)
    vertical y = [down m, up-rate bias m/s]                   covariance (2 x 2)

The planar and vertical parts share nothing (neither the propagation nor a fix couples them), so they are kept
apart: the same filter at a fraction of the cost, written out in Python floats (a 4 x 4 covariance is where
numpy's per-call cost exceeds the arithmetic). Each epoch's motion
(``quadnet.runtime.edge.navigation.motion``: the displacement model's vector, or the scalar distance along the
heading) propagates it, TLIO- and AirIO-style, with its covariance as the process noise:

    north + i east += exp(log scale + i angle) * M,     down -= up + bias * dt,

so the Jacobians are d/d angle = i * step and d/d log scale = step; angle, log scale and bias walk randomly.
Each epoch's fixes then update it (``quadnet.runtime.edge.navigation.gnss``). The phases, as ``source`` says
them:

- "initializing": no fix yet. The angle is the sensors' own heading at start (``no_fix_angle_sigma_deg``),
  the scale 1, the position from the origin: the runtime without GNSS, as before.
- the first fixes anchor the position; until the calibration's closed-form start
  (``quadnet.runtime.edge.navigation.alignment``) has enough epochs, the fixes move the position only;
- then the filter proper: every fix refines position, angle, scale and up rate ("gnss"), and when fixes
  stop it dead-reckons from that state with its covariance growing ("dead_reckoning"); the first fix fused
  after that re-anchors it (``reset_counter``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from quadnet.runtime.edge.diagnostics import Counters
from quadnet.runtime.edge.navigation.alignment import Alignment, Calibration
from quadnet.runtime.edge.navigation.gnss import (
    EpochHistory,
    FixBuffer,
    Measurement,
    chi2,
    combine,
    consistent,
)
from quadnet.runtime.edge.navigation.motion import EpochMotion
from quadnet.runtime.edge.settings import NavigationSettings

INITIALIZING, GNSS, DEAD_RECKONING = "initializing", "gnss", "dead_reckoning"
_EPS_S = 1e-6
SOURCES = (INITIALIZING, GNSS, DEAD_RECKONING)
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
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
        self.x = [0.0, 0.0, 0.0, 0.0]  # north, east, angle, log scale
        self.P = [[0.0] * 4 for _ in range(4)]
        self.P[2][2] = math.radians(s.no_fix_angle_sigma_deg) ** 2
        self.P[3][3] = s.scale_prior_sigma**2
        u_sigma = s.up_rate_prior_sigma_mps if up_rate else s.level_up_rate_prior_sigma_mps
        self._up_rate_prior_var = u_sigma**2
        self.down_m = 0.0
        self.up_rate_mps = 0.0
        self.p_dd, self.p_du, self.p_uu = 0.0, 0.0, u_sigma**2
        self.alignment: Alignment | None = Alignment(s, u_sigma)
        self.fixes = FixBuffer(s.fix_buffer)
        self.history = EpochHistory(max(2, math.ceil(s.fix_max_age_s) + 2))
        self.anchored = False
        self.calibrated = False
        self.last_fused_s = math.nan  # the latest fused fix's time
        self.last_fusion_s = (
            math.nan
        )  # the end of the last epoch that fused one (a late link's fixes are old)
        self.last_end_s = 0.0
        self.epochs = 0
        self.source = INITIALIZING
        self.gnss_fused = 0
        self.gnss_rejected = 0
        self.reset_counter = 0
        # The times of rejected fixes, where an evaluation asks for them (a list; None: not kept).
        self.rejected_times: list[float] | None = None
        self._rejected_run: list[tuple[Measurement, float]] = []
        self._up_m = 0.0
        self._log_min, self._log_max = math.log(s.scale_min), math.log(s.scale_max)
        self._walk = (math.radians(s.angle_walk_deg) ** 2, s.scale_walk**2, s.up_rate_walk_mps**2)
        self._scale_prior_var = s.scale_prior_sigma**2
        self._vh = s.default_fix_sigma_m**2
        self._vv = s.default_fix_vertical_sigma_m**2

    @property
    def north_m(self) -> float:
        return self.x[0]

    @property
    def east_m(self) -> float:
        return self.x[1]

    # ------------------------------------------------------------------------------------------ input

    def add_fix(
        self, t_s: float, north_m: float, east_m: float, down_m: float, sigma_h_m: float, sigma_v_m: float
    ) -> None:
        """One GNSS fix at ``t_s`` on the IMU time base (NaN sigma: the default fix noise)."""
        s = self.settings
        if not (self.last_end_s - s.fix_max_age_s <= t_s <= self.last_end_s + 2 * s.fix_max_age_s):
            self.counters.gnss_stale += 1  # too old to place, or a clock far ahead of the IMUs'
            return
        vh = sigma_h_m * sigma_h_m if sigma_h_m == sigma_h_m else self._vh
        vv = sigma_v_m * sigma_v_m if sigma_v_m == sigma_v_m else self._vv
        if not self.fixes.add((t_s, north_m, east_m, down_m, vh, vv)):
            self.counters.gnss_stale += 1  # the buffer's oldest went

    # ------------------------------------------------------------------------------------------ epoch

    def step(self, motion: EpochMotion, reference_deg: float) -> Snapshot:
        """Propagate by one epoch's motion, fuse the fixes up to its end; the state at its end."""
        if not self.anchored and not self.calibrated:
            # No fix yet: the sensors' own heading at start, as the runtime without GNSS.
            self.x[2] = math.radians(reference_deg) if math.isfinite(reference_deg) else 0.0
        self._propagate(motion)
        self._fuse(motion.end_s, self.settings.scale_max * abs(motion.model_ne))
        if self.alignment is not None and self.anchored:
            self.alignment.add_epoch(motion)
            self._calibrate(motion.end_s)
        self.last_end_s = motion.end_s
        self.epochs += 1
        return self._snapshot(motion.end_s)

    def _propagate(self, m: EpochMotion) -> tuple[float, float, float]:
        x, P = self.x, self.P
        a, log_s = x[2], x[3]
        scale = math.exp(log_s)
        ca, sa = math.cos(a), math.sin(a)
        mr, mi = m.model_ne.real, m.model_ne.imag
        sr = scale * (ca * mr - sa * mi)  # the step: scale * exp(i a) * M
        si = scale * (sa * mr + ca * mi)
        x[0] += sr
        x[1] += si
        # P = F P F^T, F = I + G with G's only non-zeros d(north, east)/d(angle, log scale):
        # (-si, sr) and (sr, si). W = G P (rows 0, 1).
        g02, g12, g03, g13 = -si, sr, sr, si
        p2, p3 = P[2], P[3]
        w0 = [g02 * p2[j] + g03 * p3[j] for j in range(4)]
        w1 = [g12 * p2[j] + g13 * p3[j] for j in range(4)]
        p0, p1 = P[0], P[1]
        p00 = p0[0] + 2.0 * w0[0] + g02 * w0[2] + g03 * w0[3]
        p01 = p0[1] + w0[1] + w1[0] + g02 * w1[2] + g03 * w1[3]
        p11 = p1[1] + 2.0 * w1[1] + g12 * w1[2] + g13 * w1[3]
        p02, p03 = p0[2] + w0[2], p0[3] + w0[3]
        p12, p13 = p1[2] + w1[2], p1[3] + w1[3]
        s2 = scale * scale
        nn, ne, ee = m.var_nn, m.cov_ne, m.var_ee
        q = (
            s2 * (ca * ca * nn - 2.0 * ca * sa * ne + sa * sa * ee),
            s2 * (ca * sa * (nn - ee) + (ca * ca - sa * sa) * ne),
            s2 * (sa * sa * nn + 2.0 * ca * sa * ne + ca * ca * ee),
        )
        dt = m.end_s - m.start_s
        elapsed = max(m.end_s - self.last_end_s, dt) if self.epochs else dt
        walk_a, walk_s, walk_u = self._walk
        P[0] = [p00 + q[0], p01 + q[1], p02, p03]
        P[1] = [p01 + q[1], p11 + q[2], p12, p13]
        p2[0], p2[1], p3[0], p3[1] = p02, p12, p03, p13
        p2[2] += walk_a * elapsed
        tau = self.settings.scale_time_constant_s
        if tau > 0:
            # The log scale reverts to the model's own (0) with this time constant: its prior is the
            # process's stationary spread (a model unbiased over flights, whose speed bias wanders within
            # one but does not persist).
            phi = math.exp(-elapsed / tau)
            x[3] *= phi
            for j in range(3):
                P[j][3] *= phi
                p3[j] *= phi
            p3[3] = phi * phi * p3[3] + self._scale_prior_var * (1.0 - phi * phi) + walk_s * elapsed
        else:
            p3[3] += walk_s * elapsed
        # Vertical: down -= up + bias * dt.
        up = m.up_m + self.up_rate_mps * dt
        self.down_m -= up
        self._up_m = up
        pdd, pdu, puu = self.p_dd, self.p_du, self.p_uu
        self.p_dd = pdd - 2.0 * dt * pdu + dt * dt * puu + m.var_up
        self.p_du = pdu - dt * puu
        self.p_uu = puu + walk_u * elapsed
        # A fix is moved by this step: its variance is the model's plus the calibration's (J Pcal J^T).
        paa, pal, pll = p2[2], p2[3], p3[3]
        h_nn = q[0] + paa * si * si - 2.0 * pal * si * sr + pll * sr * sr
        h_ne = q[1] - paa * si * sr + pal * (sr * sr - si * si) + pll * sr * si
        h_ee = q[2] + paa * sr * sr + 2.0 * pal * sr * si + pll * si * si
        v_up = m.var_up + dt * dt * puu
        self.history.push((m.start_s, m.end_s, sr, si, h_nn, h_ne, h_ee, up, v_up, mr, mi))
        return q

    # ------------------------------------------------------------------------------------------ fixes

    def _fuse(self, end_s: float, travel_m: float) -> None:
        """The fixes up to ``end_s`` (``travel_m``: the most the drone can have flown this epoch)."""
        fixes = self.fixes.take(end_s)
        if not fixes:
            return
        s = self.settings
        # Older than the history (or before the first epoch): no steps to move it by.
        oldest = max(end_s - s.fix_max_age_s, self.history.start_s - _EPS_S)
        shift = s.fix_shift_sigma_mps
        move = self.history.move
        pairs = [(f, move(f, end_s, shift)) for f in fixes if f[0] >= oldest]
        moved = [m for _, m in pairs]
        if len(moved) < len(fixes):
            self.counters.gnss_stale += len(fixes) - len(moved)
            if not moved:
                return
        if self.calibrated:
            ref_n, ref_e, ref_d = self.x[0], self.x[1], self.down_m
            P = self.P
            p_nn, p_ne, p_ee, p_dd = P[0][0], P[0][1], P[1][1], self.p_dd
        else:
            # Before the calibration the prediction may point anywhere (the angle is unknown): the
            # epoch's fixes are checked against their own median (as uncertain as a median fix).
            ref_n, ref_e, ref_d = (_median([m[k] for m in moved]) for k in range(3))
            p_nn, p_ee, p_dd = (_median([m[k] for m in moved]) for k in (3, 5, 6))
            p_ne = 0.0
        gate = s.gate_chi2
        passed = [chi2(m, ref_n, ref_e, ref_d, p_nn, p_ne, p_ee, p_dd) <= gate for m in moved]
        keep = [m for m, ok in zip(moved, passed, strict=True) if ok]
        rejected = len(moved) - len(keep)
        if rejected:
            self.gnss_rejected += rejected
            self.counters.gnss_rejected += rejected
            if self.rejected_times is not None:
                self.rejected_times.extend(m[7] for m, ok in zip(moved, passed, strict=True) if not ok)
        if not keep:
            self._rejected(combine(moved), travel_m)
            return
        self._rejected_run.clear()
        if self.alignment is not None:
            for (f, _), ok in zip(pairs, passed, strict=True):
                if ok:
                    self.alignment.add_fix(*f)
        meas = combine(keep)
        self.gnss_fused += meas.count
        self.counters.gnss_fused += meas.count
        if not self.anchored:
            self._anchor(meas)
        else:
            self._update(meas)
        if self.source == DEAD_RECKONING or (self.source == INITIALIZING and self.epochs):
            self.reset_counter += 1  # the position jumps to the fixes: a consumer must not integrate it
        if not self.last_fused_s >= meas.latest_s:  # (NaN before the first)
            self.last_fused_s = meas.latest_s
        self.last_fusion_s = end_s

    def _anchor(self, m: Measurement) -> None:
        """The position set on the fixes (the first ones, or a reset)."""
        x, P = self.x, self.P
        x[0], x[1] = m.north_m, m.east_m
        P[0] = [m.r_nn, m.r_ne, 0.0, 0.0]
        P[1] = [m.r_ne, m.r_ee, 0.0, 0.0]
        P[2][0] = P[2][1] = P[3][0] = P[3][1] = 0.0
        self.down_m, self.p_dd, self.p_du = m.down_m, m.r_dd, 0.0
        self.anchored = True

    def _update(self, m: Measurement) -> None:
        """The Kalman update on one combined fix; before the calibration, of the position only."""
        x, P = self.x, self.P
        if not self.calibrated:  # the angle and scale are not learned yet: no cross-covariance
            P[0][2] = P[0][3] = P[1][2] = P[1][3] = P[2][0] = P[2][1] = P[3][0] = P[3][1] = 0.0
        s_nn, s_ne, s_ee = P[0][0] + m.r_nn, P[0][1] + m.r_ne, P[1][1] + m.r_ee
        det = s_nn * s_ee - s_ne * s_ne
        i_nn, i_ne, i_ee = s_ee / det, -s_ne / det, s_nn / det  # S^-1
        nu_n, nu_e = m.north_m - x[0], m.east_m - x[1]
        # K = U S^-1 with U = P[:, :2]; x += K nu; P -= U S^-1 U^T.
        U = [(P[i][0], P[i][1]) for i in range(4)]
        K = [(u0 * i_nn + u1 * i_ne, u0 * i_ne + u1 * i_ee) for u0, u1 in U]
        for i in range(4):
            x[i] += K[i][0] * nu_n + K[i][1] * nu_e
        for i in range(4):
            ki0, ki1 = K[i]
            row = P[i]
            for j in range(i, 4):
                v = row[j] - (ki0 * U[j][0] + ki1 * U[j][1])
                row[j] = v
                P[j][i] = v
        x[2] = (x[2] + math.pi) % _TWO_PI - math.pi
        x[3] = min(max(x[3], self._log_min), self._log_max)
        # Vertical: a scalar update of (down, bias).
        pdd, pdu, puu = self.p_dd, self.p_du, self.p_uu
        if not self.calibrated:
            pdu = 0.0
        sd = pdd + m.r_dd
        nu_d = m.down_m - self.down_m
        self.down_m += pdd / sd * nu_d
        self.up_rate_mps += pdu / sd * nu_d
        self.p_dd = pdd - pdd * pdd / sd
        self.p_du = pdu - pdd * pdu / sd
        self.p_uu = puu - pdu * pdu / sd

    def _rejected(self, m: Measurement, travel_m: float) -> None:
        """An epoch whose every fix was rejected: a run of them that agree among themselves resets the
        filter on them: the position re-anchored, the calibration started again from these fixes on."""
        run = self._rejected_run
        run.append((m, travel_m))
        if len(run) > self.settings.reset_after_epochs:
            del run[0]
        if len(run) == self.settings.reset_after_epochs and consistent(run):
            run.clear()
            self._anchor(m)
            s = self.settings
            self.calibrated = False
            self.alignment = Alignment(s, math.sqrt(self._up_rate_prior_var))
            self.P[2][2] = max(self.P[2][2], math.radians(s.no_fix_angle_sigma_deg) ** 2)
            self.P[3][3] = max(self.P[3][3], s.scale_prior_sigma**2)
            self.reset_counter += 1
            self.counters.gnss_resets += 1
            self.last_fused_s = m.latest_s
            self.last_fusion_s = self.history.steps[-1][1]

    # ------------------------------------------------------------------------------------ calibration

    def _calibrate(self, end_s: float) -> None:
        """The closed-form start once the alignment is ready, or when the fixes stop before it is."""
        assert self.alignment is not None
        stopped = end_s - self.last_fusion_s > self.settings.gnss_timeout_s
        got = self.alignment.calibration()
        if got is not None:
            self._set(got)
        if self.alignment.ready() or (stopped and got is not None):
            self.calibrated = True
            # The position again from the latest fix, moved by the calibrated steps (before, they were
            # moved with the provisional angle).
            gain = math.exp(self.x[3]) * complex(math.cos(self.x[2]), math.sin(self.x[2]))
            self.history.recalibrate(gain)
            latest = self.alignment.latest_fix()
            if latest is not None and latest[0] >= self.history.start_s:
                moved = self.history.move(latest, end_s, self.settings.fix_shift_sigma_mps)
                self._anchor(combine([moved]))
            self.alignment = None

    def _set(self, c: Calibration) -> None:
        x, P = self.x, self.P
        x[2], x[3] = c.angle_rad, c.log_scale
        for i in range(4):
            for j in (2, 3):
                P[i][j] = P[j][i] = 0.0
        P[2][2], P[3][3] = c.var_angle, c.var_log_scale
        self.up_rate_mps, self.p_du, self.p_uu = c.up_rate_mps, 0.0, c.var_up_rate

    # ------------------------------------------------------------------------------------------ output

    def _snapshot(self, end_s: float) -> Snapshot:
        fused = self.last_fused_s
        if fused != fused:
            self.source, age = INITIALIZING, math.nan
        else:
            age = max(end_s - fused, 0.0)
            recent = end_s - self.last_fusion_s <= self.settings.gnss_timeout_s
            self.source = GNSS if recent else DEAD_RECKONING
        P, x = self.P, self.x
        return Snapshot(
            x[0],
            x[1],
            self.down_m,
            x[2],
            math.exp(x[3]),
            self._up_m,
            (math.sqrt(max(P[0][0], 0.0)), math.sqrt(max(P[1][1], 0.0)), math.sqrt(max(self.p_dd, 0.0))),
            (P[0][0], P[0][1], P[1][1]),
            self.source,
            age,
            self.gnss_fused,
            self.gnss_rejected,
            self.reset_counter,
        )


def _median(values: list[float]) -> float:
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])
