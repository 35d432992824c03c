"""The GNSS protocols A-D (``runtime.core.protocols``) through the runtime's offline path, beside baselines.

Each flight runs once through the runtime's decoder, tracker and models (``runtime.edge.runner.capture_log``)
and then, per protocol, through a fresh navigator fed that protocol's fixes (``navigate``: the estimates of
``runtime --replay LOG --gnss-...`` with that plan, a test checks it). For every flight and protocol:

- A (GNSS for the first 5 s): the final planar error as % of the whole path, and the final down error;
- B (the first half): the error at the end of the outage, m and % of the outage's own path;
- C (lost from 25% to 75%): the same at the end of the outage, then the jump when the fixes return (the
  position fused with them minus the filter's own prediction for that epoch, in sigmas of the covariance
  published the epoch before), and the fixes rejected after the return;
- D (B, one fix in ten 30 m off): how many of the jumps the filter rejected, and its error against B's;
- A and B: the share of epochs whose true position (north, east, down) is within the published 1-sigma,
  over the dead-reckoned epochs (the calibration target: during GNSS the truth is the fixes themselves, so
  there the share says nothing) and over every epoch.

Baselines on the same flights, from the same per-epoch model outputs: "today's rule", the runtime before
the filter (a 5 s complex least-squares alignment, its angle whole and half its scale, the up-rate offset on
vertical flights, the position reset to the truth at the window's end), on the 5 s before the outage (for A
the first 5 s: today's runtime exactly), and "last fix held still" (the position stays at the last fix).

Filter settings were chosen on validation flights only (the crossval folds' held-out flights, H4 and V9
excepted); the test flights report.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.core.protocols import PROTOCOLS, protocol_plan

# Issue 18's targets.
TARGETS = {
    "B_crossval_pct": 8.0,
    "B_test_pct": 10.0,
    "C_jump_sigmas": 3.0,
    "D_rejected": 0.95,
    "D_vs_B": 0.10,
    "within": (0.58, 0.78),
}
# Today's rule (the runtime's alignment before the filter), as it was: the window, half the scale
# correction within limits, and 0.75 of the window's mean up error on vertical flights.
TODAY_WINDOW_S = 5.0
TODAY_SCALE_SHARE = 0.5
TODAY_SCALE_LIMITS = (0.5, 2.0)
TODAY_UP_OFFSET_SHARE = 0.75
_EPS_S = 0.05


@dataclass(frozen=True)
class Epochs:
    """A run's valid estimates as arrays (positions at each epoch's end, IMU time base)."""

    start_s: np.ndarray
    end_s: np.ndarray
    north: np.ndarray
    east: np.ndarray
    down: np.ndarray
    cov: np.ndarray  # [n, 3] nn, ne, ee
    psi_deg: np.ndarray  # the runtime's relative heading (heading - angle)
    b: np.ndarray  # complex forward - i left (the scalar path: the distance)
    up: np.ndarray  # the model's up (the scalar path: the height model's)
    scale: np.ndarray
    angle_deg: np.ndarray
    rejected: np.ndarray
    source: np.ndarray


def epochs_of(estimates: list, window_s: float) -> Epochs:
    valid = [e for e in estimates if e.valid]

    def col(f) -> np.ndarray:
        return np.array([f(e) for e in valid], np.float64)

    vector = bool(valid) and math.isfinite(valid[0].delta_forward_m)
    b = np.array(
        [
            complex(e.delta_forward_m, -e.delta_left_m) if vector else complex(e.delta_distance_m, 0.0)
            for e in valid
        ]
    )
    start = col(lambda e: e.epoch_start_s)
    return Epochs(
        start,
        start + window_s,
        col(lambda e: e.north_m),
        col(lambda e: e.east_m),
        col(lambda e: e.down_m),
        np.array([e.position_cov_ne_m2 for e in valid], np.float64).reshape(-1, 3),
        col(lambda e: e.heading_deg - e.angle_deg),
        b,
        col(lambda e: e.delta_up_m if vector else e.delta_height_m),
        col(lambda e: e.scale),
        col(lambda e: e.angle_deg),
        np.array([e.gnss_rejected for e in valid], np.int64),
        np.array([e.source for e in valid], dtype=object),
    )


@dataclass(frozen=True)
class Truth:
    t_s: np.ndarray  # on the IMU time base (the flight's IMU-to-truth offset applied)
    north: np.ndarray
    east: np.ndarray
    down: np.ndarray

    @classmethod
    def of(cls, log) -> Truth:
        from runtime.core.timebase import truth_times_s

        tr = log.truth
        ok = np.isfinite(tr.north_m) & np.isfinite(tr.east_m) & np.isfinite(tr.down_m)
        t = truth_times_s(log) + log.imu_to_truth_offset_s
        return cls(t[ok], tr.north_m[ok], tr.east_m[ok], tr.down_m[ok])

    def at(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return tuple(np.interp(t_s, self.t_s, c) for c in (self.north, self.east, self.down))  # type: ignore


def todays_rule(
    ep: Epochs, truth: Truth, anchor: int, vertical: bool, vector: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Today's rule on the window of ``TODAY_WINDOW_S`` before epoch ``anchor``'s end: the positions of the
    epochs after it (north, east, down), from the truth there. The scalar path's (``vector`` False) took the
    angle alone, of the heading: arg sum D exp(-i psi)."""
    t_end = ep.end_s[anchor]
    inside = (ep.start_s >= max(t_end - TODAY_WINDOW_S, truth.t_s[0]) - 1e-6) & (ep.end_s <= t_end + 1e-6)
    idx = np.flatnonzero(inside)
    p = ep.b * np.exp(1j * np.radians(ep.psi_deg))
    n0, e0, d0 = truth.at(ep.start_s[idx])
    n1, e1, d1 = truth.at(ep.end_s[idx])
    disp = (n1 - n0) + 1j * (e1 - e0)
    g = cmath.exp(1j * math.radians(float(ep.angle_deg[anchor])))  # without a course: the filter's angle
    power = float(np.sum(np.abs(p[idx]) ** 2))
    if not vector:
        total = complex(np.sum(disp * np.exp(-1j * np.radians(ep.psi_deg[idx]))))
        if idx.size and abs(total) >= 0.5:
            g = cmath.exp(1j * cmath.phase(total))
    elif idx.size and power > 0 and abs(np.sum(disp * np.exp(-1j * np.angle(p[idx])))) >= 0.5:
        g = complex(np.sum(disp * np.conj(p[idx]))) / power
        lo, hi = TODAY_SCALE_LIMITS
        scale = 1.0 + TODAY_SCALE_SHARE * (min(max(abs(g), lo), hi) - 1.0)
        g = scale * cmath.exp(1j * cmath.phase(g))
    up_offset = (
        TODAY_UP_OFFSET_SHARE * float(np.mean(-(d1 - d0) - ep.up[idx])) if vertical and idx.size else 0.0
    )
    na, ea, da = (float(v) for v in truth.at(t_end))
    after = slice(anchor + 1, None)
    north = na + np.cumsum((g * p[after]).real)
    east = ea + np.cumsum((g * p[after]).imag)
    down = da - np.cumsum(ep.up[after] + up_offset)
    return north, east, down


def _anchor_before(ep: Epochs, t_s: float) -> int:
    """The last epoch ending by ``t_s`` (the last fix before an outage)."""
    return max(int(np.searchsorted(ep.end_s, t_s + _EPS_S, side="right")) - 1, 0)


def _outage(summary, ended_by_fix: bool):
    for o in summary.outages:
        if o.ended_by_fix == ended_by_fix:
            return o
    return None


def _jump(ep: Epochs, r: int) -> tuple[float, float]:
    """The jump at epoch ``r`` (the fixes' return): its planar size and its sigmas in the covariance
    published at epoch r - 1."""
    m = ep.b[r] * cmath.exp(1j * math.radians(ep.psi_deg[r]))
    prior = (
        complex(ep.north[r - 1], ep.east[r - 1])
        + ep.scale[r - 1] * cmath.exp(1j * math.radians(ep.angle_deg[r - 1])) * m
    )
    j = complex(ep.north[r], ep.east[r]) - prior
    nn, ne, ee = ep.cov[r - 1]
    cov = np.array([[nn, ne], [ne, ee]])
    v = np.array([j.real, j.imag])
    sig = float(np.sqrt(v @ np.linalg.solve(cov, v))) if np.linalg.det(cov) > 0 else float("nan")
    return abs(j), sig


def _baselines(ep: Epochs, truth: Truth, o, vertical: bool, vector: bool) -> dict[str, float]:
    """Today's rule and the last fix held, at the outage's end (epoch ``o.last_epoch``)."""
    anchor = _anchor_before(ep, o.from_s)
    last = o.last_epoch
    tn, te, _ = truth.at(ep.end_s[last])
    out = {}
    if last > anchor:
        n, e, _ = todays_rule(ep, truth, anchor, vertical, vector)
        k = last - anchor - 1
        err = math.hypot(n[k] - tn, e[k] - te)
        out["today_m"], out["today_pct"] = err, 100 * err / o.flown_m
    hn, he, _ = truth.at(o.from_s)
    held = math.hypot(hn - tn, he - te)
    out["held_m"], out["held_pct"] = held, 100 * held / o.flown_m
    return out


def flight_figures(capture, log, settings=None) -> dict[str, Any]:
    """Every protocol's figures on one flight (a ``Capture`` of it) and the baselines."""
    from runtime.edge.runner import navigate, summarize

    window_s = capture.models.spec.window_s
    vertical = capture.models.trajectory == "vertical" and capture.models.vector
    truth = Truth.of(log)
    duration_s = (capture.log_end_ns - capture.log_start_ns) / 1e9
    row: dict[str, Any] = {"flight": log.name, "imus": len(log.imus), "duration_s": duration_s}
    series: dict[str, Any] = {}
    for name in PROTOCOLS:
        result = navigate(capture, protocol_plan(name, duration_s), settings)
        s = summarize(log.path, result)
        ep = epochs_of(result.estimates, window_s)
        f: dict[str, Any] = {
            "final_pct": s.final_error_pct,
            "final_m": s.final_error_m,
            "down_m": s.final_down_error_m,
            "flown_m": s.distance_flown_m,
            "fused": s.fixes_fused,
            "rejected": s.fixes_rejected,
            "within_dr": s.dead_reckoning_within_1sigma,
            "within_all": s.position_within_1sigma,
        }
        o = _outage(s, ended_by_fix=name == "C")
        if o is not None:
            f.update(
                outage_from_s=o.from_s,
                outage_to_s=o.to_s,
                outage_flown_m=o.flown_m,
                outage_m=o.error_m,
                outage_pct=o.error_pct,
                outage_sigma_m=o.sigma_m,
            )
            f.update(_baselines(ep, truth, o, vertical, capture.models.vector))
            if name == "C" and o.last_epoch + 1 < len(ep.end_s):
                r = o.last_epoch + 1
                f["jump_m"], f["jump_sigmas"] = _jump(ep, r)
                f["rejected_after_return"] = int(ep.rejected[-1] - ep.rejected[r - 1])
        if name == "A":
            # As the runtime had it: the first 5 s of the IMU clock, the truth reset at their end.
            anchor = _anchor_before(ep, TODAY_WINDOW_S)
            n, e, d = todays_rule(ep, truth, anchor, vertical, capture.models.vector)
            tn, te, td = truth.at(ep.end_s[-1])
            if len(n):
                f["today_final_pct"] = 100 * math.hypot(n[-1] - tn, e[-1] - te) / s.distance_flown_m
                f["today_down_m"] = float(d[-1] - td)
        if name == "D":
            jumped = set(result.jumped_t_s)
            f["jumps"] = len(jumped)
            f["jumps_rejected"] = len(jumped & set(result.rejected_t_s))
        row[name] = f
        series[name] = {
            "t_s": ep.end_s.tolist(),
            "north_m": ep.north.tolist(),
            "east_m": ep.east.tolist(),
            "down_m": ep.down.tolist(),
            "sigma_ned_m": [list(e.position_sigma_m) for e in result.estimates if e.valid],
            "source": ep.source.tolist(),
        }
    b, d = row["B"], row["D"]
    if "outage_m" in b and "outage_m" in d and b["outage_m"] > 0:
        d["vs_B"] = d["outage_m"] / b["outage_m"] - 1.0
    row["_series"] = series
    row["_truth"] = {
        "t_s": truth.t_s.tolist(),
        "north_m": truth.north.tolist(),
        "east_m": truth.east.tolist(),
        "down_m": truth.down.tolist(),
    }
    return row


def run_flight_protocols(log_path: Path, models_dir: Path, model: str | None = None, settings=None) -> dict:
    from runtime.edge.runner import capture_log
    from runtime.flightlog import read_flight

    capture = capture_log(log_path, models_dir, "rda", model=model)
    return flight_figures(capture, read_flight(log_path), settings)


def without_series(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith("_")}
