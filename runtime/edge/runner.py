"""Offline runner: a flight log replayed through the live pipeline in-process, without Zenoh.

The messages go in log-time order, stamped with their log times (as ``runtime replay`` would stamp them at
real time), one at a time through the decoder and the tracker, and whatever the tracker puts out goes through
the inference stage and the navigator at once, as a live worker does at the end of each batch. So this gives
the live runtime's estimates on the same log. The trainer uses it for its full-trajectory figures. Which GNSS
fixes it feeds is a ``quadnet.runtime.core.protocols.GnssPlan``, as ``runtime replay`` would publish them
(``quadnet.runtime.core.protocols.plan_for_log``: a dataset log's first 5 s, a recording's every fix).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from quadnet.contract.messages_pb2 import ImuBatch, ImuSample
from quadnet.runtime.core.batches import BatchSettings, batched
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.manifest import ANY_TRAJECTORY, TRAJECTORIES
from quadnet.runtime.core.protocols import FixSchedule, GnssPlan, plan_for_log
from quadnet.runtime.core.scoring import Summary, evaluate
from quadnet.runtime.core.timebase import truth_sensor_time_us
from quadnet.runtime.core.topics import TRUTH_TOPIC, imu_id_from_topic
from quadnet.runtime.edge.codec import Decoder
from quadnet.runtime.edge.diagnostics import Counters
from quadnet.runtime.edge.inference import Inference, ModelSet, load_models
from quadnet.runtime.edge.navigation.navigator import Estimate, Navigator, track_of
from quadnet.runtime.edge.settings import DEFAULTS, TrackerSettings
from quadnet.runtime.edge.tracker import ClosedEpoch, EpochHead, LookAhead, Tracker
from quadnet.runtime.flightlog import iter_messages, read_flight, read_flight_meta


@dataclass(frozen=True)
class RunResult:
    estimates: list[Estimate]  # every closed epoch, in order; ``valid`` False where no IMU covered it
    counters: Counters
    settings: TrackerSettings
    models: ModelSet
    gnss: GnssPlan = field(default_factory=GnssPlan)  # the fixes it was fed
    # ``navigate`` only: the times (IMU base) of the fixes the plan moved, and of those the filter rejected.
    jumped_t_s: tuple[float, ...] = ()
    rejected_t_s: tuple[float, ...] = ()


def trajectory_of(meta: dict) -> str | None:
    """The trajectory of a flight log, from its metadata's trajectory/folder (straight flights are
    horizontal); None where it does not say (a recording of a run that served any trajectory)."""
    value = str(meta.get("trajectory", meta.get("folder", "")))
    if value == "straight":
        return "horizontal"
    if value in ("", ANY_TRAJECTORY):
        return None
    if value not in TRAJECTORIES:
        raise QuadnetError(
            f"the flight log says its trajectory is {value!r}, not one of {', '.join(TRAJECTORIES)}; "
            "pass --trajectory"
        )
    return value


def settings_for_log(
    meta: dict, base: TrackerSettings = DEFAULTS.tracker, **changes: object
) -> TrackerSettings:
    """Tracker settings for a flight log: the IMU-to-truth offset from its metadata."""
    offset = float(meta.get("imu_to_truth_offset_s", 0.0))
    return replace(base, imu_to_truth_offset_s=offset, **changes)  # type: ignore[arg-type]


class OfflinePipeline:
    """One drone's decoder, tracker, navigator and inference stage, fed one message at a time
    (``navigator``: anything with the navigator's ``add_truth`` and ``finish_epoch``; default a Navigator)."""

    def __init__(
        self,
        settings: TrackerSettings,
        models: ModelSet,
        look_ahead: LookAhead | None = None,
        navigator: Any = None,
    ) -> None:
        self.counters = Counters()
        self.outbox: list[EpochHead | ClosedEpoch] = []
        self.navigator = navigator or Navigator(settings, models.spec, self.counters, models)
        self.tracker = Tracker(
            settings,
            models.spec,
            self.outbox,
            self.navigator.add_truth,
            self.counters,
            stream_heads=models.streaming,
            look_ahead=look_ahead,
        )
        self.decoder = Decoder(self.tracker)
        self.inference = Inference(models)
        self.estimates: list[Estimate] = []

    def drain(self) -> None:
        """Models and navigation of whatever the tracker put out."""
        if not self.outbox:
            return
        items = list(self.outbox)
        self.outbox.clear()
        for r in self.inference.run(items):
            self.estimates.append(self.navigator.finish_epoch(r))

    def flush(self) -> None:
        self.drain()
        self.tracker.flush()
        self.drain()


def run_log_detailed(
    log_path: str | Path,
    models: ModelSet | str | Path,
    mode: str,
    heading: str = "sensor",
    settings: TrackerSettings | None = None,
    precision: str = "float32",
    look_ahead: LookAhead | None = None,
    model: str | None = None,
    gnss: GnssPlan | None = None,
    batches: BatchSettings | None = None,
) -> RunResult:
    """Every epoch's estimate of a flight log (``models``: a loaded ModelSet, or the models directory and
    ``model`` the path to load from it: None the runtime's default; ``gnss``: the fixes fed, as
    ``quadnet.runtime.core.protocols.plan_for_log``). ``batches``: the IMU samples in ImuBatches as ``runtime
    replay`` publishes them (None: one ImuSample per message)."""
    meta = read_flight_meta(log_path)
    if not isinstance(models, ModelSet):
        models = load_models(models, trajectory_of(meta), precision, model=model)
    settings = settings or settings_for_log(meta, mode=mode, heading=heading)
    pipeline = OfflinePipeline(settings, models, look_ahead)
    decoder = pipeline.decoder
    plan = plan_for_log(meta, gnss)
    for topic, item in log_inputs(log_path, meta, settings.drone_id, batches, plan):
        if topic == TRUTH_TOPIC:
            decoder.truth_message(*item)
        else:
            imu_id = imu_id_from_topic(topic)
            if imu_id is None:
                continue
            if isinstance(item, ImuBatch):
                decoder.imu_batch(imu_id, item)
            else:
                decoder.imu_message(imu_id, item, stamp_ns=item.timestamp_ns)
        pipeline.drain()
    pipeline.flush()
    return RunResult(pipeline.estimates, pipeline.counters, settings, models, plan)


@dataclass
class Capture:
    """One pass of a log through the decoder, the tracker and the models: what its navigator was fed, in
    order, each fix with its log time. ``navigate`` feeds it to a fresh navigator with any GNSS plan (and
    navigation settings): the estimates of a run with that plan, the tracker and models run once."""

    events: list = field(
        default_factory=list
    )  # (log_time_ns, t_s, north, east, down, sigma h, v) | EpochOutput
    counters: Counters = field(default_factory=Counters)
    settings: TrackerSettings = DEFAULTS.tracker
    models: ModelSet | None = None
    meta: dict = field(default_factory=dict)
    log_start_ns: int = 0
    log_end_ns: int = 0
    _times: collections.deque = field(default_factory=collections.deque)

    def add_truth(self, t_s: float, *fix: float) -> None:
        self.events.append((self._times.popleft(), t_s, *fix))

    def finish_epoch(self, r: Any) -> None:
        self.events.append(r)


def capture_log(
    log_path: str | Path,
    models: ModelSet | str | Path,
    mode: str,
    heading: str = "sensor",
    settings: TrackerSettings | None = None,
    precision: str = "float32",
    model: str | None = None,
) -> Capture:
    """The log once through decoder, tracker and models, every fix kept (``navigate`` applies a plan)."""
    meta = read_flight_meta(log_path)
    if not isinstance(models, ModelSet):
        models = load_models(models, trajectory_of(meta), precision, model=model)
    settings = settings or settings_for_log(meta, mode=mode, heading=heading)
    capture = Capture(settings=settings, models=models, meta=meta)
    pipeline = OfflinePipeline(settings, models, navigator=capture)
    capture.counters = pipeline.counters
    decoder = pipeline.decoder
    imported = "recorded_by" not in meta
    offset_s = float(meta.get("imu_to_truth_offset_s", 0.0))
    first = True
    for message in iter_messages(log_path):
        if first:
            capture.log_start_ns, first = message.log_time_ns, False
        capture.log_end_ns = message.log_time_ns
        if message.topic == TRUTH_TOPIC:
            sensor_us = truth_sensor_time_us(message.log_time_ns, offset_s) if imported else None
            capture._times.append(message.log_time_ns)
            if not decoder.truth_message(message.message, sensor_us):
                capture._times.pop()
        else:
            imu_id = imu_id_from_topic(message.topic)
            if imu_id is not None:
                decoder.imu_message(imu_id, message.message, stamp_ns=message.log_time_ns)
        pipeline.drain()
    pipeline.flush()
    return capture


def navigate(
    capture: Capture, gnss: GnssPlan | None = None, settings: TrackerSettings | None = None
) -> RunResult:
    """The run of a captured log with the plan's fixes (default
    ``quadnet.runtime.core.protocols.plan_for_log``) through a fresh navigator (``settings``: default the
    capture's)."""
    assert capture.models is not None
    settings = settings or capture.settings
    plan = plan_for_log(capture.meta, gnss)
    schedule = FixSchedule(plan)
    schedule.start(capture.log_start_ns)
    counters = Counters()
    navigator = Navigator(settings, capture.models.spec, counters, capture.models)
    navigator.filter.rejected_times = rejected = []
    jumped = []
    estimates = []
    for event in capture.events:
        if isinstance(event, tuple):
            log_time_ns, t_s, north, east, down, sigma_h, sigma_v = event
            offset = schedule.fix(log_time_ns)
            if offset is not None:
                if offset != (0.0, 0.0):
                    jumped.append(t_s)
                navigator.add_truth(t_s, north + offset[0], east + offset[1], down, sigma_h, sigma_v)
        else:
            estimates.append(navigator.finish_epoch(event))
    total = Counters()
    total.add(capture.counters)
    for name in ("gnss_fused", "gnss_rejected", "gnss_stale", "gnss_resets"):
        setattr(total, name, getattr(counters, name))
    return RunResult(estimates, total, settings, capture.models, plan, tuple(jumped), tuple(rejected))


def log_inputs(
    log_path: str | Path,
    meta: dict,
    drone_id: str,
    batches: BatchSettings | None = None,
    gnss: GnssPlan | None = None,
) -> list[tuple[str, object]]:
    """A flight log's inputs as a replay publishes them, in order: ("truth", (fix, its sensor time or
    None)) and ("imu/K", ImuSample), stamped with their log times (as a replay at real time stamps them);
    with ``batches`` the samples in ImuBatches where the replay's batching ends them (an untimed fix after
    every pending batch: the runtime places it on arrival). ``gnss``: the fixes kept and moved (None: every
    fix as it is)."""
    imported = "recorded_by" not in meta  # as a replay stamps an imported flight's fixes: on the sensor clock
    offset_s = float(meta.get("imu_to_truth_offset_s", 0.0))
    schedule = FixSchedule(gnss or GnssPlan())
    stream: list[tuple[str, object, int]] = []
    for message in iter_messages(log_path):
        msg = message.message
        schedule.start(message.log_time_ns)
        if message.topic == TRUTH_TOPIC:
            offset = schedule.fix(message.log_time_ns)
            if offset is None:
                continue
            if offset != (0.0, 0.0):
                msg = type(msg).FromString(msg.SerializeToString())
                msg.north_m += offset[0]
                msg.east_m += offset[1]
            sensor_us = truth_sensor_time_us(message.log_time_ns, offset_s) if imported else None
            stream.append((message.topic, (msg, sensor_us), message.log_time_ns))
        elif imu_id_from_topic(message.topic) is not None:
            sample = ImuSample.FromString(msg.SerializeToString())  # (a log's own schema's class)
            sample.timestamp_ns = message.log_time_ns
            sample.drone_id = drone_id
            stream.append((message.topic, sample, message.log_time_ns))
    if batches is None:
        return [(topic, item) for topic, item, _ in stream]
    return batched(stream, batches, flush_before=lambda topic, item: item[1] is None)  # type: ignore[index]


def summarize(log_path: str | Path, result: RunResult) -> Summary:
    """The evaluation of a run against the log's own truth."""
    return evaluate(
        track_of(result.estimates),
        read_flight(log_path),
        result.models.spec.window_s,
        result.counters.dropped(),
        has_height=result.models.has_height,
        spec=result.models.spec,
    )
