"""One drone's navigation: a closed epoch and its model outputs -> heading, the filter's step, estimate.

The heading is the sensors' own (``quadnet.runtime.core.heading.SensorHeading`` on each used IMU's yaw sums)
or, with ``--heading ahrs``, an imufusion AHRS per IMU fed every sample once (the tracker hands them over at
each close): the relative heading psi the models' frame turns with. The epoch's motion is the displacement
model's vector (``quadnet.runtime.edge.navigation.displacement``) or, on the scalar path, the distance along
psi (``quadnet.runtime.edge.navigation.distance``); both propagate the one navigation filter
(``quadnet.runtime.edge.navigation.state``), which fuses the GNSS fixes (``add_truth``) as they come. Epochs
must come in order, as the tracker closes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from quadnet.runtime.core.heading import AhrsHeading, SensorHeading, wrap_deg
from quadnet.runtime.core.scoring import Track
from quadnet.runtime.core.windows import WindowSpec
from quadnet.runtime.edge.diagnostics import Counters
from quadnet.runtime.edge.navigation.displacement import vector_motion
from quadnet.runtime.edge.navigation.distance import distance_motion
from quadnet.runtime.edge.navigation.state import INITIALIZING, NavigationFilter, Snapshot
from quadnet.runtime.edge.settings import TrackerSettings
from quadnet.runtime.edge.tracker import ClosedEpoch

if TYPE_CHECKING:
    from quadnet.runtime.edge.inference import EpochOutput, ModelSet

NAN3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True)
class Estimate:
    """One epoch's result. ``valid`` False: no IMU covered the window, nothing is published."""

    drone_id: str
    epoch: int
    epoch_start_s: float
    window_end_ns: int  # the largest timestamp_ns among the samples the window was built from
    north_m: float
    east_m: float
    down_m: float
    delta_distance_m: float  # the planar distance of the epoch (displacement path: of its vector)
    delta_height_m: float  # the height change the position moved by (up positive)
    heading_deg: float
    mode: str
    imus_used: tuple[int, ...]
    degraded: bool
    status: str
    valid: bool = True
    # The displacement path (NaN on the scalar path): the models' epoch output (forward, left, up; up from
    # the height model where one runs) and its 1-sigma.
    delta_forward_m: float = math.nan
    delta_left_m: float = math.nan
    delta_up_m: float = math.nan
    delta_sigma_m: tuple[float, float, float] = NAN3
    # The navigation filter (both paths): the position's 1-sigma (north, east, down) and planar covariance
    # (north-north, north-east, east-east); where the position comes from, the age of the last fused fix
    # (NaN before one), the fixes fused and rejected so far, the model's calibration (speed scale, angle
    # from the model's frame to the true course, deg) and the resets a consumer must not integrate.
    position_sigma_m: tuple[float, float, float] = NAN3
    position_cov_ne_m2: tuple[float, float, float] = NAN3
    source: str = INITIALIZING
    gnss_age_s: float = math.nan
    gnss_fused: int = 0
    gnss_rejected: int = 0
    scale: float = math.nan
    angle_deg: float = math.nan
    reset_counter: int = 0
    model: str = ""  # the manifest names of the models used


def track_of(estimates: list[Estimate]) -> Track:
    """The valid estimates as arrays, for ``quadnet.runtime.core.scoring.evaluate``."""
    valid = [e for e in estimates if e.valid]

    def col(name: str) -> np.ndarray:
        return np.array([getattr(e, name) for e in valid], np.float64)

    def cols(name: str) -> np.ndarray:
        return np.array([getattr(e, name) for e in valid], np.float64).reshape(len(valid), 3)

    return Track(
        start_s=col("epoch_start_s"),
        distance_m=col("delta_distance_m"),
        height_m=col("delta_height_m"),
        north_m=col("north_m"),
        east_m=col("east_m"),
        down_m=col("down_m"),
        vector_m=np.stack([col("delta_forward_m"), col("delta_left_m"), col("delta_up_m")], axis=1),
        vector_sigma_m=cols("delta_sigma_m"),
        position_sigma_m=cols("position_sigma_m"),
        position_cov_ne_m2=cols("position_cov_ne_m2"),
        source=np.array([e.source for e in valid], dtype=object),
        gnss_age_s=col("gnss_age_s"),
        gnss_fused=np.array([e.gnss_fused for e in valid], np.int64),
        gnss_rejected=np.array([e.gnss_rejected for e in valid], np.int64),
    )


class Navigator:
    def __init__(
        self,
        settings: TrackerSettings,
        spec: WindowSpec,
        counters: Counters | None = None,
        models: ModelSet | None = None,
    ) -> None:
        """``models``: the path the runtime runs (None: the scalar one, no model names)."""
        self.settings = settings
        self.counters = counters or Counters()
        self._sensor = SensorHeading()
        self._ahrs = AhrsHeading(spec.sample_rate_hz) if settings.heading == "ahrs" else None
        self.spec_window_s = spec.window_s
        self._model = models.label if models is not None else ""
        self._nav = settings.navigation
        # A vertical flight's up rate may be biased (a steady climb is hardly visible in 1 s of IMU data).
        vertical = models is not None and models.trajectory == "vertical"
        self.filter = NavigationFilter(settings.navigation, self.counters, up_rate=vertical)
        self._last_rel_deg = 0.0
        self._max_epoch_m = settings.limits.max_epoch_m

    def add_truth(
        self,
        t_s: float,
        north_m: float,
        east_m: float,
        down_m: float,
        sigma_h_m: float = math.nan,
        sigma_v_m: float = math.nan,
    ) -> None:
        """One GNSS fix at ``t_s`` on the IMU time base (the tracker places it), with its own 1-sigma if
        it says (NaN: the filter's default)."""
        self.filter.add_fix(t_s, north_m, east_m, down_m, sigma_h_m, sigma_v_m)

    def _relative_heading(self, c: ClosedEpoch, problems: list[str]) -> float:
        """The epoch's heading relative to the start; when none is known (noted in ``problems``), the last
        one held."""
        rel = self._heading_of(c)
        if not math.isfinite(rel):
            problems.append("no orientation: heading held")
            return self._last_rel_deg
        self._last_rel_deg = rel
        return rel

    def _heading_of(self, c: ClosedEpoch) -> float:
        sensor_rel = self._sensor.epoch({i: c.yaw[i] for i in c.ids})
        if self._ahrs is None:
            return sensor_rel
        yaw_by_imu = {}
        for imu_id, span in sorted((c.ahrs_samples or {}).items()):
            if len(span) == 0:
                continue
            yaw = self._ahrs.advance(imu_id, span.t_s, span.values)
            if imu_id in c.ids:
                yaw_by_imu[imu_id] = yaw[span.t_s >= c.start_s]
        return self._ahrs.epoch(yaw_by_imu)

    def finish_epoch(self, r: EpochOutput) -> Estimate:
        """The estimate of one epoch's model outputs (``quadnet.runtime.edge.inference``), on the models'
        path."""
        if r.vector is None:
            return self.finish(r.epoch, r.outputs["distance"], r.outputs.get("height", 0.0), r.streamed)
        return self.finish_vector(r.epoch, r.vector, r.outputs.get("height"), r.streamed)

    def _no_estimate(self, c: ClosedEpoch, problems: list[str]) -> Estimate:
        self.counters.epochs_without_imu += 1
        f = self.filter
        return Estimate(
            drone_id=c.drone_id,
            epoch=c.epoch,
            epoch_start_s=c.start_s,
            window_end_ns=0,
            north_m=f.north_m,
            east_m=f.east_m,
            down_m=f.down_m,
            delta_distance_m=0.0,
            delta_height_m=0.0,
            heading_deg=math.nan,
            mode=self.settings.mode,
            imus_used=(),
            degraded=True,
            status="no estimate: no IMU covered the epoch (" + "; ".join(problems) + ")",
            valid=False,
            source=f.source,
            gnss_fused=f.gnss_fused,
            gnss_rejected=f.gnss_rejected,
            reset_counter=f.reset_counter,
            model=self._model,
        )

    def _estimate(self, c: ClosedEpoch, problems: list[str], streamed: bool, **values: object) -> Estimate:
        self.counters.estimates += 1
        self.counters.streamed_epochs += int(streamed)
        return Estimate(
            drone_id=c.drone_id,
            epoch=c.epoch,
            epoch_start_s=c.start_s,
            window_end_ns=c.window_end_ns,
            mode=self.settings.mode,
            imus_used=c.ids,
            degraded=c.degraded,
            status="; ".join(problems) if problems else "ok",
            model=self._model,
            **values,  # type: ignore[arg-type]
        )

    def _stepped(
        self,
        c: ClosedEpoch,
        problems: list[str],
        streamed: bool,
        snap: Snapshot,
        rel_deg: float,
        **values: object,
    ) -> Estimate:
        """The estimate at the filter's state after the epoch (either path)."""
        return self._estimate(
            c,
            problems,
            streamed,
            north_m=snap.north_m,
            east_m=snap.east_m,
            down_m=snap.down_m,
            heading_deg=wrap_deg(rel_deg + math.degrees(snap.angle_rad)),
            position_sigma_m=snap.sigma_m,
            position_cov_ne_m2=snap.cov_ne_m2,
            source=snap.source,
            gnss_age_s=snap.gnss_age_s,
            gnss_fused=snap.gnss_fused,
            gnss_rejected=snap.gnss_rejected,
            scale=snap.scale,
            angle_deg=(math.degrees(snap.angle_rad) + 180.0) % 360.0 - 180.0,
            reset_counter=snap.reset_counter,
            **values,
        )

    def finish(self, c: ClosedEpoch, distance_m: float, height_m: float, streamed: bool = False) -> Estimate:
        """The epoch's heading and dead-reckoning step, given the scalar models' outputs."""
        problems = list(c.problems)
        lim = self._max_epoch_m
        if c.ids and not (-lim <= distance_m <= lim and -lim <= height_m <= lim):
            # Checked inputs cannot give this: a model fault must not move the position.
            problems.append(f"model output out of range ({distance_m:.3g} m, {height_m:.3g} m)")
            c = replace(c, ids=())
        if not c.ids:
            return self._no_estimate(c, problems)
        rel = self._relative_heading(c, problems)
        end_s = c.start_s + self.spec_window_s
        motion = distance_motion(c.start_s, end_s, distance_m, height_m, rel, self._nav)
        snap = self.filter.step(motion, self._sensor.reference_deg)
        # delta_height_m stays the height model's own (the position moves by it plus the up-rate bias).
        return self._stepped(
            c, problems, streamed, snap, rel, delta_distance_m=distance_m, delta_height_m=height_m
        )

    def finish_vector(
        self, c: ClosedEpoch, vector: np.ndarray, height_m: float | None = None, streamed: bool = False
    ) -> Estimate:
        """The epoch's heading and dead-reckoning step, given the displacement model's 6 outputs (and the
        height model's output, the up axis on vertical flights)."""
        forward, left, up, *log_var = (float(v) for v in vector)
        if height_m is not None:
            up = float(height_m)
        problems = list(c.problems)
        lim = self._max_epoch_m
        sigma = tuple(math.exp(0.5 * v) if -60.0 < v < 60.0 else math.nan for v in log_var)
        if c.ids and not (
            all(-lim <= v <= lim for v in (forward, left, up)) and all(0 < s < lim for s in sigma)
        ):
            problems.append(
                f"model output out of range ({forward:.3g}, {left:.3g}, {up:.3g} m, sigma "
                + ", ".join(f"{s:.3g}" for s in sigma)
                + " m)"
            )
            c = replace(c, ids=())
        if not c.ids:
            return self._no_estimate(c, problems)
        rel = self._relative_heading(c, problems)
        variances = (sigma[0] ** 2, sigma[1] ** 2, sigma[2] ** 2)
        end_s = c.start_s + self.spec_window_s
        motion = vector_motion(
            c.start_s,
            end_s,
            forward,
            left,
            up,
            variances,
            rel,
            self._nav.model_variance_scale,
            self._nav.up_variance_scale,
        )
        snap = self.filter.step(motion, self._sensor.reference_deg)
        return self._stepped(
            c,
            problems,
            streamed,
            snap,
            rel,
            delta_distance_m=math.hypot(forward, left),
            delta_height_m=snap.up_m,
            delta_forward_m=forward,
            delta_left_m=left,
            delta_up_m=up,
            delta_sigma_m=sigma,
        )
