"""The online tracker: one sample at a time in, each closed epoch's model input out. It never runs a model.

Time base (``quadnet.runtime.core.timebase``, distrusted by ``quadnet.runtime.edge.clocks``): each IMU's
``sensor_time_us`` on one common clock, in seconds from the first sample. Arrival order does not matter across
IMUs, only each IMU's own clock. Epoch k's window starts at k * window_s; it closes when every IMU still
delivering has a sample at or past the window's last grid time, or once the majority of the IMUs' clocks are
``silence_timeout_s`` past it: the late ones are left out of that epoch and not waited for again until they
catch up (so a dead or lagging sensor costs the timeout once). An IMU whose window disagrees with the others'
(``quadnet.runtime.edge.agreement``) is left out too. The windows and the RDA/ARA rows are
``quadnet.runtime.core.windows``', as the trainer's offline evaluation builds them.

What the tracker produces goes, in order, into its ``out`` list (shared by every tracker of a fleet, so that
one model call per model serves all the drones of a batch, ``quadnet.runtime.edge.inference``):

- ``EpochHead``: with look-ahead on and a streaming pair in the models, once every IMU still delivering
  has reached the window's second-to-last grid time, the epoch's model input less its last column (each IMU's
  window prefix, ``quadnet.runtime.edge.lookahead``). The inference stage runs the prefix graphs on it and
  keeps their states on the head.
- ``ClosedEpoch``: at the close, the whole input, and the head it continues when nothing changed since
  (same IMUs, same prefixes); each used IMU's yaw sums for the heading; with the AHRS heading, every IMU's
  samples since its last epoch. The navigator (``quadnet.runtime.edge.navigation.navigator``) turns it and the
  model outputs into the estimate.

GNSS fixes are placed on the IMU clock (their own ``sensor_time_us`` where a replay set it, else the
majority clock when they arrive) and handed to ``on_truth`` at once (the navigation filter).
Inputs the tracker cannot use are dropped and counted by reason in ``Counters``; it never raises on input.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from quadnet.runtime.core.heading import YawSums
from quadnet.runtime.core.timebase import HALF_WRAP_US, WRAP_US, nearest_branch_us
from quadnet.runtime.core.windows import WindowSpec, model_rows, to_model_input
from quadnet.runtime.edge.agreement import Agreement, Verdict
from quadnet.runtime.edge.clocks import CONFIRMED, NEXT_STEP_US, Clocks
from quadnet.runtime.edge.diagnostics import Counters
from quadnet.runtime.edge.imu_state import STAGE_LIMIT, ImuState
from quadnet.runtime.edge.lookahead import WindowPrefix
from quadnet.runtime.edge.ringbuffer import Span
from quadnet.runtime.edge.settings import TrackerSettings

# The IMUs' clocks are checked for drift against each other every this many epochs.
_DRIFT_EVERY = 5


@dataclass(eq=False)
class EpochHead:
    """An epoch's model input less its last column, built one sample ahead of the close."""

    drone_id: str
    epoch: int
    ids: tuple[int, ...]
    x_head: np.ndarray  # float32 [rows, C, T-1]
    # The prefix graphs' outputs per model task, set by the inference stage; None: not run.
    states: dict[str, list[np.ndarray]] | None = None


@dataclass(eq=False)
class ClosedEpoch:
    """A closed epoch's model input and heading input; ``x`` None: no IMU covered it."""

    drone_id: str
    epoch: int
    start_s: float
    window_end_ns: int  # the largest timestamp_ns among the samples the windows were built from
    ids: tuple[int, ...]
    x: np.ndarray | None  # float32 [rows, C, T]: RDA one row, ARA one per IMU
    head: EpochHead | None  # this epoch's head, when the close only adds the last column to it
    yaw: dict[int, YawSums]  # the sensors' own yaws in the window, per used IMU
    ahrs_samples: dict[int, Span] | None  # AHRS heading: every IMU's samples since its last epoch
    problems: list[str]
    degraded: bool


class LookAhead:
    """Whether trackers build the next window's head ahead of its close.

    The head takes the close's work off the latency path but adds work in total (about 0.3 ms per IMU
    and epoch); a worker that falls behind turns it off for every tracker it serves (one shared switch)
    and back on once it has caught up, so that a big fleet pays nothing for it."""

    __slots__ = ("enabled",)

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled


class Tracker:
    def __init__(
        self,
        settings: TrackerSettings,
        spec: WindowSpec,
        out: list[EpochHead | ClosedEpoch],
        on_truth: Callable[[float, float, float, float, float, float], None],
        counters: Counters | None = None,
        stream_heads: bool = False,
        look_ahead: LookAhead | None = None,
    ) -> None:
        """``stream_heads``: the models have a streaming pair, so heads are worth building."""
        self.settings = settings
        self.spec = spec
        self.out = out
        self.on_truth = on_truth
        self.counters = counters or Counters()
        self.look_ahead = look_ahead or LookAhead()
        self._ahrs = settings.heading == "ahrs"
        # The AHRS needs every sample in the ring at the close anyway: no heads then.
        self._heads = stream_heads and not self._ahrs
        self._imus: dict[int, ImuState] = {}
        self._clocks = Clocks(settings.clock_jump_s, settings.clock_confirm_samples, self.counters)
        self._agreement = Agreement(settings.disagreement_ratio)
        self._catch_up_s = max(4.0 / spec.sample_rate_hz, 0.05)
        self._leader_t_s = -math.inf  # the latest sample time of any IMU: epochs may close past it
        # Fixes before the first IMU sample: (north, east, down, sensor_time_us or None, horizontal and
        # vertical sigma), the latest ``max_pending_truth``.
        self._pending_truth: collections.deque[tuple[float, float, float, int | None, float, float]] = (
            collections.deque()
        )
        self._last_truth_us: int | None = None  # the last fix's sensor_time_us (unwrapped), if it had one
        self._min_truth_us = round(settings.min_truth_interval_s * 1e6)
        # Configured IMU ids none of whose samples reached the tracker, that sent some since the last close
        # (every one dropped at the boundary): flagged in the epoch, as a silent IMU is.
        self._refused: set[int] = set()
        # Per IMU: (its window end's time s, its stamp offset from the IMUs' median, ns) when its drift
        # baseline began (quadnet.runtime.edge.tracker._drifting).
        self._drift_base: dict[int, tuple[float, float]] = {}
        self._drift_now: dict[int, float] = {}  # the last check's verdict
        self._head: tuple[EpochHead, dict[int, WindowPrefix], Verdict] | None = None
        # The counter readings of the samples a confirmed clock jump let in with the last add_imu (a
        # recording's decoder writes the held messages then; quadnet.runtime.edge.codec); None: no
        # confirmation since its reader last reset it.
        self.confirmed_raw_us: list[int] | None = None
        self._advance(0)

    @property
    def held_samples(self) -> int:
        """Samples held for a clock jump's confirmation (neither used nor dropped yet)."""
        return self._clocks.held

    def refused(self, imu_id: int) -> None:
        """A sample on ``imu_id``'s key was dropped before it reached ``add_imu`` (the decoder says)."""
        if imu_id not in self._imus and 1 <= imu_id <= self.settings.max_imus:
            self._refused.add(imu_id)

    def held_of(self, imu_id: int) -> int:
        """The IMU's samples held for a clock jump's confirmation."""
        imu = self._imus.get(imu_id)
        return len(imu.clock.held) if imu is not None and imu.clock is not None else 0

    @property
    def next_epoch(self) -> int:
        """The epoch the tracker is filling (the one a status is about when nothing closes)."""
        return self._epoch

    # ------------------------------------------------------------------------------------------- input

    def add_imu(
        self,
        imu_id: int,
        sensor_time_us: int,
        stamp_ns: int,
        ax: float,
        ay: float,
        az: float,
        gx: float,
        gy: float,
        gz: float,
        yaw_deg: float = math.nan,
    ) -> bool:
        """One sample (acc m/s^2, gyr deg/s, the sensor's ENU yaw or NaN), its values already checked
        (``quadnet.runtime.edge.codec``); True when it went into the IMU's history (not held, not dropped)."""
        imu = self._imus.get(imu_id)
        if imu is None:
            if not 1 <= imu_id <= self.settings.max_imus:
                self.counters.unknown_imu_id += 1
                return False
            imu = self._imus[imu_id] = ImuState(self.settings.ring_capacity_samples)
            imu.clock = self._clocks.clock(imu_id)
        values = (ax, ay, az, gx, gy, gz, yaw_deg)
        clock, clocks = imu.clock, self._clocks
        last = clock.raw_us
        if last is not None and not clock.held:
            step = (sensor_time_us - last + HALF_WRAP_US) % WRAP_US - HALF_WRAP_US
            if 0 < step <= NEXT_STEP_US:  # the IMU's next sample: Clocks.next's rule, written out (hot path)
                t_us = clock.t_us + step
                clocks.received = received = clocks.received + 1
                clock.raw_us = sensor_time_us
                clock.t_us = t_us
                clock.seen_at = received
                if t_us > clocks.leader_us:
                    clocks.leader_us = t_us
                self._use(imu, t_us, stamp_ns, values)
                return True
        t_us = clocks.place(imu_id, int(sensor_time_us), stamp_ns, values)
        if t_us > CONFIRMED:
            self._use(imu, t_us, stamp_ns, values)
            return True
        if t_us == CONFIRMED:  # a held clock jump: its samples, this one the last
            confirmed = self._clocks.take_confirmed()
            self.confirmed_raw_us = [raw for raw, _t, _stamp, _vals in confirmed]
            for _raw, t, stamp, vals in confirmed:
                self._use(imu, t, stamp, vals)
            return True
        return False

    def add_imu_batch(
        self, imu_id: int, raw_us: list[int], stamps_ns: list[int], values: list[list[float]]
    ) -> int:
        """Consecutive samples of one IMU (counter readings, stamps, and per sample [acc x y z m/s^2, gyr
        x y z deg/s, the sensor's ENU yaw or NaN]), their values already checked; returns how many went
        into the IMU's history.

        Exactly ``add_imu`` of each sample in turn (the same clocks, holds, closes and windows): the IMU's
        next samples are taken in one go, a few integer operations each and one list extension for all,
        up to the first that does more than that (it reaches the window's second-to-last or last grid
        time, steps the clock other than by the usual few milliseconds, or would fill the staging), which
        goes ``add_imu``'s way; so does every sample of an IMU that is new, silent or holding a clock
        jump. (Plain lists, not numpy: a publisher's batch is 3-8 samples, where numpy's cost per call is
        more than the work; measured in the README, "Benchmarks".)"""
        n = len(raw_us)
        used = i = 0
        while i < n:
            j = self._bulk(imu_id, raw_us, stamps_ns, values, i)
            if j > i:
                used += j - i
                i = j
                continue
            used += self.add_imu(imu_id, raw_us[i], stamps_ns[i], *values[i])
            i += 1
        return used

    def _bulk(
        self, imu_id: int, raw_us: list[int], stamps_ns: list[int], values: list[list[float]], i: int
    ) -> int:
        """From sample ``i`` on, the IMU's next samples that change nothing but the counters, the clock and
        the staging, taken at once; returns the index after the last one taken (``i``: none)."""
        imu = self._imus.get(imu_id)
        if imu is None or imu.silent or self._pending_truth:
            return i
        clock = imu.clock
        last = clock.raw_us
        if last is None or clock.held or self._leader_t_s >= self._last_grid_s:
            return i
        origin = self._clocks.origin_us
        assert origin is not None
        limit = self._last_grid_s
        if imu.prefix_epoch != self._epoch and self.look_ahead.enabled and not self._ahrs:
            limit = min(limit, self._prefix_s)  # the sample that reaches it builds the window's prefix
        staged_t = imu.staged_t
        # The sample that fills the staging commits it: add_imu's.
        end = min(len(raw_us), i + STAGE_LIMIT - 1 - len(staged_t))
        t_us, t_s = clock.t_us, imu.last_t_s
        j = i
        while j < end:
            raw = raw_us[j]
            step = (raw - last + HALF_WRAP_US) % WRAP_US - HALF_WRAP_US
            if not 0 < step <= NEXT_STEP_US:
                break
            t_next = t_us + step
            t_s_next = (t_next - origin) / 1e6
            if t_s_next >= limit:
                break
            staged_t.append(t_next)
            last, t_us, t_s = raw, t_next, t_s_next
            j += 1
        m = j - i
        if not m:
            return i
        imu.staged_stamp.extend(stamps_ns[i:j])
        imu.staged_values.extend(values[i:j])
        clocks = self._clocks
        clocks.received = received = clocks.received + m
        clock.raw_us = last
        clock.t_us = t_us
        clock.seen_at = received
        if t_us > clocks.leader_us:
            clocks.leader_us = t_us
        self.counters.imu_samples += m
        imu.last_t_s = t_s
        if t_s > self._leader_t_s:
            self._leader_t_s = t_s
        return j

    def _use(self, imu: ImuState, t_us: int, stamp_ns: int, values: tuple[float, ...]) -> None:
        origin = self._clocks.origin_us
        assert origin is not None
        self.counters.imu_samples += 1
        t_s = (t_us - origin) / 1e6
        imu.last_t_s = t_s
        staged = imu.staged_t
        staged.append(t_us)  # the per-sample staging (ImuState.stage), written out on the hot path
        imu.staged_stamp.append(stamp_ns)
        imu.staged_values.append(values)
        if len(staged) >= STAGE_LIMIT:
            imu.commit()
        if imu.silent and t_s >= self._majority_s() - self._catch_up_s:
            imu.silent = False  # caught up with the others: waited for again
        if self._prefix_s <= t_s < self._last_grid_s and imu.prefix_epoch != self._epoch:
            if self.look_ahead.enabled and not self._ahrs:
                if imu.build_prefix(self._epoch, origin, self._grid, self.spec) and self._heads:
                    self._emit_head()
        if t_s > self._leader_t_s:
            self._leader_t_s = t_s
            if self._pending_truth:
                pending, self._pending_truth = self._pending_truth, collections.deque()
                for fix in pending:
                    self._place_truth(*fix)
        if self._leader_t_s >= self._last_grid_s:
            self._close_ready()

    def _majority_s(self) -> float:
        ref = self._clocks.majority_us()
        origin = self._clocks.origin_us
        assert origin is not None and ref is not None
        return (ref - origin) / 1e6

    def add_truth(
        self,
        north_m: float,
        east_m: float,
        down_m: float,
        sensor_time_us: int | None = None,
        sigma_h_m: float = math.nan,
        sigma_v_m: float = math.nan,
    ) -> bool:
        """One GNSS fix (values already checked); True when used.

        With ``sensor_time_us`` (a replay sets it: the fix's time on the IMUs' clock, the flight's
        IMU-to-truth offset applied) the fix is placed there. Without, it is placed at the IMUs' clock when
        it arrived, plus the configured offset: a replay publishes in log-time order and Zenoh keeps that
        order within one subscriber, so that is the fix's own time to within one IMU sample, live, at any
        replay speed, and offline. A fix closer than ``min_truth_interval_s`` to the previous one (by
        their ``sensor_time_us``) is no GNSS's: dropped (``truth_excess``)."""
        counters = self.counters
        if sensor_time_us is not None:
            last = self._last_truth_us
            t_us = sensor_time_us if last is None else nearest_branch_us(sensor_time_us, last)
            if last is not None and abs(t_us - last) < self._min_truth_us:
                counters.truth_excess += 1
                return False
            self._last_truth_us = t_us
        counters.truth_samples += 1
        if self._clocks.origin_us is None:  # placed when the first IMU sample gives the clock
            pending = self._pending_truth
            if len(pending) >= self.settings.max_pending_truth:
                pending.popleft()  # the oldest: no longer counted as used
                counters.truth_samples -= 1
                counters.truth_excess += 1
            pending.append((north_m, east_m, down_m, sensor_time_us, sigma_h_m, sigma_v_m))
        else:
            self._place_truth(north_m, east_m, down_m, sensor_time_us, sigma_h_m, sigma_v_m)
        return True

    def _place_truth(
        self,
        north_m: float,
        east_m: float,
        down_m: float,
        sensor_time_us: int | None,
        sigma_h_m: float = math.nan,
        sigma_v_m: float = math.nan,
    ) -> None:
        origin = self._clocks.origin_us
        assert origin is not None
        ref = self._clocks.majority_us()
        ref_us = ref if ref is not None else self._clocks.leader_us
        if sensor_time_us is None:
            t_s = (ref_us - origin) / 1e6 + self.settings.imu_to_truth_offset_s
        else:
            t_s = (nearest_branch_us(sensor_time_us, ref_us) - origin) / 1e6
        self.on_truth(t_s, north_m, east_m, down_m, sigma_h_m, sigma_v_m)

    def flush(self) -> None:
        """End of the stream: close every epoch that some IMU still covers (the others count as silent)."""
        while any(imu.last_t_s >= self._last_grid_s for imu in self._imus.values()):
            self._close_epoch()

    # ------------------------------------------------------------------------------------------ heads

    def _emit_head(self) -> None:
        """Once every IMU still delivering has its prefix: the epoch's input so far (the same RDA average
        / ARA rows as at the close, less the last column)."""
        k = self._epoch
        prefixes: dict[int, WindowPrefix] = {}
        for imu_id in sorted(self._imus):
            imu = self._imus[imu_id]
            if imu.silent:
                continue
            pre = imu.prefix
            if imu.prefix_epoch != k or pre is None or pre.window is None:
                if imu_id in self._agreement.excluded:
                    continue  # (left out last epoch: not waited for)
                return
            prefixes[imu_id] = pre
        # The agreement is assessed here, off the close; the close takes this verdict when the same IMUs
        # arrive (the prefix lacks the last column: one sample in 120 of the ratio, and of the count).
        verdict = self._agreement.assess(
            {i: p.window for i, p in prefixes.items() if p.window is not None},
            {i: p.yaw_deg.size for i, p in prefixes.items()},
        )
        ids = tuple(i for i in prefixes if i not in verdict.out)
        if not ids:
            return
        rows = model_rows([prefixes[i].window for i in ids], self.settings.mode)
        head = EpochHead(self.settings.drone_id, k, ids, to_model_input(rows))
        self._head = (head, prefixes, verdict)
        self.out.append(head)

    # ------------------------------------------------------------------------------------------ epochs

    def _close_ready(self) -> None:
        """Close every epoch the IMUs have passed: all of them still delivering, or the majority's clock
        ``silence_timeout_s`` past the window's end (the others left out, and not waited for again until
        they catch up)."""
        timeout_s = self.settings.silence_timeout_s
        while self._leader_t_s >= self._last_grid_s:
            waiting = any(imu.last_t_s < self._last_grid_s and not imu.silent for imu in self._imus.values())
            majority_s = self._majority_s()
            if waiting and majority_s < self._last_grid_s + timeout_s:
                return
            behind = int((majority_s - self._last_grid_s) / self.spec.window_s)
            if behind > self.settings.max_gap_epochs:
                self._skip_to(self._epoch + behind)
            else:
                self._close_epoch()

    def _drifting(
        self, epoch: int, origin_us: int, start_s: float, end_s: float, windows: dict[int, np.ndarray]
    ) -> dict[int, float]:
        """The IMUs whose clock drifts against the others' (ppm, + fast), every ``_DRIFT_EVERY`` epochs
        (flagged in between too): a sample at sensor time T of an IMU whose clock runs fast by e arrives e T
        early, so its arrival stamp minus its sensor time (the lower envelope over the window: latency
        jitter only adds) moves by -e per second against the IMUs' median. Needs three IMUs and a baseline
        of ``drift_baseline_s``; an IMU's baseline starts again after a check it missed (a reboot, a gap)."""
        if epoch % _DRIFT_EVERY:
            return {i: ppm for i, ppm in self._drift_now.items() if i in windows}
        envelope: dict[int, float] = {}
        for i in windows:
            span = self._imus[i].commit().span(origin_us, start_s, end_s)
            if span is not None and len(span):
                envelope[i] = float(np.min(span.stamp_ns - span.t_s * 1e9))
        base = self._drift_base
        if len(envelope) < 3:
            base.clear()
            self._drift_now = {}
            return {}
        median = float(np.median(list(envelope.values())))
        for i in list(base):
            if i not in envelope:
                del base[i]
        out: dict[int, float] = {}
        s = self.settings
        for i, lower in envelope.items():
            offset = lower - median
            if i not in base:
                base[i] = (end_s, offset)
                continue
            t0, offset0 = base[i]
            if end_s - t0 >= s.drift_baseline_s:
                ppm = -(offset - offset0) / ((end_s - t0) * 1e3)
                if abs(ppm) > s.max_drift_ppm:
                    out[i] = ppm
        self._drift_now = out
        return out

    def _skip_to(self, epoch: int) -> None:
        """A clock jump left many epochs without data: one empty epoch that says so, then straight on."""
        k = self._epoch
        self.out.append(
            ClosedEpoch(
                drone_id=self.settings.drone_id,
                epoch=k,
                start_s=float(self._grid[0]),
                window_end_ns=0,
                ids=(),
                x=None,
                head=None,
                yaw={},
                ahrs_samples=None,
                problems=[f"the IMUs' clocks jumped: epochs {k}-{epoch - 1} skipped"],
                degraded=True,
            )
        )
        self.counters.epochs += 1
        self.counters.epochs_skipped += epoch - k
        self._head = None
        self._advance(epoch)

    def _advance(self, epoch: int) -> None:
        self._epoch = epoch
        self._grid = self.spec.grid_s(epoch * self.spec.window_s)
        self._last_grid_s = float(self._grid[-1])
        self._prefix_s = float(self._grid[-2])

    def _close_epoch(self) -> None:
        """Build the epoch's windows and advance to the next epoch."""
        k = self._epoch
        start_s, last_s = float(self._grid[0]), float(self._grid[-1])
        origin = self._clocks.origin_us or 0
        windows: dict[int, np.ndarray] = {}
        sums: dict[int, YawSums] = {}
        used_prefix: dict[int, WindowPrefix] = {}
        ahrs: dict[int, Span] | None = {} if self._ahrs else None
        counts: dict[int, int] = {}
        stamps: dict[int, int] = {}
        silent: list[int] = []
        gaps: list[int] = []
        for imu_id in sorted(self._imus):
            imu = self._imus[imu_id]
            if ahrs is not None:  # every sample up to the window's end, whatever the arrival pattern
                ahrs[imu_id] = imu.ahrs_samples(origin, last_s)
            if imu.last_t_s < last_s:
                imu.silent = True
                silent.append(imu_id)
                continue
            got = imu.window(k, origin, self._grid, self.spec)
            if got is None or got[0] is None:
                gaps.append(imu_id)
                continue
            windows[imu_id], stamps[imu_id], sums[imu_id], counts[imu_id], pre = got
            if pre is not None:
                used_prefix[imu_id] = pre
        drifting = self._drifting(k, origin, start_s, last_s, windows)
        ahead = self._head[2] if self._head is not None and self._head[0].epoch == k else None
        if ahead is None or ahead.ids != tuple(sorted(windows)):
            ahead = self._agreement.assess(windows, counts)
        disagree = self._agreement.accept(ahead)
        for imu_id in disagree:
            del windows[imu_id]
        refused = sorted(i for i in self._refused if i not in self._imus)
        self._refused = set()
        self._advance(k + 1)
        self.counters.epochs += 1
        self.counters.imus_left_out += len(silent) + len(gaps) + len(disagree) + len(refused)
        self.counters.imus_disagreeing += len(disagree)
        self.counters.imus_drifting += len(drifting)
        problems = [f"imu {','.join(map(str, silent))} silent"] if silent else []
        if gaps:
            problems.append(f"imu {','.join(map(str, gaps))} gap")
        problems += [f"imu {i} left out: {why}" for i, why in sorted(disagree.items())]
        if refused:
            problems.append(f"imu {','.join(map(str, refused))} dropped: every sample invalid")
        problems += [
            f"imu {i} clock drifts {ppm:+.0f} ppm against the others" for i, ppm in sorted(drifting.items())
        ]
        window_end_ns = max((stamps[i] for i in windows), default=0)
        ids = tuple(sorted(windows))
        x = to_model_input(model_rows([windows[i] for i in ids], self.settings.mode)) if ids else None
        head = None
        if self._head is not None:
            candidate, prefixes, _ = self._head
            if (
                candidate.epoch == k
                and candidate.ids == ids
                and all(used_prefix.get(i) is prefixes[i] for i in ids)
            ):
                head = candidate
            self._head = None
        self.out.append(
            ClosedEpoch(
                drone_id=self.settings.drone_id,
                epoch=k,
                start_s=start_s,
                window_end_ns=window_end_ns,
                ids=ids,
                x=x,
                head=head,
                yaw=sums,
                ahrs_samples=ahrs,
                problems=problems,
                degraded=len(ids) < len(self._imus) or bool(refused) or bool(drifting),
            )
        )
