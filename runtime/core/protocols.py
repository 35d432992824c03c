"""Which GNSS fixes a run gets: the replay options and the evaluation protocols, one definition (numpy only).

A ``GnssPlan`` says, for each fix of a flight log at its flight time t (seconds from the log's first message,
as ``runtime replay`` plays it), whether it is published and where: ``window_s`` keeps the fixes of the first
S seconds only (``--gnss-window S``), each ``outages`` (a, b) drops those with a <= t < b (``--gnss-outage
A:B``), and ``jump_every`` n replaces every n-th kept fix by one ``jump_m`` away in the plane (a spoofed or
multipath fix), in a direction that turns by the golden angle from one jump to the next.

The evaluation protocols (issue 18), of a flight lasting d seconds:

- A: GNSS for the first 5 s, then none (the dataset replays' default, the runtime's first protocol);
- B: GNSS for the first half, then none;
- C: GNSS lost from 25% to 75% of the flight, back for the last quarter;
- D: B with one fix in ten replaced by a 30 m jump.

The replay (``quadnet.runtime.edge.replay``), the offline runner (``quadnet.runtime.edge.runner``) and the
trainer's protocol tables (``quadnet.trainer.protocols``) all apply a plan through ``GnssPlan.apply``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadnet.runtime.core.errors import QuadnetError

PROTOCOLS = ("A", "B", "C", "D")
# A dataset log's replay, unless told otherwise: the truth of the first seconds only (the paper's protocol,
# protocol A): the flights are short, and a drone that loses GNSS after take-off is the product's case.
DATASET_GNSS_WINDOW_S = 5.0
JUMP_EVERY = 10
JUMP_M = 30.0
_GOLDEN_ANGLE_RAD = math.pi * (3.0 - math.sqrt(5.0))


@dataclass(frozen=True)
class GnssPlan:
    window_s: float | None = None  # None: every fix (whatever the log holds)
    outages: tuple[tuple[float, float], ...] = ()
    jump_every: int = 0  # 0: no jumps
    jump_m: float = JUMP_M

    def __post_init__(self) -> None:
        if self.window_s is not None and not (math.isfinite(self.window_s) and self.window_s >= 0):
            raise QuadnetError(f"--gnss-window must be a number of seconds >= 0, got {self.window_s}")
        for a, b in self.outages:
            if not (math.isfinite(a) and math.isfinite(b) and 0 <= a < b):
                raise QuadnetError(f"--gnss-outage {a}:{b}: give START:END seconds with 0 <= START < END")
        if self.jump_every < 0 or not (math.isfinite(self.jump_m) and self.jump_m >= 0):
            raise QuadnetError("jumps: every n-th fix (n >= 0) by a finite distance >= 0")

    @property
    def everything(self) -> bool:
        """Every fix as it is (the plan changes nothing)."""
        return self.window_s is None and not self.outages and not self.jump_every

    def keep(self, t_s: np.ndarray) -> np.ndarray:
        """Which fixes (flight times ``t_s``) are published."""
        t = np.asarray(t_s, np.float64)
        keep = np.ones(t.shape, bool) if self.window_s is None else t < self.window_s
        for a, b in self.outages:
            keep &= ~((t >= a) & (t < b))
        return keep

    def apply(
        self, t_s: np.ndarray, north_m: np.ndarray, east_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(kept mask, north, east with the jumps, jumped mask) of fixes at flight times ``t_s``."""
        keep = self.keep(t_s)
        north = np.array(north_m, np.float64, copy=True)
        east = np.array(east_m, np.float64, copy=True)
        jumped = np.zeros(keep.shape, bool)
        if self.jump_every:
            kept = np.flatnonzero(keep)
            idx = kept[self.jump_every - 1 :: self.jump_every]
            dn, de = self.jump(np.arange(idx.size))
            north[idx] += dn
            east[idx] += de
            jumped[idx] = True
        return keep, north, east, jumped

    def jump(self, j: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
        """The (north, east) offset of the j-th jump (0-based)."""
        angle = _GOLDEN_ANGLE_RAD * np.asarray(j, np.float64)
        return self.jump_m * np.cos(angle), self.jump_m * np.sin(angle)

    def describe(self) -> str:
        parts = ["every fix"] if self.window_s is None else [f"fixes of the first {self.window_s:g} s"]
        parts += [f"none from {a:g} to {b:g} s" for a, b in self.outages]
        if self.jump_every:
            parts.append(f"every {self.jump_every}th fix {self.jump_m:g} m off")
        return ", ".join(parts)


class FixSchedule:
    """A plan applied to a log's fixes one at a time, in log order (a replay, the offline runner): the same
    decisions as ``GnssPlan.apply`` on the whole log. Flight time is from the log's first message."""

    def __init__(self, plan: GnssPlan) -> None:
        self.plan = plan
        self.kept = 0
        self.t0_ns: int | None = None

    def start(self, log_time_ns: int) -> None:
        """Any message's log time (the first one sets the flight's start)."""
        if self.t0_ns is None:
            self.t0_ns = log_time_ns

    def fix(self, log_time_ns: int) -> tuple[float, float] | None:
        """The fix at ``log_time_ns``: None if dropped, else its (north, east) offset (0, 0: as it is)."""
        self.start(log_time_ns)
        assert self.t0_ns is not None
        plan = self.plan
        if not plan.keep(np.array([(log_time_ns - self.t0_ns) / 1e9]))[0]:
            return None
        self.kept += 1
        if plan.jump_every and self.kept % plan.jump_every == 0:
            dn, de = plan.jump(self.kept // plan.jump_every - 1)
            return float(dn), float(de)
        return 0.0, 0.0


def plan_for_log(meta: dict, plan: GnssPlan | None = None) -> GnssPlan:
    """The fixes a replay of a log publishes: ``plan``, else for an imported dataset log (its metadata has
    no ``recorded_by``) its first 5 s (protocol A), for a recording every fix it holds (what the live run
    had)."""
    if plan is not None:
        return plan
    return GnssPlan() if "recorded_by" in meta else GnssPlan(window_s=DATASET_GNSS_WINDOW_S)


def protocol_plan(name: str, duration_s: float) -> GnssPlan:
    """The plan of protocol ``name`` (A-D) on a flight lasting ``duration_s`` seconds."""
    if name == "A":
        return GnssPlan(window_s=DATASET_GNSS_WINDOW_S)
    if name == "B":
        return GnssPlan(window_s=duration_s / 2)
    if name == "C":
        return GnssPlan(outages=((duration_s / 4, 3 * duration_s / 4),))
    if name == "D":
        return GnssPlan(window_s=duration_s / 2, jump_every=JUMP_EVERY)
    raise QuadnetError(f"unknown GNSS protocol {name!r}; choose one of {', '.join(PROTOCOLS)}")


def parse_outage(text: str) -> tuple[float, float]:
    """``A:B`` (seconds) of ``--gnss-outage``."""
    a, sep, b = text.partition(":")
    try:
        if not sep:
            raise ValueError
        out = (float(a), float(b))
    except ValueError:
        raise QuadnetError(f"--gnss-outage {text!r}: give START:END in seconds, e.g. 20:40") from None
    GnssPlan(outages=(out,))
    return out
