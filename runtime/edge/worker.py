"""The worker thread: the only thread that touches the drones' pipelines.

An IMU key's message is an ``ImuBatch`` where its Zenoh encoding's schema says ``quadnet.v1.ImuBatch``, and
an ``ImuSample`` otherwise (``quadnet.runtime.edge.codec`` checks either).

    Zenoh FIFO --batch--> route each sample to its drone (decoder -> tracker) --> the fleet's outbox -->
    Inference.run (all drones, one call per model) --> each drone's navigator --> publish, record, print

A batch is what is queued, up to ``max_batch_messages``, and ends at the latest ``batch_budget_s`` after
the first tracker output of the batch (what batching may add to a latency). A batch longer than
``look_ahead_max_batch_messages`` means the worker is behind: it stops the trackers building windows
ahead of their close until it has caught up.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

import zenoh

from quadnet.contract.messages_pb2 import DroneStatus, ImuBatch
from quadnet.runtime.edge.codec import to_message
from quadnet.runtime.edge.fleet import Drone, Fleet, Kind
from quadnet.runtime.edge.inference import Inference
from quadnet.runtime.edge.navigation.navigator import Estimate
from quadnet.runtime.edge.settings import ServiceSettings
from quadnet.runtime.edge.taps import Taps
from quadnet.runtime.edge.transport import Inbound, encoding_of

FLUSH = "flush"
STOP = "stop"
TICK = "tick"  # the main thread's, twice a second: status of silent drones, eviction of idle ones
# An IMU key's message is an ImuBatch when its encoding's schema says so, else an ImuSample (the contract).
BATCH_ENCODING = encoding_of(ImuBatch)


class Worker(threading.Thread):
    def __init__(
        self,
        inbound: Inbound,
        fleet: Fleet,
        recorder: Taps | None,
        on_estimate: Callable[[Estimate], None] | None,
        keep_estimates: bool,
        settings: ServiceSettings,
    ) -> None:
        """``recorder``: the recording and live view (``quadnet.runtime.edge.taps``), given every input,
        estimate and status; ``on_estimate``: called with every estimate after its publish (the console
        lines)."""
        super().__init__(name="quadnet-worker", daemon=True)
        self.inbound = inbound
        self.fleet = fleet
        self.inference = Inference(fleet.models)
        self.recorder = recorder
        self.on_estimate = on_estimate
        self.keep_estimates = keep_estimates
        self.max_batch = settings.max_batch_messages
        self.batch_budget_s = settings.batch_budget_s
        self.look_ahead_max = settings.look_ahead_max_batch_messages
        self.silent_status_s = settings.silent_status_s
        self.behind_batches = 0  # batches after which the look-ahead was off (diagnostics)
        self.processed = 0
        self.inputs = 0  # imu/K, truth and other input messages handled (what the replays published)
        self.unprocessed = 0  # taken from the FIFO after the shutdown deadline, not handled
        self.estimates: list[Estimate] = []
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=100_000)
        # Where an epoch's latency goes (diagnostics, ms): one row per batch that closed epochs.
        self.stages_ms: collections.deque[tuple[float, ...]] = collections.deque(maxlen=100_000)
        self.flushed = threading.Event()
        self.loop_done = threading.Event()
        self.deadline: float | None = None  # monotonic time after which the worker stops, queue or not
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._loop()
        except Exception as exc:  # handed to the main thread, which reports it and shuts down
            self.error = exc
        finally:
            self.loop_done.set()
            self._discard()

    def _loop(self) -> None:
        handler = self.inbound.handler
        recv, try_recv = handler.recv, handler.try_recv
        routes, route_of = self.fleet.routes, self.fleet.route
        outbox = self.fleet.outbox
        max_batch, budget_s = self.max_batch, self.batch_budget_s
        imu_kind, truth_kind, other_kind, wake_kind = Kind.IMU, Kind.TRUTH, Kind.OTHER, Kind.WAKE
        token = self.inbound.token
        look_ahead = self.fleet.look_ahead
        batch_encoding = BATCH_ENCODING
        while True:
            try:
                sample = recv()
            except zenoh.ZError:  # the subscriber is closed and the FIFO drained
                return
            n = inputs = 0
            now_s = time.monotonic()
            first_out = 0.0
            first_out_wall_ns = 0
            stop = False
            while sample is not None:  # one batch: what is queued, within max_batch and the budget
                key_expr = str(sample.key_expr)
                kind, drone, imu_id = routes.get(key_expr) or route_of(key_expr)
                if drone is not None:
                    drone.last_input_s = now_s
                    if kind is imu_kind:
                        if sample.encoding == batch_encoding:
                            drone.decoder.imu_batch_payload(imu_id, sample.payload.to_bytes())
                        else:
                            drone.decoder.imu_payload(imu_id, sample.payload.to_bytes())
                    elif kind is truth_kind:
                        drone.decoder.truth_payload(sample.payload.to_bytes())
                    elif kind is other_kind:
                        drone.decoder.imu_payload(None, sample.payload.to_bytes())
                    inputs += 1
                elif kind is wake_kind and sample.payload.to_bytes() == token:
                    self.inputs += inputs
                    inputs = 0
                    stop = self._commands()
                    if stop:
                        break
                n += 1
                if n >= max_batch:
                    break
                if outbox:  # the models have work: end the batch within the budget
                    now = time.perf_counter()
                    if not first_out:
                        first_out = now
                        first_out_wall_ns = time.time_ns()
                    elif now - first_out > budget_s:
                        break
                sample = try_recv()
            self.processed += n
            self.inputs += inputs
            ahead = n <= self.look_ahead_max
            if look_ahead.enabled != ahead:
                look_ahead.enabled = ahead
            if not ahead:
                self.behind_batches += 1
            if outbox:
                self._models_and_emit(first_out, first_out_wall_ns)
            if stop or (self.deadline is not None and time.monotonic() > self.deadline):
                return

    def _models_and_emit(self, first_out: float = 0.0, first_out_wall_ns: int = 0) -> None:
        """Everything the trackers put out since the last call: models, navigators, publish."""
        outbox = self.fleet.outbox
        items = list(outbox)
        outbox.clear()
        t0 = time.perf_counter()
        results = self.inference.run(items)
        t1 = time.perf_counter()
        drones = self.fleet.drones
        # (A drone is evicted only without an epoch under way: quadnet.runtime.edge.fleet; a result of one
        # that is gone all the same has nobody to go to.)
        estimates = [
            drones[r.epoch.drone_id].navigator.finish_epoch(r) for r in results if r.epoch.drone_id in drones
        ]
        t2 = time.perf_counter()
        self._emit(estimates)
        t3 = time.perf_counter()
        # The first closed epoch's: the one whose close ``first_out`` is.
        end_ns = next((e.window_end_ns for e in estimates if e.valid), 0)
        if end_ns and first_out:
            self.stages_ms.append(
                (
                    (first_out_wall_ns - end_ns) / 1e6,
                    (t0 - first_out) * 1e3,
                    (t1 - t0) * 1e3,
                    (t2 - t1) * 1e3,
                    (t3 - t2) * 1e3,
                )
            )

    def _commands(self) -> bool:
        """Run the commands queued before this wake-up; True on STOP."""
        commands = self.inbound.commands
        while commands:
            command = commands.popleft()
            if command == FLUSH:
                self._models_and_emit()
                for drone in self.fleet.drones.values():
                    drone.tracker.flush()
                self._models_and_emit()
                self.flushed.set()
            elif command == TICK:
                self._tick()
            elif command == STOP:
                return True
        return False

    def _tick(self) -> None:
        """A drone whose IMUs have all been silent for a second, or whose messages have all been dropped
        for a second, gets a status each second (the tracker cannot close epochs without samples, so
        nothing else would say so); idle drones are evicted."""
        now = time.monotonic()
        every_s = self.silent_status_s
        for drone in self.fleet.drones.values():
            used = drone.counters.imu_samples
            if used != drone.used_at_tick:
                drone.used_at_tick, drone.last_used_s = used, now
            if now - drone.last_status_s < every_s:
                continue
            silent_s, unused_s = now - drone.last_input_s, now - drone.last_used_s
            if silent_s >= every_s:
                self._status(drone, drone.tracker.next_epoch, f"no estimate: no input for {silent_s:.1f} s")
            elif unused_s >= every_s:
                dropped = sum(drone.counters.dropped().values())
                self._status(
                    drone,
                    drone.tracker.next_epoch,
                    f"no estimate: no usable sample for {unused_s:.1f} s (messages arrive, every one "
                    f"dropped: {dropped} so far, by reason in dropped)",
                )
        self.fleet.evict_idle(now)

    def _status(self, drone: Drone, epoch: int, why: str) -> None:
        now = time.monotonic()
        drone.last_status_s = now
        c = drone.counters
        msg = DroneStatus(
            drone_id=drone.tracker.settings.drone_id,
            published_ns=time.time_ns(),
            epoch=epoch,
            status=why,
            silent_s=now - drone.last_input_s,
            imu_samples=c.imu_samples,
            dropped=c.dropped(),
        )
        drone.status_publisher.put(msg.SerializeToString())
        if self.recorder is not None:
            self.recorder.status(msg)

    def _discard(self) -> None:
        """After the loop: empty the FIFO (counted) until the subscriber is closed, so that Zenoh's
        reader is never left blocked on a full FIFO (it would hold up the undeclaration)."""
        recv, wake = self.inbound.handler.recv, self.inbound.wake_key
        while True:
            try:
                sample = recv()
            except zenoh.ZError:  # closed
                return
            if str(sample.key_expr) != wake:
                self.unprocessed += 1

    def _emit(self, estimates: list[Estimate]) -> None:
        drones = self.fleet.drones
        for est in estimates:
            if not est.valid:
                drone = drones.get(est.drone_id)
                if drone is not None:
                    self._status(drone, est.epoch, est.status)
            elif est.drone_id in drones:
                now = time.time_ns()
                msg = to_message(est, now)
                drones[est.drone_id].publisher.put(msg.SerializeToString())
                if est.window_end_ns:
                    self.latency_ms.append((now - est.window_end_ns) / 1e6)
                if self.recorder is not None:
                    self.recorder.estimate(msg)
            if self.keep_estimates:
                self.estimates.append(est)
            if self.on_estimate is not None:
                self.on_estimate(est)
