"""The GNSS fix as the filter fuses it: buffered, moved to the epoch's end, gated, combined, counted.

Fixes come at any rate (the dataset's at 10 Hz), late or out of order (each carries its time on the IMU
clock); the filter's state is at each epoch's end. So every fix waits in a bounded buffer until the epoch
it falls in closes, and is then moved to that epoch's end by the displacement the filter predicted for the
rest of the epoch (and, for a fix that arrived after its own epoch closed, for the epochs since: up to
``fix_max_age_s``), its noise grown by that displacement's variance and a term for the path within an epoch
not being straight. A fix older than that, or that far ahead of the clock, is stale (counted).

Each moved fix is gated on its own (PX4 EKF2's innovation test): its innovation against the predicted
position, chi-square with 3 degrees of freedom on (north, east, down) against the prediction's covariance
plus its own, over ``gate_chi2``: rejected and counted. The epoch's accepted fixes are combined into one
measurement, their weighted mean, whose noise is their mean noise, not a tenth of it: ten fixes a second from
one receiver share their errors (and the model's displacement they were moved by), and fusing them as
independent makes a filter over-confident. Before the filter is calibrated (its angle may be anything then),
each epoch's fixes are checked against their own median instead (one spoofed fix cannot anchor the flight).

When every fix of ``reset_after_epochs`` epochs in a row is rejected but they agree among themselves (each
epoch's within the distance the drone can have flown of the one before), it is the filter that is off: the
position is re-anchored on them and the calibration starts again from them (a reset, as EKF2 resets to
GNSS), and ``reset_counter`` bumped.

Plain Python floats throughout: a handful of fixes an epoch, where numpy's per-call cost would dominate.
"""

from __future__ import annotations

import collections
import itertools
import math
from dataclasses import dataclass

_EPS_S = 1e-6

# A fix as buffered: (t s, north, east, down, horizontal variance, vertical variance).
Fix = tuple[float, float, float, float, float, float]
# A moved fix: (north, east, down, r_nn, r_ne, r_ee, r_dd, t): at the epoch's end, with its noise.
Moved = tuple[float, float, float, float, float, float, float, float]


@dataclass(frozen=True, slots=True)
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
    """Fixes waiting for their epoch (bounded: when full, the oldest arrival goes)."""

    def __init__(self, capacity: int) -> None:
        self.fixes: collections.deque[Fix] = collections.deque(maxlen=capacity)

    def add(self, fix: Fix) -> bool:
        """False when the buffer was full and its oldest fix went."""
        full = len(self.fixes) == self.fixes.maxlen
        self.fixes.append(fix)
        return not full

    def take(self, until_s: float) -> list[Fix]:
        """The fixes at or before ``until_s``, out of the buffer."""
        fixes = self.fixes
        if not fixes:
            return []
        limit = until_s + _EPS_S
        if max(f[0] for f in fixes) <= limit:  # the common case: every fix is due
            due = list(fixes)
            fixes.clear()
            return due
        due = [f for f in fixes if f[0] <= limit]
        if due:
            rest = [f for f in fixes if f[0] > limit]
            fixes.clear()
            fixes.extend(rest)
        return due


# One epoch as the history keeps it: (start s, end s, step north, step east, q_nn, q_ne, q_ee, up, var_up,
# the model's M north, east): the step is the calibration times M.
Step = tuple[float, float, float, float, float, float, float, float, float, float, float]


class EpochHistory:
    """The last epochs' predicted steps, to move a fix from its time to the current epoch's end."""

    def __init__(self, length: int) -> None:
        self.steps: collections.deque[Step] = collections.deque(maxlen=length)

    def push(self, step: Step) -> None:
        self.steps.append(step)

    @property
    def start_s(self) -> float:
        """The oldest epoch's start (a fix before it cannot be moved)."""
        return self.steps[0][0] if self.steps else float("inf")

    def recalibrate(self, gain: complex) -> None:
        """The steps again with a new calibration (scale * exp(i angle))."""
        self.steps = collections.deque(
            (
                (t0, t1, (gain * complex(mr, mi)).real, (gain * complex(mr, mi)).imag, *rest, mr, mi)
                for t0, t1, _, _, *rest, mr, mi in self.steps
            ),
            maxlen=self.steps.maxlen,
        )

    def move(self, fix: Fix, end_s: float, shift_sigma_mps: float) -> Moved:
        """The fix moved to ``end_s`` by each epoch's step for the share of it after the fix, with the
        steps' covariance (that share of it: conservative) and the path-not-straight term added."""
        t, north, east, down, vh, vv = fix
        steps = self.steps
        last = steps[-1] if steps else None
        if last is not None and last[0] <= t < last[1]:  # the common case: a fix of the closing epoch
            t0, t1, dn, de, q_nn, q_ne, q_ee, du, v_up = last[:9]
            frac = (t1 - t) / (t1 - t0)
            sn, se, qnn, qne, qee, up, vup = (
                frac * dn,
                frac * de,
                frac * q_nn,
                frac * q_ne,
                frac * q_ee,
                frac * du,
                frac * v_up,
            )
        else:
            sn = se = qnn = qne = qee = up = vup = 0.0
            for t0, t1, dn, de, q_nn, q_ne, q_ee, du, v_up, _, _ in reversed(steps):
                if t1 <= t:
                    break
                span = t1 - t0
                frac = 1.0 if t <= t0 else (t1 - t) / span if span > 0 else 0.0
                sn += frac * dn
                se += frac * de
                qnn += frac * q_nn
                qne += frac * q_ne
                qee += frac * q_ee
                up += frac * du
                vup += frac * v_up
        extra = shift_sigma_mps * (end_s - t)
        extra *= extra
        return (
            north + sn,
            east + se,
            down - up,
            vh + qnn + extra,
            qne,
            vh + qee + extra,
            vv + vup + extra,
            t,
        )


def chi2(
    m: Moved, ref_n: float, ref_e: float, ref_d: float, p_nn: float, p_ne: float, p_ee: float, p_dd: float
) -> float:
    """A moved fix's chi-square against a reference position with covariance (planar 2x2, down apart)."""
    dn, de, dd = m[0] - ref_n, m[1] - ref_e, m[2] - ref_d
    s_nn, s_ne, s_ee, s_dd = p_nn + m[3], p_ne + m[4], p_ee + m[5], p_dd + m[6]
    det = s_nn * s_ee - s_ne * s_ne
    if not (det > 0 and s_dd > 0):
        return float("inf")
    return (s_ee * dn * dn - 2.0 * s_ne * dn * de + s_nn * de * de) / det + dd * dd / s_dd


def combine(moved: list[Moved]) -> Measurement:
    """Fixes as one measurement: weighted mean (weights: each fix's inverse noise), mean noise."""
    w_sum = wd_sum = 0.0
    n = e = d = r_nn = r_ne = r_ee = r_dd = 0.0
    latest = -float("inf")
    for m in moved:
        w = 2.0 / (m[3] + m[5])
        wd = 1.0 / m[6]
        w_sum += w
        wd_sum += wd
        n += w * m[0]
        e += w * m[1]
        r_nn += w * m[3]
        r_ne += w * m[4]
        r_ee += w * m[5]
        d += wd * m[2]
        r_dd += wd * m[6]
        if m[7] > latest:
            latest = m[7]
    return Measurement(
        n / w_sum,
        e / w_sum,
        d / wd_sum,
        r_nn / w_sum,
        r_ne / w_sum,
        r_ee / w_sum,
        r_dd / wd_sum,
        latest,
        len(moved),
    )


def consistent(run: list[tuple[Measurement, float]]) -> bool:
    """Rejected measurements of successive epochs (each with the most the drone can have travelled in its
    epoch: the model's distance at the largest scale) that agree among themselves: each within that travel
    (and three sigmas of both noises) of the one before. Whatever the filter's calibration says: when it is
    the filter that is off (its angle wrong), the fixes still trace a drone's path."""
    for (a, _), (b, travel_m) in itertools.pairwise(run):
        gap = math.hypot(b.north_m - a.north_m, b.east_m - a.east_m)
        if gap > travel_m + 3.0 * math.sqrt(0.5 * (a.r_nn + a.r_ee + b.r_nn + b.r_ee)):
            return False
    return True
