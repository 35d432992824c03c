"""The GNSS protocols A-D (``quadnet.runtime.core.protocols``) through the runtime's offline path, beside
baselines.

Each flight runs once through the runtime's decoder, tracker and models
(``quadnet.runtime.edge.runner.capture_log``) and then, per protocol, through a fresh navigator fed that
protocol's fixes (``navigate``: the estimates of ``runtime --replay LOG --gnss-...`` with that plan, a test
checks it). For every flight and protocol:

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

from quadnet.runtime.core.protocols import PROTOCOLS, protocol_plan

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
        from quadnet.runtime.core.timebase import truth_times_s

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
    from quadnet.runtime.edge.runner import navigate, summarize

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
            "epochs": len(ep.end_s),
            "dr_epochs": int(np.sum(ep.source == "dead_reckoning")),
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
                # Every fix offered after the outage (on the IMU clock: its end plus the offset) fused?
                back_s = 0.75 * duration_s + log.imu_to_truth_offset_s
                before = max(int(np.searchsorted(ep.end_s, back_s, side="right")) - 1, 0)
                f["rejected_after_return"] = int(ep.rejected[-1] - ep.rejected[before])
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
    from quadnet.runtime.edge.runner import capture_log
    from quadnet.runtime.flightlog import read_flight

    capture = capture_log(log_path, models_dir, "rda", model=model)
    return flight_figures(capture, read_flight(log_path), settings)


def without_series(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith("_")}


# ------------------------------------------------------------------------------------------------ reports

PROTOCOLS_MD = "protocols.md"
CROSSVAL_BEGIN, CROSSVAL_END = "<!-- protocols crossval: begin -->", "<!-- protocols crossval: end -->"
TEST_BEGIN, TEST_END = "<!-- protocols test flights: begin -->", "<!-- protocols test flights: end -->"
HEADER = """# Navigating with GNSS while it lasts: protocols A-D

The runtime's navigation filter (`runtime/edge/navigation/`, README "How it navigates") on every held-out
flight of the cross-validation and on the paper's two test flights, through the runtime's offline path
(`quadnet.trainer.protocols`): A GNSS for the first 5 s then none, B the first half then none, C lost from 25%
to 75% of the flight and back for the last quarter, D as B with one fix in ten replaced by a 30 m jump.
Baselines from the same per-epoch model outputs: "today's rule", the runtime before the filter (a 5 s complex
least-squares alignment, its angle whole and half its scale, the up-rate offset on vertical flights, the
position reset to the truth at its end) on the 5 s before the outage (for A: the first 5 s, today's runtime
exactly), and "last fix held still". The filter's noise values and gates were chosen on the cross-validation's
held-out flights other than the test flights (H4, V9): those report, never select.
"""


def _vals(rows: list[dict], protocol: str, key: str, absolute: bool = False) -> np.ndarray:
    v = np.array([r[protocol].get(key, np.nan) for r in rows], float)
    v = v[np.isfinite(v)]
    return np.abs(v) if absolute else v


def _mm(v: np.ndarray, digits: int = 1) -> str:
    """median (worst)"""
    return "–" if not v.size else f"{np.median(v):.{digits}f} ({np.max(v):.{digits}f})"


def _within(rows: list[dict], protocol: str, key: str = "within_dr") -> list[float]:
    """The share within 1 sigma per axis, pooled over the flights' (dead-reckoned) epochs."""
    count = "dr_epochs" if key == "within_dr" else "epochs"
    got = [(r[protocol][key], r[protocol][count]) for r in rows if r[protocol].get(key) is not None]
    if not got:
        return [float("nan")] * 3
    w = np.array([n for _, n in got], float)
    return [float(v) for v in np.sum(w[:, None] * np.array([x for x, _ in got], float), 0) / w.sum()]


def group(rows: list[dict]) -> dict[str, Any]:
    """The protocol figures over a set of flights (one path)."""
    b = [r for r in rows if "outage_pct" in r["B"]]
    c = [r for r in rows if "jump_sigmas" in r["C"]]
    jumps = sum(r["D"].get("jumps", 0) for r in rows)
    return {
        "flights": len(rows),
        "A_pct": _vals(rows, "A", "final_pct"),
        "A_today_pct": _vals(rows, "A", "today_final_pct"),
        "A_down": _vals(rows, "A", "down_m", True),
        "A_today_down": _vals(rows, "A", "today_down_m", True),
        "B_flights": len(b),
        "B_pct": _vals(b, "B", "outage_pct"),
        "B_m": _vals(b, "B", "outage_m"),
        "B_today_pct": _vals(b, "B", "today_pct"),
        "B_held_pct": _vals(b, "B", "held_pct"),
        "C_flights": len(c),
        "C_pct": _vals(c, "C", "outage_pct"),
        "C_today_pct": _vals(c, "C", "today_pct"),
        "C_held_pct": _vals(c, "C", "held_pct"),
        "C_jump_sigmas": _vals(c, "C", "jump_sigmas"),
        "C_jump_m": _vals(c, "C", "jump_m"),
        "C_rejected_after": int(sum(r["C"].get("rejected_after_return", 0) for r in c)),
        "D_jumps": jumps,
        "D_rejected": sum(r["D"].get("jumps_rejected", 0) for r in rows) / jumps if jumps else float("nan"),
        "D_pct": _vals(b, "D", "outage_pct"),
        "D_vs_B": _vals(b, "D", "vs_B", True),
        "within_A": _within(rows, "A"),
        "within_B": _within(rows, "B"),
        "within_A_all": _within(rows, "A", "within_all"),
        "within_B_all": _within(rows, "B", "within_all"),
    }


def _pct3(v: list[float]) -> str:
    return " / ".join("–" if not np.isfinite(x) else f"{100 * x:.0f}%" for x in v)


def _cal_verdict(v: list[float]) -> str:
    lo, hi = TARGETS["within"]
    off = [
        f"{n} {100 * x:.0f}%" for n, x in zip("NED", v, strict=True) if np.isfinite(x) and not lo <= x <= hi
    ]
    return "met" if not off else "missed (" + ", ".join(off) + ")"


def summary_table(g: dict[str, Any]) -> list[str]:
    """One set of flights: every protocol's figures beside the baselines."""
    return [
        "| protocol | figure | filter | today's rule | last fix held |",
        "|---|---|---:|---:|---:|",
        f"| A | final planar error, % of the path | {_mm(g['A_pct'])} | {_mm(g['A_today_pct'])} | - |",
        f"| A | final down error, m | {_mm(g['A_down'], 2)} | {_mm(g['A_today_down'], 2)} | - |",
        f"| B ({g['B_flights']} flights) | error at the outage's end, % of its path | {_mm(g['B_pct'])} "
        f"| {_mm(g['B_today_pct'])} | {_mm(g['B_held_pct'])} |",
        f"| B | the same, m | {_mm(g['B_m'], 2)} | - | - |",
        f"| C ({g['C_flights']} flights) | error at the outage's end, % of its path | {_mm(g['C_pct'])} "
        f"| {_mm(g['C_today_pct'])} | {_mm(g['C_held_pct'])} |",
        f"| C | jump when the fixes return, sigmas (m) | {_mm(g['C_jump_sigmas'], 2)} "
        f"({np.median(g['C_jump_m']) if g['C_jump_m'].size else float('nan'):.2f} m median) | - | - |",
        f"| C | fixes rejected after the return | {g['C_rejected_after']} | - | - |",
        f"| D | jumps rejected | {100 * g['D_rejected']:.1f}% of {g['D_jumps']} | - | - |",
        f"| D | error at the outage's end, % of its path; abs(D / B - 1) | {_mm(g['D_pct'])}; "
        f"{_mm(g['D_vs_B'], 3)} | - | - |",
        f"| A | within 1 sigma N / E / D, dead-reckoned epochs (every epoch) | {_pct3(g['within_A'])} "
        f"({_pct3(g['within_A_all'])}) | - | - |",
        f"| B | within 1 sigma N / E / D, dead-reckoned epochs (every epoch) | {_pct3(g['within_B'])} "
        f"({_pct3(g['within_B_all'])}) | - | - |",
    ]


def targets(g: dict[str, Any], tests: dict[str, dict] | None = None) -> list[str]:
    """Issue 18's targets against one set of figures (and each test flight's B where given)."""
    med = lambda v: float(np.median(v)) if v.size else float("nan")  # noqa: E731
    b, bt, bh = med(g["B_pct"]), med(g["B_today_pct"]), med(g["B_held_pct"])
    c, ct, ch = med(g["C_pct"]), med(g["C_today_pct"]), med(g["C_held_pct"])
    a, at = med(g["A_pct"]), med(g["A_today_pct"])
    over = int(np.sum(g["C_jump_sigmas"] > TARGETS["C_jump_sigmas"]))
    dvb = med(g["D_vs_B"])
    lines = [
        f"- B: median {b:.1f}% <= {TARGETS['B_crossval_pct']:.0f}%: "
        + (
            "met"
            if b <= TARGETS["B_crossval_pct"]
            else f"missed by {b - TARGETS['B_crossval_pct']:.1f} points"
        )
        + f"; beats today's rule ({bt:.1f}%) and the last fix held ({bh:.1f}%): "
        + ("yes" if b < bt and b < bh else "no"),
        f"- A: median {a:.1f}% against today's {at:.1f}%: "
        + ("no worse" if a <= at else f"worse by {a - at:.1f}"),
        f"- C: jump within 3 sigma on {g['C_flights'] - over} of {g['C_flights']} flights"
        f" (worst {np.max(g['C_jump_sigmas']) if g['C_jump_sigmas'].size else float('nan'):.2f} sigma); "
        f"fixes rejected after the return: {g['C_rejected_after']}; error at the outage's end {c:.1f}% "
        f"against today's rule {ct:.1f}% and the last fix held {ch:.1f}%: "
        + ("beats both" if c < ct and c < ch else "does not beat both"),
        f"- D: {100 * g['D_rejected']:.1f}% of the jumps rejected (>= {100 * TARGETS['D_rejected']:.0f}%: "
        + ("met" if g["D_rejected"] >= TARGETS["D_rejected"] else "missed")
        + f"); error against B's: median abs(D / B - 1) {dvb:.3f} (<= {TARGETS['D_vs_B']:.2f}: "
        + ("met" if dvb <= TARGETS["D_vs_B"] else "missed")
        + ")",
        f"- calibration (dead-reckoned epochs, 68% +- 10 points per axis): A {_cal_verdict(g['within_A'])}, "
        f"B {_cal_verdict(g['within_B'])}",
    ]
    for key, row in (tests or {}).items():
        v = row["B"].get("outage_pct", float("nan"))
        lines.append(
            f"- B on test flight {key}: {v:.1f}% <= {TARGETS['B_test_pct']:.0f}%: "
            + ("met" if v <= TARGETS["B_test_pct"] else f"missed by {v - TARGETS['B_test_pct']:.1f} points")
        )
    return lines


def per_flight_table(rows: list[dict]) -> list[str]:
    lines = [
        "| flight | IMUs | s | A % (today) | B % (today, held) | C % (today, held) | C jump sigmas | D jumps "
        "rejected | D % |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    f = lambda d, k, n=1: "–" if d.get(k) is None or not np.isfinite(d.get(k)) else f"{d[k]:.{n}f}"  # noqa: E731
    for r in sorted(rows, key=lambda r: r["flight"]):
        a, b, c, d = r["A"], r["B"], r["C"], r["D"]
        lines.append(
            f"| {r['flight']} | {r.get('imus', '')} | {r['duration_s']:.0f} | {f(a, 'final_pct')} "
            f"({f(a, 'today_final_pct')}) | {f(b, 'outage_pct')} ({f(b, 'today_pct')}, {f(b, 'held_pct')}) "
            f"| {f(c, 'outage_pct')} ({f(c, 'today_pct')}, {f(c, 'held_pct')}) | {f(c, 'jump_sigmas', 2)} "
            f"| {d.get('jumps_rejected', 0)}/{d.get('jumps', 0)} | {f(d, 'outage_pct')} |"
        )
    return lines


def _splice(path: Path, begin: str, end: str, lines: list[str]) -> None:
    text = path.read_text() if path.is_file() else HEADER
    block = "\n".join([begin, *lines, end])
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(text)


def _json_figures(g: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in g.items():
        if isinstance(v, np.ndarray):
            out[k] = {
                "median": float(np.median(v)) if v.size else None,
                "max": float(np.max(v)) if v.size else None,
            }
        else:
            out[k] = v
    return out


def write_crossval_protocols(reports_dir: Path, result: dict[str, Any]) -> Path:
    """reports/protocols.md, its cross-validation section: every held-out flight (the figures also into
    ``result["protocols"]``)."""
    from quadnet.trainer.displacement_report import folds_run
    from quadnet.trainer.displacement_run import TEST

    rows = [r for fold in result["folds"] for r in fold["flights"] if "protocols" in r]
    tests = {f"{folder}/path_{p:02d}" for folder, p in TEST.items()}
    lines = [
        f"## Cross-validation: {len(rows)} held-out flights ({folds_run(result)}), through the runtime",
        "",
        "Each fold's models (the cross-validation's recipe) on its held-out flights; medians (worst) over "
        "the flights. The settings were chosen on these flights less the test flights "
        f"({', '.join(sorted(tests))}), which are in the tables below as every fold's flights are.",
        "",
    ]
    figures: dict[str, Any] = {}
    for path, title in (
        ("displacement", "Displacement path (the runtime's default)"),
        ("distance", "Scalar path (`--model distance`)"),
    ):
        prow = [
            {"flight": r["flight"], "imus": r["imus"], **r["protocols"][path]}
            for r in rows
            if path in r["protocols"]
        ]
        if not prow:
            continue
        g = group(prow)
        figures[path] = _json_figures(g)
        lines += [f"### {title}", "", *summary_table(g), ""]
        if path == "displacement":
            lines += ["Targets (issue 18, all held-out flights):", "", *targets(g), ""]
            groups = {
                "horizontal": [r for r in prow if r["flight"].startswith("horizontal")],
                "vertical, 4 IMUs": [r for r in prow if r["flight"].startswith("vertical") and r["imus"] > 1],
                "vertical, IMU 1 only": [
                    r for r in prow if r["flight"].startswith("vertical") and r["imus"] == 1
                ],
                "validation (all but the test flights)": [r for r in prow if r["flight"] not in tests],
            }
            lines += [
                "| flights | n | A % | B % (today, held) | C % | C jump sigmas "
                "| within 1 sigma B N / E / D |",
                "|---|---:|---:|---:|---:|---:|---|",
            ]
            for name, sub_rows in groups.items():
                if not sub_rows:
                    continue
                s = group(sub_rows)
                figures[f"{path}: {name}"] = _json_figures(s)
                lines.append(
                    f"| {name} | {len(sub_rows)} | {_mm(s['A_pct'])} | {_mm(s['B_pct'])} "
                    f"({_mm(s['B_today_pct'])}, {_mm(s['B_held_pct'])}) | {_mm(s['C_pct'])} "
                    f"| {_mm(s['C_jump_sigmas'], 2)} | {_pct3(s['within_B'])} |"
                )
            lines += ["", "#### Per flight (displacement path)", "", *per_flight_table(prow), ""]
    result["protocols"] = figures
    Path(reports_dir).mkdir(parents=True, exist_ok=True)
    path = Path(reports_dir) / PROTOCOLS_MD
    _splice(path, CROSSVAL_BEGIN, CROSSVAL_END, lines)
    (Path(reports_dir) / "protocols_crossval.json").write_text(
        __import__("json").dumps(
            {
                "figures": figures,
                "flights": [{"flight": r["flight"], "imus": r["imus"], **r["protocols"]} for r in rows],
            },
            indent=1,
            default=float,
        )
    )
    return path


def plot_test_flight(reports_dir: Path, key: str, row: dict[str, Any]) -> Path:
    """Protocols B and C on one flight: north, east and height against time, truth, the filter's track and
    its 1-sigma band, the outage shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = row["_truth"]
    fig, axes = plt.subplots(3, 2, figsize=(13, 9), sharex=True)
    for col, name in enumerate(("B", "C")):
        s, f = row["_series"][name], row[name]
        t = np.array(s["t_s"])
        sigma = np.array(s["sigma_ned_m"], float).reshape(-1, 3)
        for i, (k, label, sign) in enumerate(
            (("north_m", "north (m)", 1), ("east_m", "east (m)", 1), ("down_m", "height (m)", -1))
        ):
            ax = axes[i, col]
            ax.plot(truth["t_s"], sign * np.array(truth[k]), "k-", lw=2.2, label="truth")
            v = sign * np.array(s[k])
            ax.plot(t, v, "C0-", marker="o", ms=3, lw=1.4, label="filter (displacement path)")
            ax.fill_between(
                t, v - sigma[:, i], v + sigma[:, i], color="C0", alpha=0.2, label="filter 1-sigma"
            )
            if "outage_from_s" in f:
                ax.axvspan(f["outage_from_s"], f["outage_to_s"], color="0.85", zorder=0, label="no GNSS")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        title = (
            f"protocol {name}: error at the outage's end {f.get('outage_pct', float('nan')):.1f}% of its path"
        )
        if name == "C" and "jump_sigmas" in f:
            title += f", jump at the return {f['jump_sigmas']:.2f} sigma"
        axes[0, col].set_title(title, fontsize=10)
        axes[-1, col].set_xlabel("time (s, IMU clock)")
    axes[0, 0].legend(fontsize=8, loc="best")
    today = [row[p].get("today_pct", float("nan")) for p in ("B", "C")]
    fig.suptitle(f"{row['flight']}: GNSS protocols B and C (today's rule {today[0]:.1f}% / {today[1]:.1f}%)")
    fig.tight_layout()
    path = Path(reports_dir) / f"protocols_{key}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_test_protocols(reports_dir: Path, tests: dict[str, dict[str, Any]], models: str) -> Path:
    """reports/protocols.md, its test-flight section (the shipped models), with a plot per flight."""
    reports_dir = Path(reports_dir)
    reports_dir.mkdir(parents=True, exist_ok=True)
    figures = [plot_test_flight(reports_dir, key, row) for key, row in tests.items()]
    rows = list(tests.values())
    g = group(rows)
    lines = [
        f"## The paper's test flights, shipped models ({models}), through the runtime",
        "",
        *summary_table(g),
        "",
        *per_flight_table(rows),
        "",
        "Targets (issue 18) on these flights:",
        "",
        *targets(g, tests),
        "",
        *[f"![{f.stem}]({f.name})" for f in figures],
    ]
    path = reports_dir / PROTOCOLS_MD
    _splice(path, TEST_BEGIN, TEST_END, lines)
    return path


def test_flight_protocols(models_dir: Path, flights_dir: Path) -> dict[str, dict[str, Any]]:
    """The paper's two test flights (H4, V9) through every protocol on the default path."""
    from quadnet.trainer.displacement_run import TEST
    from quadnet.trainer.splits import flight_file

    return {
        f"{folder}_{p:02d}": run_flight_protocols(flight_file(flights_dir, folder, p), Path(models_dir))
        for folder, p in TEST.items()
    }
