"""The bridge's lifecycle over its sensors, on one asyncio loop:

    connect each sensor (one at a time), set rate and filter, read its sync state -> synchronise them
    (``--sync``: XD0506P 5.3.5) -> start each measurement (``--heading-reset`` after) -> stream: each
    notification decoded, put on the common time base (``quadnet.runtime.bridge.timebase``) and published at
    once -> per sensor, a supervisor that reconnects it in the background when its link is lost or it
    has been silent for ``silence_s`` (the others go on) -> a status message every ``status_period_s`` ->
    on stop (SIGINT/SIGTERM): every measurement stopped, every sensor disconnected, a last status.

A sensor that cannot be had at the start is retried in the background and joins when it comes (unsynced);
one that reports a power off is retried at the longest backoff; one whose link cannot carry acc and gyr
(its MTU) is left out, FAILED. Every fault is a log line and shows in the status.
"""

from __future__ import annotations

import asyncio
import collections
import re
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from quadnet.contract.messages_pb2 import BridgeSensorStatus, BridgeStatus, ImuSample
from quadnet.runtime.bridge import protocol as P
from quadnet.runtime.bridge.output import BRIDGE_STATUS_TOPIC, BridgeRecorder, Publishers, flight_metadata
from quadnet.runtime.bridge.sensor import LINK_ERRORS, BleBackend, DotSession
from quadnet.runtime.bridge.settings import BridgeSettings
from quadnet.runtime.bridge.timebase import Stamped, TimeBase
from quadnet.runtime.core.batches import BatchPolicy, BatchSettings, batch_of
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.ratelimit import RateLimit
from quadnet.runtime.core.topics import imu_topic

State = BridgeSensorStatus.State
_LATENCY_SLOTS = 1 << 16  # the last this many arrival-to-publish latencies are kept (bench, diagnostics)
_LINK_DOWN = "the link went down during the exchange"
_EVENTS_KEPT = 4096
_DIGITS = re.compile(r"\d+(\.\d+)?")


def _not_ours() -> bool:
    """A CancelledError that is not this task's own cancellation: bleak cancels a pending GATT call (e.g.
    start_notify) when its link goes away; that is a link error, not the bridge stopping."""
    task = asyncio.current_task()
    return task is not None and task.cancelling() == 0


@dataclass
class SensorStats:
    state: int = State.STATE_CONNECTING
    detail: str = ""
    samples: int = 0
    gaps: int = 0
    reconnects: int = 0
    streamed: bool = False  # has streamed on some link (a later connect is a reconnect)
    streaming_since_us: int = 0
    window_samples: int = 0  # since the last status
    rate_hz: float = 0.0


class Bridge:
    def __init__(
        self,
        settings: BridgeSettings,
        backend: BleBackend,
        publishers: Publishers,
        recorder: BridgeRecorder | None = None,
        log: Callable[[str], None] = print,
    ) -> None:
        if not settings.sensors:
            raise QuadnetError(
                "runtime bridge needs at least one --sensor K=MAC (four for the shipped models)"
            )
        self.settings = settings
        self.backend = backend
        self.clock = backend.clock
        self.publishers = publishers
        self.recorder = recorder
        self.log = log
        self.stop = asyncio.Event()
        # (imu id, what happened, a warning?): the latest, for the recording's notes and the tests
        self.events: collections.deque[tuple[int, str, bool]] = collections.deque(maxlen=_EVENTS_KEPT)
        # A sensor failing in a loop says so a few times, then every few seconds (with a count).
        self._said = RateLimit(per_s=0.2, burst=3)
        lock = asyncio.Lock()
        self.sessions = {
            spec.imu_id: DotSession(spec, settings, backend, lock, self._on_sample, self._on_event)
            for spec in sorted(settings.sensors, key=lambda s: s.imu_id)
        }
        self.stats = {k: SensorStats() for k in self.sessions}
        self.timebase = TimeBase(self._publish, settings.timebase)
        self._late: dict[int, asyncio.Task] = {}  # bring-ups still going when the others started
        self._messages = {k: ImuSample(drone_id=settings.drone_id, imu_id=k) for k in self.sessions}
        self._direct_perf_ns = -1  # the notification being handled: its sample is published at once
        # Batched output (quadnet.runtime.core.batches' rule on the arrival clock, perf_counter ns): each
        # IMU's samples not yet published, and the arrival of the oldest one.
        self._batches = (
            None
            if settings.single_samples
            else BatchPolicy(BatchSettings(max_age_s=settings.batch_max_age_s))
        )
        self._pending: dict[int, list[ImuSample]] = {k: [] for k in self.sessions}
        self._pending_perf_ns: dict[int, list[int]] = {k: [] for k in self.sessions}
        self.latency_ns = np.zeros(_LATENCY_SLOTS, np.int64)
        self.latency_count = 0
        self._status_at_us = 0
        self.state = "starting"

    # --------------------------------------------------------------------------------------- lifecycle

    async def run(self) -> None:
        """Until ``stop`` (or the backend's ``finished``) is set; always ends with every sensor stopped."""
        tasks: list[asyncio.Task] = []
        try:
            tasks.append(asyncio.create_task(self._status_loop(), name="bridge-status"))
            if self._batches is not None:
                tasks.append(asyncio.create_task(self._batch_loop(), name="bridge-batches"))
            await self._start()
            self.state = "streaming"
            tasks += [
                asyncio.create_task(self._supervise(s), name=f"imu{k}") for k, s in self.sessions.items()
            ]
            waits = [asyncio.create_task(self.stop.wait())]
            if self.backend.finished is not None:
                waits.append(asyncio.create_task(self.backend.finished.wait()))
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
            for w in waits:
                w.cancel()
        finally:
            self.stop.set()
            for t in [*tasks, *self._late.values()]:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await self._shutdown()

    async def _start(self) -> None:
        # Side by side (each connect attempt takes the one-at-a-time lock): one sensor that does not come
        # up must not hold the others back. Those up when the rest have settled (no bring-up finished for
        # ``startup_settle_s``) are synchronised and started; a later one joins when it comes (unsynced).
        tasks = {k: asyncio.create_task(self._bring_up(s), name=f"up{k}") for k, s in self.sessions.items()}
        await self._settle(list(tasks.values()))
        self._late = {k: t for k, t in tasks.items() if not t.done()}
        up = [s for k, s in self.sessions.items() if s.connected and k not in self._late]
        sync = self.settings.sync
        if len(up) > 1 and (sync == "on" or (sync == "auto" and not all(s.synced for s in up))):
            await self._synchronise(up)
        for k, session in self.sessions.items():
            if session.connected and k not in self._late and not self.stop.is_set():
                await self._start_streaming(session)
        if self.settings.heading_reset:
            await self.clock.sleep(0.5)  # the filter's orientation first; then every yaw to 0 (3.6)
            for session in self.sessions.values():
                if session.connected and session.mode.has_orientation:
                    ok = await self._guarded(session, session.reset_heading())
                    self._on_event(session, "heading reset" if ok else "heading reset refused", not ok)

    async def _settle(self, pending: list[asyncio.Task]) -> None:
        """Until every bring-up is done, or one is up and none finished for ``startup_settle_s``."""
        waiting = set(pending)
        any_up = False
        while waiting and not self.stop.is_set():
            settle = self.settings.startup_settle_s
            timer = asyncio.ensure_future(self.clock.sleep(settle)) if any_up else None
            stopper = asyncio.ensure_future(self.stop.wait())
            extra = {stopper} | ({timer} if timer is not None else set())
            done, _ = await asyncio.wait(waiting | extra, return_when=asyncio.FIRST_COMPLETED)
            for t in extra:
                t.cancel()
            finished = done & waiting
            waiting -= finished
            any_up = any_up or any(t.result() for t in finished)
            if not finished:  # the timer: the rest are slow, they join later
                return

    async def _bring_up(self, session: DotSession) -> bool:
        stats = self.stats[session.imu_id]
        stats.state = State.STATE_CONNECTING
        try:
            was_synced = session.synced
            await session.connect()
            await session.configure()
            await session.sync_status()
        except LINK_ERRORS as exc:
            self._on_event(session, f"connect failed: {exc}", True)
            await session.disconnect()
            return False
        except asyncio.CancelledError:
            if not _not_ours():
                raise
            self._on_event(session, f"connect failed: {_LINK_DOWN}", True)
            await session.disconnect()
            return False
        if stats.streamed and session.synced != was_synced:
            self.timebase.reset(session.imu_id)  # a reboot lost its sync, or another sync happened
        self.timebase.set_rate(session.imu_id, session.rate_hz)
        info = session.info
        self._on_event(
            session,
            f"connected: {info.mac if info else '?'} firmware {info.firmware if info else '?'}, "
            f"{session.rate_hz} Hz, MTU {session.mtu}, {'synced' if session.synced else 'not synced'}",
            False,
        )
        return True

    async def _start_streaming(self, session: DotSession) -> bool:
        stats = self.stats[session.imu_id]
        try:
            await session.start()
        except LINK_ERRORS as exc:
            stats.detail = f"start failed: {exc}"
            return False
        except asyncio.CancelledError:
            if not _not_ours():
                raise
            self._on_event(session, f"start failed: {_LINK_DOWN}", True)
            return False
        if stats.streamed:
            stats.reconnects += 1
        stats.streamed = True
        stats.state = State.STATE_STREAMING
        stats.streaming_since_us = self.clock.now_us()
        return True

    async def _supervise(self, session: DotSession) -> None:
        """Keep one sensor streaming, whatever its link does: a supervision never ends before the bridge
        stops (an error it did not expect is said, and the sensor reconnected after a pause)."""
        late = self._late.pop(session.imu_id, None)
        if late is not None and await late and not self.stop.is_set():
            await self._start_streaming(session)  # up after the others started: joins unsynced
        while not self.stop.is_set():
            try:
                await self._keep_streaming(session)
                return
            except Exception as exc:  # never the end of a sensor: said, then reconnected
                self._on_event(session, f"supervision error {type(exc).__name__}: {exc}: reconnecting", True)
            except asyncio.CancelledError:
                if not _not_ours():
                    raise
                self._on_event(session, f"{_LINK_DOWN}: reconnecting", True)
            await session.disconnect()
            if await self._sleep(self.settings.reconnect_backoff_s[1]):
                return

    async def _keep_streaming(self, session: DotSession) -> None:
        """Watch one sensor, and reconnect it in the background when it drops."""
        stats = self.stats[session.imu_id]
        first, last = self.settings.reconnect_backoff_s
        backoff = first
        while not self.stop.is_set():
            if session.connected and stats.state == State.STATE_STREAMING:
                why = await self._watch(session)
                if why is None:
                    return
                self._on_event(session, f"{why}: reconnecting", True)
            if session.too_small is not None:
                stats.state, stats.detail = State.STATE_FAILED, session.too_small
                self._on_event(session, f"left out: {session.too_small}", True)
                await self._guarded(session, session.stop())
                await session.disconnect()
                return
            stats.state = State.STATE_POWERED_OFF if session.powered_off else State.STATE_RECONNECTING
            await session.disconnect()
            if await self._sleep(last if session.powered_off else backoff):
                return
            if await self._bring_up(session) and await self._start_streaming(session):
                backoff = first
            else:
                await session.disconnect()
                backoff = min(2 * backoff, last)

    async def _watch(self, session: DotSession) -> str | None:
        """Why the sensor stopped streaming (None: the bridge is stopping)."""
        stats = self.stats[session.imu_id]
        silence_us = int(self.settings.silence_s * 1e6)
        while not self.stop.is_set():
            if session.disconnected.is_set() or not session.connected:
                return "power off" if session.powered_off else "link lost"
            if session.trouble.is_set():
                return session.too_small or "payload changed"
            quiet = self.clock.now_us() - max(session.last_notification_us, stats.streaming_since_us)
            if quiet > silence_us:
                return f"no notification for {quiet / 1e6:.1f} s"
            await self._sleep(min(0.1, self.settings.silence_s / 4))
        return None

    async def _synchronise(self, sensors: list[DotSession]) -> None:
        """XD0506P 5.3.5: stop any earlier sync, StartSync(root) on every sensor (root included), disconnect
        all, reconnect after ``sync_wait_s`` (the sync takes about 12 s), read each acknowledge."""
        root = sensors[0]
        root_mac = root.info.mac if root.info else root.address
        self.log(f"bridge: synchronising {len(sensors)} sensors, root imu{root.imu_id} {root_mac}")
        started = []
        for s in sensors:
            self.stats[s.imu_id].detail = "synchronising"
            try:
                if s.synced and not await s.stop_sync():
                    self._on_event(s, "stop sync failed", True)
                await s.start_sync(root_mac)
                started.append(s)
            except LINK_ERRORS as exc:
                self._on_event(s, f"start sync failed: {exc}", True)
            except asyncio.CancelledError:
                if not _not_ours():
                    raise
                self._on_event(s, f"start sync failed: {_LINK_DOWN}", True)
        for s in sensors:
            await s.disconnect()
        if await self._sleep(self.settings.sync_wait_s):
            return
        deadline = self.clock.now_us() + int((self.settings.sync_give_up_s - self.settings.sync_wait_s) * 1e6)
        for s in sensors:
            ack = None
            while not self.stop.is_set():
                try:
                    await s.connect()
                    ack = await s.read_sync_ack() if s in started else None
                    await s.configure()
                    await s.sync_status()
                    break
                except (*LINK_ERRORS, asyncio.CancelledError) as exc:
                    if isinstance(exc, asyncio.CancelledError) and not _not_ours():
                        raise
                    await s.disconnect()
                    if self.clock.now_us() > deadline:
                        self._on_event(s, f"not back after the sync: {exc}", True)
                        break
                    await self._sleep(1.0)
            else:
                return
            if s.connected and ack is not None:
                ok = ack.kind == "ack" and ack.ok and s.synced
                self._on_event(
                    s, "synced" if ok else f"sync failed: {ack.describe()} (goes on unsynced)", not ok
                )

    async def _shutdown(self) -> None:
        self.state = "stopped"
        for session in self.sessions.values():
            if session.connected:
                await self._guarded(session, session.stop())
            await session.disconnect()
            stats = self.stats[session.imu_id]
            if stats.state != State.STATE_FAILED:
                stats.state = State.STATE_STOPPED
        self._flush_all()  # what came in until the last sensor stopped
        self._publish_status()

    async def _guarded(self, session: DotSession, op: object) -> object:
        try:
            return await op  # type: ignore[misc]
        except LINK_ERRORS as exc:
            self._on_event(session, f"{exc}", True)
            return None
        except asyncio.CancelledError:
            if not _not_ours():
                raise
            self._on_event(session, _LINK_DOWN, True)
            return None

    async def _sleep(self, seconds: float) -> bool:
        """Sleep on the bridge's clock, cut short by ``stop``; True if the bridge is stopping."""
        if self.stop.is_set():
            return True
        sleeper = asyncio.ensure_future(self.clock.sleep(seconds))
        stopper = asyncio.ensure_future(self.stop.wait())
        try:
            await asyncio.wait((sleeper, stopper), return_when=asyncio.FIRST_COMPLETED)
        finally:
            sleeper.cancel()
            stopper.cancel()
        return self.stop.is_set()

    # ------------------------------------------------------------------------------------ hot path

    def _on_sample(
        self,
        session: DotSession,
        t_us: int,
        arrival_us: int,
        wall_ns: int,
        perf_ns: int,
        quat: P.Quat | None,
        acc: P.Vec3,
        gyr: P.Vec3,
    ) -> None:
        self._direct_perf_ns = perf_ns
        self.timebase.add(
            session.imu_id, t_us, arrival_us, session.synced, (wall_ns, perf_ns, quat, acc, gyr)
        )

    def _publish(self, st: Stamped) -> None:
        wall_ns, perf_ns, quat, acc, gyr = st.item  # type: ignore[misc]
        k = st.imu_id
        msg = self._messages[k]
        msg.timestamp_ns = wall_ns
        msg.sensor_time_us = st.sensor_time_us
        msg.packet_counter = st.packet_counter
        a, g = msg.acc, msg.gyr
        a.x, a.y, a.z = acc
        g.x, g.y, g.z = gyr
        if quat is not None:
            q, e = msg.quat, msg.euler_deg
            q.w, q.x, q.y, q.z = quat
            e.x, e.y, e.z = P.quat_to_euler_deg(*quat)
        elif msg.HasField("quat"):
            msg.ClearField("quat")
            msg.ClearField("euler_deg")
        batches = self._batches
        if batches is None:
            self.publishers.imu[k].put(msg.SerializeToString())
            if perf_ns == self._direct_perf_ns:
                self._latency(perf_ns)
        else:
            pending = self._pending[k]
            copy = ImuSample()
            copy.CopyFrom(msg)
            pending.append(copy)
            self._pending_perf_ns[k].append(perf_ns)
            now_ns = time.perf_counter_ns()
            if batches.add(k, st.sensor_time_us, now_ns, copy.ByteSize()):
                self._flush(k)
            for other in batches.expired(now_ns):
                self._flush(int(other))
        if self.recorder is not None:
            self.recorder.write(imu_topic(k), wall_ns, msg)
        stats = self.stats[k]
        stats.samples += 1
        stats.gaps += st.gap
        stats.window_samples += 1

    def _latency(self, perf_ns: int) -> None:
        self.latency_ns[self.latency_count % _LATENCY_SLOTS] = time.perf_counter_ns() - perf_ns
        self.latency_count += 1

    def _flush(self, k: int) -> None:
        """IMU k's pending samples as one ImuBatch; each sample's latency (arrival -> put) is counted."""
        pending = self._pending[k]
        if self._batches is not None:
            self._batches.ended(k)
        if not pending:
            return
        self.publishers.imu[k].put(batch_of(pending).SerializeToString())
        arrivals = self._pending_perf_ns[k]
        for perf_ns in arrivals:
            self._latency(perf_ns)
        pending.clear()
        arrivals.clear()

    def _flush_all(self) -> None:
        for k in sorted(self._pending, key=lambda k: self._pending_perf_ns[k][:1]):
            self._flush(k)

    async def _batch_loop(self) -> None:
        """A quiet sensor's last samples go out ``batch_max_age_s`` after their first one arrived."""
        batches = self._batches
        assert batches is not None
        period_s = min(0.01, self.settings.batch_max_age_s / 4)
        while not self.stop.is_set():
            await asyncio.sleep(period_s)  # the arrival clock is the real one, whatever the BLE clock
            for k in batches.expired(time.perf_counter_ns()):
                self._flush(int(k))

    # -------------------------------------------------------------------------------- status, events

    def _on_event(self, session: DotSession, text: str, warning: bool) -> None:
        """An event in the status (``detail``) and the log; the same kind of event over and over (digits
        aside) is logged rate-limited, saying how many were left out."""
        self.stats[session.imu_id].detail = text
        key = (session.imu_id, warning, _DIGITS.sub("#", text))
        if not self._said.allow(key):
            return
        self.events.append((session.imu_id, text, warning))
        line = f"bridge: imu{session.imu_id}: {'warning: ' if warning else ''}{text}"
        n = self._said.take_suppressed(key)
        self.log(f"{line} ({n} more like it not shown)" if n else line)

    async def _status_loop(self) -> None:
        self._status_at_us = self.clock.now_us()
        while not self.stop.is_set():
            if await self._sleep(self.settings.status_period_s):
                return
            self._publish_status()

    def status_message(self) -> BridgeStatus:
        now = self.clock.now_us()
        elapsed_s = max(1e-6, (now - self._status_at_us) / 1e6)
        self._status_at_us = now
        msg = BridgeStatus(drone_id=self.settings.drone_id, timestamp_ns=time.time_ns(), state=self.state)
        for k, s in self.sessions.items():
            st = self.stats[k]
            st.rate_hz, st.window_samples = st.window_samples / elapsed_s, 0
            entry = msg.sensors.add(
                imu_id=k,
                address=s.address,
                state=st.state,  # type: ignore[arg-type]
                connected=s.connected,
                rate_hz=round(st.rate_hz, 2),
                samples=st.samples,
                gaps=st.gaps,
                charging=bool(s.battery and s.battery[1]),
                low_battery=s.low_battery,
                payload=s.mode.name,
                mtu=s.mtu,
                synced=s.synced,
                reconnects=st.reconnects,
                clock_breaks=self.timebase.breaks.get(k, 0),
                duplicates=self.timebase.duplicates.get(k, 0),
                truncated=s.truncated,
                firmware=s.info.firmware if s.info else "",
                detail=st.detail,
            )
            if s.battery is not None:
                entry.battery_percent = s.battery[0]
        return msg

    def _publish_status(self) -> None:
        msg = self.status_message()
        self.publishers.status.put(msg.SerializeToString())
        if self.recorder is not None:
            self.recorder.write(BRIDGE_STATUS_TOPIC, msg.timestamp_ns, msg)

    def recording_metadata(self) -> dict:
        sensors = []
        for k, s in self.sessions.items():
            info, st = s.info, self.stats[k]
            sensors.append(
                {
                    "imu_id": k,
                    "address": s.address,
                    "mac": info.mac if info else None,
                    "firmware": info.firmware if info else None,
                    "product_code": info.product_code if info else None,
                    "serial": info.serial if info else None,
                    "payload": s.mode.name,
                    "rate_hz": s.rate_hz,
                    "synced": s.synced,
                    "samples": st.samples,
                    "gaps": st.gaps,
                    "reconnects": st.reconnects,
                    "clock_breaks": self.timebase.breaks.get(k, 0),
                }
            )
        notes = [f"imu{k}: {text}" for k, text, warning in self.events if warning]
        session = self.recorder.session if self.recorder else time.strftime("%Y%m%d_%H%M%S")
        return flight_metadata(self.settings.drone_id, self.settings.trajectory, session, sensors, notes)
