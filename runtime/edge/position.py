"""Dead reckoning: NED metres from the flight start, one step per epoch.

    p_north += distance * cos(psi),  p_east += distance * sin(psi),  p_down -= height change

psi is the epoch's heading relative to the start (``runtime.core.heading``) plus one constant offset. GNSS
(the ``truth`` messages) is used only during the first ``alignment_s`` seconds, as before a GNSS outage:

- the offset is the least-squares best constant between the sensors' relative heading and the truth's
  displacement, epoch by epoch, over the epochs inside that window (DATA.md: heading is not the course, so
  no single sample's course is trusted), i.e. ``angle(sum_k D_k * exp(-i psi_k))``;
- at the end of the window the position is reset to the truth fix there (interpolated between the two
  fixes around it), and from then on nothing but the IMUs moves it. Fixes of the window that arrive late
  are waited for up to ``MAX_TRUTH_DELAY_S`` (the epochs meanwhile provisional, then recomputed).

During the window the same least squares over the epochs whose truth has arrived gives a provisional
offset. Without any truth: origin and the sensors' own heading (``reference_deg``).
Truth fixes come with their time on the IMU clock (the tracker places them, the IMU-to-truth offset applied).
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import numpy as np

from runtime.core.heading import wrap_deg

_EPS_S = 1e-6
MIN_ALIGNMENT_DISPLACEMENT_M = 0.5  # below this the truth says nothing about the course
# Fixes of the alignment window that arrive late (a slow GNSS link) are waited for this long past its end:
# meanwhile the position is provisional, then recomputed from the epochs since with the final alignment.
MAX_TRUTH_DELAY_S = 3.0


@dataclass(frozen=True)
class Step:
    north_m: float
    east_m: float
    down_m: float
    heading_deg: float  # NED, [0, 360)
    status: str  # "aligning" | "aligned" | "no truth" | "no truth course"


class DeadReckoning:
    """The scalar path: each epoch's distance along its heading."""

    def __init__(self, alignment_s: float, window_s: float) -> None:
        self.alignment_s = alignment_s
        self.window_s = window_s
        self._truth: list[tuple[float, float, float, float]] = []  # (IMU time s, north, east, down)
        self._collecting = True
        # (start_s, the epoch's step inputs) of the epochs inside the alignment window
        self._align_epochs: list[tuple[float, tuple]] = []
        self._started = False
        self._aligned = False
        self._state = "aligning"
        self._heading_offset_deg = math.nan
        self._last_rel_deg = 0.0
        # Epochs past the window while its last fixes are still awaited: their step inputs.
        self._waiting: list[tuple] = []
        self.north_m = 0.0
        self.east_m = 0.0
        self.down_m = 0.0

    @property
    def heading_offset_deg(self) -> float:
        return self._heading_offset_deg

    def add_truth(self, t_imu_s: float, north_m: float, east_m: float, down_m: float) -> None:
        """One truth fix at its time on the IMU clock. Kept only up to the first fix past the window
        (that one is needed to interpolate the fix at the window's end)."""
        if not self._collecting:
            return
        t_imu = t_imu_s
        if self._truth and t_imu <= self._truth[-1][0]:
            return  # GNSS fixes out of order or repeated: the first one stands
        self._truth.append((t_imu, north_m, east_m, down_m))
        if t_imu > self.alignment_s:
            self._collecting = False

    def _truth_at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        arr = np.asarray(self._truth, np.float64)
        return tuple(np.interp(t_s, arr[:, 0], arr[:, c]) for c in (1, 2, 3))  # type: ignore[return-value]

    def _alignment_truth(self) -> tuple[np.ndarray, np.ndarray, list[tuple]] | None:
        """(displacement north + i east, down change, the epochs' step inputs) of the alignment epochs whose
        truth is in and whose heading is known; None if there is none."""
        if len(self._truth) < 2 or not self._align_epochs:
            return None
        t_first, t_last = self._truth[0][0], self._truth[-1][0]
        starts = np.array([s for s, _ in self._align_epochs])
        rel = np.array([item[2] for _, item in self._align_epochs])
        ok = (starts >= t_first - _EPS_S) & (starts + self.window_s <= t_last + _EPS_S) & np.isfinite(rel)
        if not np.any(ok):
            return None
        n0, e0, d0 = self._truth_at(starts[ok])
        n1, e1, d1 = self._truth_at(starts[ok] + self.window_s)
        items = [item for (_, item), keep in zip(self._align_epochs, ok, strict=True) if keep]
        return (n1 - n0) + 1j * (e1 - e0), d1 - d0, items

    def _from_truth(self) -> float:
        """Least-squares heading offset over the alignment epochs whose truth is in; NaN if none moves."""
        got = self._alignment_truth()
        if got is None:
            return math.nan
        displacement, _, items = got
        rel = np.array([item[2] for item in items])
        total = complex(np.sum(displacement * np.exp(-1j * np.radians(rel))))
        if abs(total) < MIN_ALIGNMENT_DISPLACEMENT_M:
            return math.nan
        return math.degrees(cmath.phase(total))

    def _fallback(self, reference_deg: float) -> float:
        """Without a truth course: the sensors' own heading at start (else north)."""
        return reference_deg if math.isfinite(reference_deg) else 0.0

    def _finish_alignment(self, reference_deg: float) -> None:
        self._aligned = True
        self._collecting = False
        calibration = self._from_truth()
        if self._truth:
            n, e, d = self._truth_at(np.array([self.alignment_s]))
            self.north_m, self.east_m, self.down_m = float(n[0]), float(e[0]), float(d[0])
        if self._usable(calibration):
            self._state = "aligned"
        else:
            calibration = self._fallback(reference_deg)
            self._state = "no truth course" if self._truth else "no truth"
        self._set_calibration(calibration)
        self._truth = []
        self._align_epochs = []

    def _usable(self, calibration: float) -> bool:
        return math.isfinite(calibration)

    def _set_calibration(self, calibration: float) -> None:
        self._heading_offset_deg = calibration

    def _calibration(self) -> float:
        return self._heading_offset_deg

    def _provisional(self, reference_deg: float) -> float:
        """During the window: the same least squares over the epochs whose truth is in."""
        offset = self._from_truth()
        return offset if math.isfinite(offset) else self._fallback(reference_deg)

    def step(
        self, start_s: float, distance_m: float, height_m: float, rel_heading_deg: float, reference_deg: float
    ) -> Step:
        """Advance by one epoch (window starting at ``start_s``); returns the position at its end."""
        heading = self._epoch(start_s, (distance_m, height_m, self._held(rel_heading_deg)), reference_deg)
        return Step(self.north_m, self.east_m, self.down_m, heading, self._state)

    def _held(self, rel_heading_deg: float) -> float:
        if not math.isfinite(rel_heading_deg):
            rel_heading_deg = self._last_rel_deg  # no orientation this epoch: hold the last heading
        self._last_rel_deg = rel_heading_deg
        return rel_heading_deg

    def _epoch(self, start_s: float, item: tuple, reference_deg: float) -> float:
        """One epoch's step inputs (their third the relative heading): the start at the truth, the
        alignment at the window's end (waiting for its late fixes), then ``_apply``; returns the heading."""
        if not self._started:
            self._started = True
            if self._truth:
                n, e, d = self._truth_at(np.array([start_s]))
                self.north_m, self.east_m, self.down_m = float(n[0]), float(e[0]), float(d[0])
        if not self._aligned and start_s + _EPS_S >= self.alignment_s:
            if self._collecting and self._truth and start_s < self.alignment_s + MAX_TRUTH_DELAY_S:
                self._waiting.append(item)  # the window's fixes are late
            else:
                self._finish_alignment(reference_deg)
                waited, self._waiting = self._waiting, []
                for w in waited:  # again, from the window's end, with the final alignment
                    self._redo(w)
        if self._aligned:
            calibration = self._calibration()
        else:
            calibration = self._provisional(reference_deg)
            if start_s + self.window_s <= self.alignment_s + _EPS_S:
                self._align_epochs.append((start_s, item))
        return self._apply(item, calibration)

    def _redo(self, item: tuple) -> None:
        distance_m, height_m, rel = item
        self._advance(distance_m, height_m, rel + self._heading_offset_deg)

    def _apply(self, item: tuple, offset_deg: float) -> float:
        distance_m, height_m, rel = item
        heading = wrap_deg(rel + offset_deg)
        self._advance(distance_m, height_m, heading)
        return heading

    def _advance(self, distance_m: float, height_m: float, heading_deg: float) -> None:
        psi = math.radians(heading_deg)
        self.north_m += distance_m * math.cos(psi)
        self.east_m += distance_m * math.sin(psi)
        self.down_m -= height_m
