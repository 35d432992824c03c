"""The GNSS fix as the filter fuses it: buffered, moved to the epoch's end, gated, combined, counted.

Fixes come at any rate (the dataset's at 10 Hz), late or out of order (each carries its time on the IMU
clock); the filter's state is at each epoch's end. So every fix waits in a bounded buffer until the epoch
it falls in closes, and is then moved to that epoch's end by the displacement the model gives for the rest
of the epoch (and, for a fix that arrived after its own epoch closed, for the epochs since: up to
``fix_max_age_s``), its noise grown by that displacement's variance and a term for the path within an epoch
not being straight. A fix older than that, or that far ahead of the clock, is stale (counted).

Each moved fix is gated on its own (PX4 EKF2's innovation test): its innovation against the predicted
position, chi-square with 3 degrees of freedom on (north, east, down) against the prediction's covariance
plus its own, over ``gate_chi2``: rejected and counted. The epoch's accepted fixes are combined into one
measurement, their weighted mean, whose noise is their mean noise, not a tenth of it: ten fixes a second from
one receiver share their errors (and the model's displacement they were moved by), and fusing them as
independent makes a filter over-confident. Before the filter has a position, the first epoch's fixes are
checked against their own median instead (one spoofed fix cannot anchor the flight).

When every fix of ``reset_after_epochs`` epochs in a row is rejected but they agree among themselves (they
move as the model says the drone moves), it is the filter that is off: the position is re-anchored on them
(a reset, as EKF2 resets to GNSS), and ``reset_counter`` bumped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.edge.settings import NavigationSettings

_EPS_S = 1e-6
# The chi-square (2 dof) within which rejected fixes of successive epochs agree among themselves (99.9%).
_CONSISTENT_CHI2 = 13.8


@dataclass(frozen=True)
class Measurement:
    """An epoch's fixes combined at its end: position and noise, plus what went into it."""

    north_m: float
    east_m: float
    down_m: float
    r_nn: float  # planar noise covariance
    r_ne: float
    r_ee: float
    r_dd: float
    latest_s: float  # the latest fix time among them
    count: int


class FixBuffer:
    """Fixes waiting for their epoch (preallocated; when full the oldest arrival goes)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.data = np.zeros((capacity, 6))  # t, north, east, down, var horizontal, var vertical
        self.size = 0

    def add(self, row: tuple[float, float, float, float, float, float]) -> bool:
        """False when the buffer was full and its oldest fix went."""
        full = self.size == self.capacity
        if full:
            self.data[:-1] = self.data[1:]
            self.size -= 1
        self.data[self.size] = row
        self.size += 1
        return not full

    def take(self, until_s: float) -> np.ndarray:
        """The fixes at or before ``until_s``, out of the buffer (rows as stored)."""
        live = self.data[: self.size]
        due = live[:, 0] <= until_s + _EPS_S
        if not due.any():
            return live[:0]
        taken = live[due].copy()
        rest = live[~due]
        self.data[: len(rest)] = rest
        self.size = len(rest)
        return taken


class EpochHistory:
    """The last epochs' calibrated steps, to move a fix from its time to the current epoch's end."""

    def __init__(self, length: int) -> None:
        self.length = length
        self.t0 = np.full(length, np.inf)
        self.t1 = np.full(length, np.inf)
        self.step = np.zeros(length, complex)  # the planar step (north + i east)
        self.q = np.zeros((length, 3))  # its covariance (nn, ne, ee)
        self.up = np.zeros(length)  # the up the position moved by
        self.var_up = np.zeros(length)
        self._next = 0

    def push(
        self, t0: float, t1: float, step: complex, q: tuple[float, float, float], up: float, var_up: float
    ) -> None:
        i = self._next
        self.t0[i], self.t1[i], self.step[i] = t0, t1, step
        self.q[i] = q
        self.up[i], self.var_up[i] = up, var_up
        self._next = (i + 1) % self.length

    def oldest_s(self) -> float:
        finite = self.t0[np.isfinite(self.t0)]
        return float(finite.min()) if finite.size else np.inf

    def shifts(self, t_s: np.ndarray, end_s: float, shift_sigma_mps: float) -> tuple[np.ndarray, ...]:
        """For fixes at ``t_s``: the planar step to ``end_s`` and its covariance, the up step and its
        variance (each epoch counted for the share of it after the fix)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            span = self.t1 - self.t0
            frac = (self.t1[None, :] - np.maximum(t_s[:, None], self.t0[None, :])) / span[None, :]
        frac = np.where(np.isfinite(frac), np.clip(frac, 0.0, 1.0), 0.0)
        step = frac @ self.step
        q = frac @ self.q
        extra = (shift_sigma_mps * (end_s - t_s)) ** 2
        q[:, 0] += extra
        q[:, 2] += extra
        return step, q, frac @ self.up, frac @ self.var_up + extra


def moved_fixes(
    rows: np.ndarray, history: EpochHistory, end_s: float, settings: NavigationSettings
) -> tuple[np.ndarray, ...]:
    """The fixes moved to ``end_s``: (north, east, down, r_nn, r_ne, r_ee, r_dd, t), one value per fix."""
    t = rows[:, 0]
    step, q, up, var_up = history.shifts(t, end_s, settings.fix_shift_sigma_mps)
    north = rows[:, 1] + step.real
    east = rows[:, 2] + step.imag
    down = rows[:, 3] - up
    return north, east, down, rows[:, 4] + q[:, 0], q[:, 1], rows[:, 4] + q[:, 2], rows[:, 5] + var_up, t


def chi2(
    dn: np.ndarray,
    de: np.ndarray,
    dd: np.ndarray,
    s_nn: np.ndarray,
    s_ne: np.ndarray,
    s_ee: np.ndarray,
    s_dd: np.ndarray,
) -> np.ndarray:
    """Each innovation's chi-square against its covariance (planar 2x2, down apart)."""
    det = s_nn * s_ee - s_ne * s_ne
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (s_ee * dn * dn - 2.0 * s_ne * dn * de + s_nn * de * de) / det + dd * dd / s_dd
    return np.where(np.isfinite(out), out, np.inf)


def combine(moved: tuple[np.ndarray, ...], keep: np.ndarray) -> Measurement:
    """The kept fixes as one measurement: weighted mean (weights: each fix's inverse noise), mean noise."""
    north, east, down, r_nn, r_ne, r_ee, r_dd, t = (v[keep] for v in moved)
    w = 1.0 / (0.5 * (r_nn + r_ee))
    w /= w.sum()
    wd = 1.0 / r_dd
    wd /= wd.sum()
    return Measurement(
        float(w @ north),
        float(w @ east),
        float(wd @ down),
        float(w @ r_nn),
        float(w @ r_ne),
        float(w @ r_ee),
        float(wd @ r_dd),
        float(t.max()),
        int(keep.sum()),
    )


def consistent(run: list[tuple[Measurement, np.ndarray, tuple[float, float, float]]]) -> bool:
    """Rejected measurements of successive epochs (each with its innovation and the epoch's step
    covariance) that agree: each innovation within the chi-square of the last one, given both noises and
    the steps between."""
    last, last_nu, _ = run[-1]
    q_between = np.zeros(3)
    for m, nu, q in reversed(run[:-1]):
        q_between += q
        s_nn = m.r_nn + last.r_nn + q_between[0]
        s_ne = m.r_ne + last.r_ne + q_between[1]
        s_ee = m.r_ee + last.r_ee + q_between[2]
        d = nu - last_nu
        det = s_nn * s_ee - s_ne * s_ne
        if (
            det <= 0
            or (s_ee * d[0] ** 2 - 2 * s_ne * d[0] * d[1] + s_nn * d[1] ** 2) / det > _CONSISTENT_CHI2
        ):
            return False
    return True
