"""The live runtime's lifecycle: models, Zenoh session, subscription, worker, and a clean end.

    load the models (a bad models directory fails before any session exists) -> open the session -> live view
    and recorder (``quadnet.runtime.edge.taps``) -> fleet -> subscriber -> worker -> ready line -> serve until
    SIGINT/SIGTERM (or, with ``--replay``, until the in-process replay is done and flushed) -> stop the worker
    within the shutdown budget -> close the subscriber, the recording, the view and the session -> summary,
    diagnostics

``--drone ID`` serves one drone; ``--drone '*'`` every drone on the network (``quadnet.runtime.edge.fleet``);
``--drone 'east-*'`` the drones whose id matches (a ``*`` inside an id matches any characters, Zenoh's
``$*``), so that several runtimes behind one router share a fleet, each drone served by one of them.
With ``replay`` set, a replay of that log runs in the same process on a second session connected to this
one over loopback (the README's first command), and the run ends with the summary against the log's truth.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from dataclasses import asdict, dataclass, replace
from typing import TextIO

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.frames import GeodeticOrigin
from quadnet.runtime.core.scoring import evaluate, format_summary
from quadnet.runtime.core.topics import KEY_PREFIX
from quadnet.runtime.edge import diagnostics
from quadnet.runtime.edge.console import EpochPrinter
from quadnet.runtime.edge.fleet import ANY_DRONE, Fleet, Kind, check_drone, subscription_key, wake_key
from quadnet.runtime.edge.inference import ModelSet, load_models
from quadnet.runtime.edge.live_view import LiveView
from quadnet.runtime.edge.navigation.navigator import track_of
from quadnet.runtime.edge.process import exit_status, long_lived_heap, signal_name, stop_on_signals
from quadnet.runtime.edge.recorder import Recorder
from quadnet.runtime.edge.replay import replay_log
from quadnet.runtime.edge.runner import settings_for_log, trajectory_of
from quadnet.runtime.edge.settings import DEFAULTS, RunSettings, TrackerSettings, ZenohSettings
from quadnet.runtime.edge.taps import Taps, contract_topics, viewer_topics
from quadnet.runtime.edge.transport import (
    LOOPBACK,
    Inbound,
    SessionPlan,
    connected_to,
    open_session,
    plan_session,
)
from quadnet.runtime.edge.worker import FLUSH, STOP, TICK, Worker
from quadnet.runtime.edge.zenoh_config import inbound_message_bytes, queue_capacity
from quadnet.runtime.flightlog import check_recording_path, read_flight, read_flight_meta

log = logging.getLogger("runtime")

TICK_PERIOD_S = 0.5
# A drone pattern's wake-up key takes this for its '*' (``select_drones``).
_PATTERN_WAKE = "_runtime"


@dataclass(frozen=True)
class DroneSelection:
    """Which drones a runtime serves: one id, every drone (``*``) or the ids a pattern matches."""

    drone: str  # what --drone said
    fleet: str  # the Fleet's: the one id, or ANY_DRONE (one tracker per drone id that arrives)
    key: str  # the subscription
    wake: str  # the worker's wake-up key, inside the subscription

    @property
    def many(self) -> bool:
        return self.fleet == ANY_DRONE


def select_drones(drone: str) -> DroneSelection:
    """``drone`` as a subscription: an id, ``*``, or a pattern whose ``*`` stand for any characters within
    the id (``east-*``: Zenoh's ``quadnet/east-$*/**``, so only those drones' samples ever arrive)."""
    if drone == ANY_DRONE or "*" not in drone:
        check_drone(drone)
        return DroneSelection(drone, drone, subscription_key(drone), wake_key(drone))
    try:
        check_drone(drone.replace("*", _PATTERN_WAKE))
        usable = "**" not in drone
    except QuadnetError:
        usable = False
    if not usable:
        raise QuadnetError(
            f"drone pattern {drone!r} must be one id chunk with '*' for any characters (no / $ ? # **), "
            "e.g. 'east-*'"
        )
    chunk = drone.replace("*", "$*")
    return DroneSelection(
        drone, ANY_DRONE, f"{KEY_PREFIX}/{chunk}/**", wake_key(drone.replace("*", _PATTERN_WAKE))
    )


def _replay_peer(plan: SessionPlan) -> ZenohSettings:
    """The in-process replay's session: connected to where the runtime listens (or to its router)."""
    targets = (
        tuple(e.replace("0.0.0.0", LOOPBACK).replace("[::]", LOOPBACK) for e in plan.listen) or plan.connect
    )
    if not targets:
        raise QuadnetError("with --replay the runtime needs a --listen or --connect endpoint for the replay")
    return ZenohSettings(mode="peer", connect=targets, listen_when_alone=False)


def _message_limit(plan: SessionPlan) -> int:
    """The session's message limit as Zenoh has it (a config file may have set its own)."""
    try:
        return int(json.loads(plan.config.get_json("transport/link/rx/max_message_size")))
    except (ValueError, TypeError):
        return inbound_message_bytes(1 << 20)


def _tracker_settings(run: RunSettings, meta: dict, fleet_mode: bool) -> TrackerSettings:
    # With '*' every drone's tracker gets these settings with its own id (set when it first shows up).
    base_id = DEFAULTS.tracker.drone_id if fleet_mode else run.drone_id
    common = {"drone_id": base_id, "mode": run.mode, "heading": run.heading, "max_imus": run.imus}
    if run.replay:
        return settings_for_log(meta, limits=run.limits, **common)
    return replace(
        DEFAULTS.tracker, imu_to_truth_offset_s=run.imu_to_truth_offset_s, limits=run.limits, **common
    )


def run_service(run: RunSettings, out: TextIO = sys.stdout, err: TextIO = sys.stderr) -> int:
    drones = select_drones(run.drone_id)
    fleet_mode = drones.many
    if fleet_mode and (run.replay or run.record or run.view):
        raise QuadnetError(
            "--replay, --record and --foxglove serve one drone: give --drone ID, not '*' or a pattern"
        )
    if run.record is not None:
        check_recording_path(run.record, source=run.replay)
    if run.diagnostics is not None:
        diagnostics.check_record_path(run.diagnostics)
    meta = read_flight_meta(run.replay) if run.replay else {}
    trajectory = run.trajectory or (trajectory_of(meta) if run.replay else None)
    # Models first: a bad models directory fails before any Zenoh session or subscription exists.
    models = load_models(
        run.models_dir, trajectory, run.precision, run.service.onnx_threads, run.streaming, run.model
    )
    tracker_settings = _tracker_settings(run, meta, fleet_mode)
    message_bytes = inbound_message_bytes(run.limits.max_payload_bytes)
    plan = plan_session(replace(run.zenoh, max_message_bytes=message_bytes))
    replay_zenoh = _replay_peer(plan) if run.replay else None
    stop = threading.Event()
    with stop_on_signals(stop) as caught, long_lived_heap():
        worker = _serve(run, drones, models, tracker_settings, plan, replay_zenoh, meta, stop, out, err)
    if caught:
        log.info("stopped by %s", signal_name(caught[0]))
    if worker.error is not None:
        raise QuadnetError(f"the runtime's worker failed: {type(worker.error).__name__}: {worker.error}")
    counters = worker.fleet.counters()
    if run.replay and not caught and worker.flushed.is_set():
        if any(e.valid for e in worker.estimates):
            summary = evaluate(
                track_of(worker.estimates),
                read_flight(run.replay),
                models.spec.window_s,
                counters.dropped(),
                has_height=models.has_height,
                latency_ms=list(worker.latency_ms),
                spec=models.spec,
            )
            print(format_summary(summary), file=out, flush=True)
        else:
            print("summary: no estimate (no epoch was covered by any IMU)", file=out, flush=True)
    record = diagnostics.record(
        counters,
        fleet=asdict(worker.fleet.fleet_counters),
        drones=len(worker.fleet.drones),
        received=worker.inputs,
        behind_batches=worker.behind_batches,
        unprocessed=worker.unprocessed,
        stages=worker.stages_ms,
        latency_ms=worker.latency_ms,
        signal=signal_name(caught[0]) if caught else None,
    )
    log.info(diagnostics.counters_line(record))
    stages = diagnostics.stages_line(record)
    if stages:
        log.info(stages)
    if run.diagnostics is not None:
        diagnostics.write_record(run.diagnostics, record)
    return exit_status(caught) if run.replay else 0


def _recorder(
    run: RunSettings, models: ModelSet, tracker: TrackerSettings, meta: dict, origin: GeodeticOrigin | None
) -> Recorder:
    flight_meta = dict(meta) if meta else {"source": "runtime --record", "drone_id": run.drone_id}
    # What a replay of the recording needs to give the same estimates: the models' trajectory and the truth
    # offset this run used.
    flight_meta["recorded_by"] = "runtime --record"
    flight_meta["trajectory"] = models.trajectory
    flight_meta["imu_to_truth_offset_s"] = tracker.imu_to_truth_offset_s
    if origin is not None:
        flight_meta["geodetic_origin"] = origin.as_meta()
    assert run.record is not None
    return Recorder(
        run.record,
        flight_meta,
        {
            "mode": run.mode,
            "heading": run.heading,
            "models": list(models.names),
            "precision": run.precision,
            "streaming": models.streaming,
            "drone_id": run.drone_id,
            "replay": str(run.replay or ""),
        },
    )


def _serve(
    run: RunSettings,
    drones: DroneSelection,
    models: ModelSet,
    tracker_settings: TrackerSettings,
    plan: SessionPlan,
    replay_zenoh: ZenohSettings | None,
    meta: dict,
    stop: threading.Event,
    out: TextIO,
    err: TextIO,
) -> Worker:
    with open_session(plan, stop, log.info) as session:
        taps = _taps(run, models, tracker_settings, meta)
        fleet = Fleet(
            session,
            models,
            tracker_settings,
            drones.fleet,
            on_input=taps.input if taps else None,
            max_drones=run.service.max_drones,
            drone_idle_s=run.service.drone_idle_s,
        )
        fleet.routes[drones.wake] = (Kind.WAKE, None, None)  # a pattern's wake key is not the fleet's
        # One subscriber for every input: Zenoh keeps the publish order within a subscriber, not across two,
        # and the truth messages are placed on the IMU clock by their order among the samples.
        capacity = queue_capacity(run.service.queue_capacity_messages, _message_limit(plan))
        inbound = Inbound(session, drones.key, drones.wake, capacity)
        printer = None if run.quiet else EpochPrinter(out, tag_drone=fleet.pattern == ANY_DRONE)
        worker = Worker(
            inbound, fleet, taps, printer, keep_estimates=run.replay is not None, settings=run.service
        )
        worker.start()
        links = [f"listening on {', '.join(plan.listen)}"] if plan.listen else []
        far = connected_to(session) or plan.connect
        if far:
            links.append(f"connected to {', '.join(far)}" + (" (router)" if plan.mode == "client" else ""))
        if taps is not None and taps.view is not None:
            links.append(f"foxglove on {taps.view.url}")
        log.info(
            f"ready: drone {drones.drone}, {run.mode}, models {', '.join(models.names)}, "
            f"subscribed {drones.key}; {'; '.join(links) or 'no link yet'}"
        )
        try:
            ticker = threading.Thread(
                target=_tick, args=(inbound, worker, stop), name="quadnet-tick", daemon=True
            )
            ticker.start()
            if run.replay and replay_zenoh is not None:
                _run_replay(run, replay_zenoh, inbound, worker, stop)
            else:
                while not stop.wait(0.2):
                    if worker.error is not None or not worker.is_alive():
                        break
        finally:
            stop.set()  # the ticker's end (and the replay's, when the worker failed)
            worker.deadline = time.monotonic() + run.service.shutdown_budget_s
            if not worker.loop_done.is_set():
                inbound.control(STOP)  # after everything already queued, or the deadline
            worker.loop_done.wait(run.service.shutdown_budget_s + 0.2)
            inbound.close()  # ends the worker's draining of what came after
            worker.join(1.0)
            if worker.unprocessed:
                log.warning("%d queued message(s) not processed at shutdown", worker.unprocessed)
            if taps is not None:
                _close_taps(taps)
    return worker


def _taps(run: RunSettings, models: ModelSet, tracker: TrackerSettings, meta: dict) -> Taps | None:
    """The recording and the live view, if asked for (the view first: a busy port leaves no file)."""
    if not (run.record or run.view):
        return None
    origin = run.origin or GeodeticOrigin.from_meta(meta.get("geodetic_origin"))
    view = None
    if run.view:  # every channel advertised from the start (quadnet.runtime.edge.live_view)
        view = LiveView(run.view, contract_topics(run.imus) + viewer_topics(origin).topics())
    try:
        recorder = _recorder(run, models, tracker, meta, origin) if run.record else None
    except BaseException:
        if view is not None:
            view.close()
        raise
    return Taps(recorder, view, models.spec.window_s, origin)


def _close_taps(taps: Taps) -> None:
    taps.close()
    if taps.recorder is not None:
        logging.getLogger("runtime.recorder").info(
            "recorded %d messages to %s", taps.recorder.message_count, taps.recorder.path
        )
    if taps.view is not None:
        view = taps.view
        logging.getLogger("runtime.foxglove").log(
            logging.WARNING if view.dropped else logging.INFO,
            "%d messages sent to the view, %d dropped (view behind)",
            view.sent,
            view.dropped,
        )


def _tick(inbound: Inbound, worker: Worker, stop: threading.Event) -> None:
    """Twice a second, a tick for the worker (status of silent drones, eviction of idle ones)."""
    while not stop.wait(TICK_PERIOD_S) and not worker.loop_done.is_set():
        inbound.control(TICK)


def _run_replay(
    run: RunSettings, replay_zenoh: ZenohSettings, inbound: Inbound, worker: Worker, stop: threading.Event
) -> None:
    assert run.replay is not None
    settings = replace(run.replay_settings, drone_id=run.drone_id)
    published: list[int] = []
    failure: list[BaseException] = []

    def publish() -> None:
        try:
            with open_session(plan_session(replay_zenoh)) as session:
                published.append(replay_log(session, run.replay, settings, stop).published)
        except Exception as exc:  # any failure of the replay thread is reported by the main thread
            failure.append(exc)

    thread = threading.Thread(target=publish, name="quadnet-replay", daemon=True)
    thread.start()
    while thread.is_alive():
        thread.join(0.1)
        if worker.error is not None:
            stop.set()
    if failure:
        exc = failure[0]
        raise exc if isinstance(exc, QuadnetError) else QuadnetError(f"replay failed: {exc}")
    if stop.is_set() or not published:
        return
    # All published samples in (or no progress for drain_idle_s), then the end of the stream.
    last, idle_since = -1, time.monotonic()
    while worker.inputs < published[0] and not stop.is_set():
        if worker.inputs != last:
            last, idle_since = worker.inputs, time.monotonic()
        elif time.monotonic() - idle_since > run.service.drain_idle_s:
            break
        time.sleep(0.005)
    inbound.control(FLUSH)
    while not worker.flushed.wait(0.1):
        if stop.is_set() or worker.error is not None or not worker.is_alive():
            break
