"""How good an estimate is: per-epoch error metrics, and a whole trajectory against its flight's truth.

- ``metrics``: RMSE, max |error|, error STD and bias of per-epoch predictions against their labels (the
  paper's Tables 3-8, the baselines, validation).
- ``evaluate``: a run's per-epoch estimates (a ``Track``) against the truth: the per-epoch distance (and
  height) RMSE on the labels of ``quadnet.runtime.core.labels``, the final and RMS planar position error, the
  final down error, and the final error as % of the distance flown. Positions are compared with the truth at
  each epoch's end (truth time = IMU time - the flight's IMU-to-truth offset). Where the track says which
  epochs the navigation filter dead-reckoned (``Track.source``), every GNSS outage too: each stretch of at
  least ``MIN_OUTAGE_S`` without a fused fix, from the last fix before it to the last epoch before the next
  fix (or the flight's end), with the distance flown, the error at its end and the 1-sigma published there;
  and the share of epochs whose true position is within the published 1-sigma, per axis.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog
from quadnet.runtime.core.labels import displacement_labels, labels_at
from quadnet.runtime.core.timebase import truth_times_s
from quadnet.runtime.core.windows import DEFAULT_WINDOW, WindowSpec

# An outage in the summary: a stretch of at least this long without a fused fix (issue 18).
MIN_OUTAGE_S = 5.0
DEAD_RECKONING = "dead_reckoning"


@dataclass(frozen=True)
class Metrics:
    """Per-epoch error statistics of a prediction (error = prediction - truth), metres."""

    rmse_m: float
    max_error_m: float  # largest absolute error
    std_m: float  # standard deviation of the error (population, ddof=0)
    bias_m: float  # mean error
    epochs: int

    def row(self) -> dict[str, float]:
        """The report tables' form: rmse, max, std, epochs."""
        return {"rmse": self.rmse_m, "max": self.max_error_m, "std": self.std_m, "epochs": self.epochs}


def metrics(pred: np.ndarray, truth: np.ndarray, skip_missing: bool = False) -> Metrics:
    """Metrics of ``pred`` against ``truth`` (equal 1-D arrays). A non-finite value is an error, or with
    ``skip_missing`` an epoch left out (a label the truth does not cover)."""
    p = np.asarray(pred, np.float64)
    t = np.asarray(truth, np.float64)
    if p.shape != t.shape or p.ndim != 1:
        raise QuadnetError(f"metrics need two equal 1-D arrays (got {p.shape} and {t.shape})")
    err = p - t
    finite = np.isfinite(err)
    if skip_missing:
        err = err[finite]
    elif not np.all(finite):
        raise QuadnetError(f"{int(np.sum(~finite))} non-finite prediction or label value(s)")
    if err.size == 0:
        raise QuadnetError("no epoch with both a prediction and a truth label")
    return Metrics(
        rmse_m=rmse(err),
        max_error_m=float(np.max(np.abs(err))),
        std_m=float(np.std(err)),
        bias_m=float(np.mean(err)),
        epochs=int(err.size),
    )


def rmse(err: np.ndarray) -> float:
    """Root mean square of ``err``; NaN when empty."""
    err = np.asarray(err, np.float64)
    return float(np.sqrt(np.mean(err**2))) if err.size else float("nan")


@dataclass(frozen=True)
class Track:
    """A run's estimates, one row per epoch that has one (float64 arrays [n])."""

    start_s: np.ndarray  # the epoch's window start on the common time base
    distance_m: np.ndarray  # the epoch's planar distance
    height_m: np.ndarray  # the epoch's height change (up positive)
    north_m: np.ndarray  # the position at the epoch's end, NED from the start
    east_m: np.ndarray
    down_m: np.ndarray
    # The displacement path ([n, 3] each, NaN on the scalar path): the epoch's vector (forward, left, up)
    # and its 1-sigma, the position's 1-sigma (north, east, down) and planar covariance (nn, ne, ee).
    vector_m: np.ndarray | None = None
    vector_sigma_m: np.ndarray | None = None
    position_sigma_m: np.ndarray | None = None
    position_cov_ne_m2: np.ndarray | None = None
    # The navigation filter ([n] each): where each position came from ("initializing", "gnss",
    # "dead_reckoning"), the age of the last fused fix at the epoch's end (NaN before one), and the fixes
    # fused and rejected up to the epoch.
    source: np.ndarray | None = None
    gnss_age_s: np.ndarray | None = None
    gnss_fused: np.ndarray | None = None
    gnss_rejected: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.start_s.size)

    @property
    def has_vector(self) -> bool:
        return self.vector_m is not None and bool(np.all(np.isfinite(self.vector_m)))


@dataclass(frozen=True)
class Outage:
    """A stretch without a fused fix, on the IMU time base (s): from the last fix before it to the end of
    the last epoch before the next fix (or of the flight)."""

    from_s: float
    to_s: float
    flown_m: float  # the truth's planar path over it
    error_m: float  # the planar error at its end
    sigma_m: float  # the planar 1-sigma published there (root of the north and east variances' sum)
    first_epoch: int  # index into the track of its first and last dead-reckoned epoch
    last_epoch: int
    ended_by_fix: bool  # False: the flight ended first

    @property
    def error_pct(self) -> float:
        return 100.0 * self.error_m / self.flown_m if self.flown_m > 0 else float("nan")

    def line(self) -> str:
        """The summary's line (binding: it is parsed)."""
        return (
            f"outage  from {self.from_s:.1f} s to {self.to_s:.1f} s: {self.flown_m:.1f} m flown, "
            f"error at its end {self.error_m:.2f} m ({self.error_pct:.1f}% of the outage's path), "
            f"1-sigma {self.sigma_m:.2f} m"
        )


@dataclass(frozen=True)
class Summary:
    """A run against its flight's truth; the error figures are None for a log without truth."""

    flight: str
    epochs: int  # estimates (positions are compared at every one)
    labelled_epochs: int  # of which the truth covers both label times (the RMSE's epochs)
    distance_rmse_m: float | None
    height_rmse_m: float | None  # vertical flights (a height model) only
    final_error_m: float | None  # planar
    rms_error_m: float | None  # planar, over the epochs
    final_down_error_m: float | None
    distance_flown_m: float | None
    final_error_pct: float | None  # final planar error / distance flown
    dropped: dict[str, int] = field(default_factory=dict)
    latency_ms: tuple[float, ...] = ()  # published - window_end, per epoch, where measured
    # The displacement path's uncertainty against the truth: the share of labelled epochs whose error is
    # within 1 sigma (forward, left, up, in the label frame), the final position's 1-sigma (north, east,
    # down) and its planar error in sigmas (Mahalanobis; inside the 68% ellipse when <= 1.51).
    within_1sigma: tuple[float, float, float] | None = None
    final_sigma_m: tuple[float, float, float] | None = None
    final_error_sigmas: float | None = None
    # The navigation filter: the GNSS outages, the fixes fused and rejected, and the share of epochs whose
    # true position (north, east, down) is within the published 1-sigma, over every epoch and over the
    # dead-reckoned ones (during GNSS the truth is the fixes themselves: that share says little).
    outages: tuple[Outage, ...] = ()
    fixes_fused: int | None = None
    fixes_rejected: int | None = None
    position_within_1sigma: tuple[float, float, float] | None = None
    dead_reckoning_within_1sigma: tuple[float, float, float] | None = None

    def as_dict(self) -> dict:
        return asdict(self)


def evaluate(
    track: Track,
    flight: FlightLog,
    window_s: float,
    dropped: Mapping[str, int] | None = None,
    has_height: bool = False,
    latency_ms: Sequence[float] = (),
    spec: WindowSpec = DEFAULT_WINDOW,
) -> Summary:
    """The run's figures against the flight's truth (``spec``: the models' window, for the displacement
    path's labels; its window_s is ``window_s``)."""
    if len(track) == 0:
        raise QuadnetError(f"{flight.path}: no estimate to evaluate")
    if flight.truth is None or len(flight.truth) == 0:
        return Summary(
            flight.name,
            len(track),
            0,
            None,
            None,
            None,
            None,
            None,
            None,
            None,
            dict(dropped or {}),
            tuple(latency_ms),
        )
    t_truth = truth_times_s(flight)
    truth = flight.truth
    assert truth is not None
    cols = [np.asarray(c, np.float64) for c in (truth.north_m, truth.east_m, truth.down_m)]
    ok = np.all([np.isfinite(c) for c in cols], axis=0)
    if ok.sum() < 2:
        raise QuadnetError(f"{flight.path}: fewer than two finite truth rows to evaluate against")
    tt = t_truth[ok]
    north, east, down = (c[ok] for c in cols)
    offset = flight.imu_to_truth_offset_s
    start = track.start_s - offset
    end = start + window_s
    label_d, label_h = labels_at(flight, track.start_s, offset, window_s)
    labelled = np.isfinite(label_d) & np.isfinite(label_h)
    err = np.hypot(track.north_m - np.interp(end, tt, north), track.east_m - np.interp(end, tt, east))
    # Distance flown: the truth path at its own rate, from the first epoch's start to the last one's end.
    inside = (tt > start[0]) & (tt < end[-1])
    t_path = np.concatenate([[start[0]], tt[inside], [end[-1]]])
    flown = float(
        np.sum(np.hypot(np.diff(np.interp(t_path, tt, north)), np.diff(np.interp(t_path, tt, east))))
    )
    final = float(err[-1])
    final_error = (
        track.north_m[-1] - np.interp(end[-1], tt, north),
        track.east_m[-1] - np.interp(end[-1], tt, east),
    )
    uncertainty = _calibration(track, flight, spec, final_error) if track.has_vector else {}
    truth_at_end = (np.interp(end, tt, north), np.interp(end, tt, east), np.interp(end, tt, down))
    navigation = _navigation(track, truth_at_end, err, tt, north, east, offset, window_s)
    return Summary(
        flight=flight.name,
        epochs=len(track),
        labelled_epochs=int(np.sum(labelled)),
        distance_rmse_m=rmse((track.distance_m - label_d)[labelled]),
        height_rmse_m=rmse((track.height_m - label_h)[labelled]) if has_height else None,
        final_error_m=final,
        rms_error_m=rmse(err),
        final_down_error_m=float(track.down_m[-1] - np.interp(end[-1], tt, down)),
        distance_flown_m=flown,
        final_error_pct=100.0 * final / flown if flown > 0 else float("nan"),
        dropped=dict(dropped or {}),
        latency_ms=tuple(latency_ms),
        **uncertainty,
        **navigation,
    )


def _path_m(t0: float, t1: float, tt: np.ndarray, north: np.ndarray, east: np.ndarray) -> float:
    """The truth's planar path length between two truth times."""
    inside = (tt > t0) & (tt < t1)
    t = np.concatenate([[t0], tt[inside], [t1]])
    return float(np.sum(np.hypot(np.diff(np.interp(t, tt, north)), np.diff(np.interp(t, tt, east)))))


def _navigation(
    track: Track,
    truth_at_end: tuple[np.ndarray, np.ndarray, np.ndarray],
    err: np.ndarray,
    tt: np.ndarray,
    north: np.ndarray,
    east: np.ndarray,
    offset_s: float,
    window_s: float,
) -> dict:
    """The filter's figures: outages, fixes, the positions' calibration (empty where the track has none)."""
    out: dict = {}
    if track.position_sigma_m is not None and np.all(np.isfinite(track.position_sigma_m)):
        pos_err = np.abs(np.stack([track.north_m, track.east_m, track.down_m], 1) - np.stack(truth_at_end, 1))
        within = pos_err <= track.position_sigma_m
        out["position_within_1sigma"] = tuple(float(v) for v in within.mean(0))
        if track.source is not None:
            dr = track.source == DEAD_RECKONING
            if dr.any():
                out["dead_reckoning_within_1sigma"] = tuple(float(v) for v in within[dr].mean(0))
    if track.gnss_fused is not None and track.gnss_rejected is not None and len(track.gnss_fused):
        out["fixes_fused"] = int(track.gnss_fused[-1])
        out["fixes_rejected"] = int(track.gnss_rejected[-1])
    if track.source is None or track.gnss_age_s is None or track.position_sigma_m is None:
        return out
    end = track.start_s + window_s  # IMU time
    dr = track.source == DEAD_RECKONING
    outages = []
    i, n = 0, len(track)
    while i < n:
        if not dr[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and dr[j + 1]:
            j += 1
        from_s, to_s = float(end[i] - track.gnss_age_s[i]), float(end[j])
        if np.isfinite(from_s) and to_s - from_s >= MIN_OUTAGE_S - 1e-9:
            sigma = track.position_sigma_m[j]
            outages.append(
                Outage(
                    from_s,
                    to_s,
                    _path_m(from_s - offset_s, to_s - offset_s, tt, north, east),
                    float(err[j]),
                    float(np.hypot(sigma[0], sigma[1])),
                    i,
                    j,
                    j + 1 < n,
                )
            )
        i = j + 1
    out["outages"] = tuple(outages)
    return out


def _calibration(track: Track, flight: FlightLog, spec: WindowSpec, final_error: tuple[float, float]) -> dict:
    """The displacement path's uncertainty on this flight: epochs within 1 sigma per axis (labels in the label
    frame, ``quadnet.runtime.core.labels.displacement_labels``), the final position's sigma and its planar
    error in sigmas."""
    assert track.vector_m is not None and track.vector_sigma_m is not None
    assert track.position_sigma_m is not None and track.position_cov_ne_m2 is not None
    labels = displacement_labels(flight, track.start_s, spec=spec).values
    err = np.abs(track.vector_m - labels)
    ok = np.all(np.isfinite(err), axis=1)
    within = (
        tuple(float(v) for v in np.mean(err[ok] <= track.vector_sigma_m[ok], axis=0)) if ok.any() else None
    )
    nn, ne, ee = track.position_cov_ne_m2[-1]
    e = np.array(final_error)
    cov = np.array([[nn, ne], [ne, ee]])
    sigmas = float(np.sqrt(e @ np.linalg.solve(cov, e))) if np.linalg.det(cov) > 0 else float("nan")
    return {
        "within_1sigma": within,
        "final_sigma_m": tuple(float(v) for v in track.position_sigma_m[-1]),
        "final_error_sigmas": sigmas,
    }


def format_summary(s: Summary) -> str:
    if s.distance_rmse_m is None:
        lines = [f"summary {s.flight}: {s.epochs} epochs (the log has no ground truth: no errors to report)"]
    else:
        lines = [
            f"summary {s.flight}: {s.epochs} epochs ({s.labelled_epochs} with truth labels)",
            f"  per-epoch distance RMSE   {s.distance_rmse_m:8.3f} m",
        ]
        if s.height_rmse_m is not None:
            lines.append(f"  per-epoch height RMSE     {s.height_rmse_m:8.3f} m")
        lines += [
            f"  final position error      {s.final_error_m:8.2f} m  ({s.final_error_pct:.1f}% of "
            f"{s.distance_flown_m:.1f} m flown)",
            f"  RMS position error        {s.rms_error_m:8.2f} m",
            f"  final down error          {s.final_down_error_m:8.2f} m",
        ]
        if s.within_1sigma is not None:
            f, left, up = (100.0 * v for v in s.within_1sigma)
            lines.append(
                f"  epochs within 1 sigma     forward {f:.0f}%, left {left:.0f}%, up {up:.0f}% "
                f"({s.labelled_epochs} epochs; calibrated: 68%)"
            )
        if s.final_sigma_m is not None:
            n, e, d = s.final_sigma_m
            lines.append(
                f"  final position 1-sigma    N {n:.2f} m, E {e:.2f} m, D {d:.2f} m "
                f"(the final planar error is {s.final_error_sigmas:.2f} sigma)"
            )
        lines += [f"  {o.line()}" for o in s.outages]
    if s.fixes_fused is not None:
        lines.append(f"  fixes  fused {s.fixes_fused}, rejected {s.fixes_rejected}")
    if s.latency_ms:
        lat = np.asarray(s.latency_ms)
        lines.append(
            f"  epoch latency             p50 {np.percentile(lat, 50):.2f} ms, "
            f"p99 {np.percentile(lat, 99):.2f} ms, max {lat.max():.2f} ms (last sample -> estimate published)"
        )
    lines.append("  dropped by reason: " + " ".join(f"{k}={v}" for k, v in s.dropped.items()))
    return "\n".join(lines)
