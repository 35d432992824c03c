"""``runtime replay LOG.mcap``: a flight log published on Zenoh with its recorded timing.

Each ``imu/K`` message goes to ``quadnet/{drone}/imu/K`` and ``truth`` to ``quadnet/{drone}/truth``, with
``timestamp_ns`` stamped at publish (``time.time_ns()``) and congestion control BLOCK. The IMU samples go out
in ``ImuBatch`` messages (``quadnet.runtime.core.batches``: up to 50 ms of one IMU's samples on the replay's
schedule, a batch ended right after the samples that reach an epoch's last two grid times, and before a truth
fix the runtime places on arrival), or with ``single_samples`` one ``ImuSample`` per message. ``--speed X``
plays X times faster; ``--max`` as fast as the subscriber keeps up: it listens to the runtime's
``quadnet/*/position`` and holds back while more than ``max_backlog_messages`` published samples of a drone
are not yet covered by an estimate (the estimate's ``window_end_ns`` is the stamp this replay gave its last
sample), falling back to full speed when no estimate makes progress (nobody computes positions).

A fleet from one process: ``--drone`` repeated plays the flight once per drone, each on its own keys,
``--stagger-s`` apart; ``--start-at`` lines several replay processes up on the wall clock, and
``--duration-s`` loops the flight with its clocks continued (as one longer flight) for long runs.

What could not be delivered is counted: a message published while no subscriber matched its key (nobody
subscribed yet, or no router link: a router outage), from each publisher's matching status, and a message
Zenoh refused (its put raised). A put that a router's access control denies is dropped at the router
without a word to the publisher (Zenoh 1.x: its matching status still says matched), so that one the
replay cannot count.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import zenoh
from google.protobuf.message import DecodeError

from quadnet.contract.messages_pb2 import GroundTruth, ImuBatch, ImuSample, PositionEstimate
from quadnet.runtime.core.batches import BatchSettings
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.protocols import FixSchedule, GnssPlan, plan_for_log
from quadnet.runtime.core.timebase import truth_sensor_time_us, unwrap_us
from quadnet.runtime.core.topics import POSITION_TOPIC, TRUTH_TOPIC, imu_id_from_topic, key, schema_name
from quadnet.runtime.core.windows import DEFAULT_WINDOW, WindowSpec
from quadnet.runtime.edge.settings import ReplaySettings
from quadnet.runtime.edge.transport import proto_publisher
from quadnet.runtime.flightlog import iter_messages, read_flight_meta, topic_summary

# What a log's topics may carry (an IMU's channel either kind: the reader hands a batch on as its samples).
_SCHEMA_OF = {"imu": (schema_name(ImuSample), schema_name(ImuBatch)), "truth": (schema_name(GroundTruth),)}
# Messages due within this long are published together before the replay sleeps again.
_HORIZON_NS = 500_000


@dataclass(frozen=True)
class ReplayStats:
    published: int
    by_topic: dict[str, int]
    wall_s: float
    flow_waits: int  # --max: times the replay held back for the runtime to catch up
    by_drone: dict[str, int] = field(default_factory=dict)
    # Timed replays: how far the publishing fell behind the schedule at worst (CPU-starved publisher, or
    # Zenoh holding it back); a benchmark whose publishers lag did not offer the load it claims.
    max_late_s: float = 0.0
    unmatched: int = 0  # published while no subscriber matched the key (not delivered)
    refused: int = 0  # puts Zenoh refused (raised)

    @property
    def delivered(self) -> int:
        """Published to at least one matching subscriber (as far as the publisher can know)."""
        return self.published - self.unmatched - self.refused


class _Progress:
    """The runtime's progress per drone, as seen from its position estimates (a Zenoh callback: only
    stores)."""

    def __init__(self) -> None:
        self.covered_ns: dict[str, int] = {}
        self.changed_at = time.monotonic()
        self._msg = PositionEstimate()

    def callback(self, sample: zenoh.Sample) -> None:
        try:
            self._msg.ParseFromString(sample.payload.to_bytes())
        except DecodeError:  # a foreign payload on the key must not stop the replay
            return
        drone, end_ns = self._msg.drone_id, self._msg.window_end_ns
        if end_ns > self.covered_ns.get(drone, 0):
            self.covered_ns[drone] = end_ns
            self.changed_at = time.monotonic()


def replay_topics(log_path: str | Path) -> list[str]:
    """The log's input topics (imu/K, truth), each checked to carry the contract's message."""
    topics = []
    for topic, (schema, n) in topic_summary(log_path).items():
        want = _SCHEMA_OF.get("truth" if topic == TRUTH_TOPIC else "imu" if imu_id_from_topic(topic) else "")
        if want is None or not n:
            continue
        if schema not in want:
            raise QuadnetError(
                f"flight log {log_path}: topic {topic!r} carries {schema or 'no schema'}, "
                f"not {' or '.join(want)}"
            )
        topics.append(topic)
    if not any(imu_id_from_topic(t) for t in topics):
        raise QuadnetError(f"flight log {log_path} holds no imu/K messages to replay")
    return topics


@dataclass(frozen=True)
class _Script:
    """A log ready to publish many times: per message its topic, log time and payload without drone id,
    timestamp_ns and (IMU) sensor_time_us, which each publish appends. A protobuf parser takes the last
    value of a field it sees twice, so ``base + appended`` is the message with those fields set: one
    small serialization per publish instead of a whole message's."""

    topics: list[str]
    topic_index: list[int]
    log_time_ns: list[int]
    base: list[bytes]
    # Each message's time on the IMUs' sensor clock (a truth fix's with the flight's IMU-to-truth offset
    # applied); -1: none (a truth fix of an old recording: the runtime places it on arrival).
    sensor_time_us: list[int]
    group_end: list[int]  # for the first message of each run sharing a log time: where the run ends
    loop_ns: int  # a loop's length: the log's span plus one IMU sample period
    # An IMU message's columns as an ImuBatch of that one sample but its times (b"" for a fix): a batch is
    # their concatenation and one small message of the ids and times, since a protobuf parser appends
    # every occurrence of a repeated field (packed or not) to it.
    columns: list[bytes]
    # What samples sharing a batch must share: (imu_id, has euler, quat, mag); None for a fix.
    shape: list[tuple | None]
    sizes: list[int]  # a sample's size as an ImuSample (the batching rule's byte limit counts those)

    @classmethod
    def load(cls, log_path: str | Path, topics: list[str], gnss: GnssPlan | None = None) -> _Script:
        """``gnss``: the fixes to publish (``quadnet.runtime.core.protocols``; None: every fix of the log)."""
        index = {t: i for i, t in enumerate(topics)}
        schedule = FixSchedule(gnss or GnssPlan())
        topic_index, log_time_ns, base, sensor_time_us = [], [], [], []
        columns: list[bytes] = []
        shape: list[tuple | None] = []
        imu_times: list[int] = []
        meta = read_flight_meta(log_path)
        # An imported flight's log time is its sensor clock; a recording's is arrival.
        imported = "recorded_by" not in meta
        offset_s = float(meta.get("imu_to_truth_offset_s", 0.0))
        for message in iter_messages(log_path, topics):
            msg = message.message
            msg.timestamp_ns = 0
            schedule.start(message.log_time_ns)
            if message.topic == TRUTH_TOPIC:
                offset = schedule.fix(message.log_time_ns)
                if offset is None:
                    continue
                msg.north_m += offset[0]
                msg.east_m += offset[1]
                if "sensor_time_us" in msg.DESCRIPTOR.fields_by_name and msg.HasField("sensor_time_us"):
                    sensor_time_us.append(int(msg.sensor_time_us))
                    msg.ClearField("sensor_time_us")
                elif imported:
                    sensor_time_us.append(truth_sensor_time_us(message.log_time_ns, offset_s))
                else:
                    sensor_time_us.append(-1)
                columns.append(b"")
                shape.append(None)
            else:
                cols, has = _columns(msg)
                columns.append(cols)
                shape.append((int(msg.imu_id), *has))
                sensor_time_us.append(int(msg.sensor_time_us))
                msg.sensor_time_us = 0
                msg.drone_id = ""
                if len(imu_times) < 1000:
                    imu_times.append(message.log_time_ns)
            topic_index.append(index[message.topic])
            log_time_ns.append(message.log_time_ns)
            base.append(msg.SerializeToString())
        steps = sorted(b - a for a, b in itertools.pairwise(imu_times) if b > a)
        period_ns = steps[len(steps) // 2] if steps else 1_000_000
        loop_ns = (log_time_ns[-1] - log_time_ns[0] if log_time_ns else 0) + period_ns
        group_end = [0] * len(log_time_ns)
        end = len(log_time_ns)
        for j in range(len(log_time_ns) - 1, -1, -1):
            if j + 1 < len(log_time_ns) and log_time_ns[j + 1] != log_time_ns[j]:
                end = j + 1
            group_end[j] = end
        sizes = [len(b) + 24 for b in base]  # its ids and times besides the base
        return cls(
            topics, topic_index, log_time_ns, base, sensor_time_us, group_end, loop_ns, columns, shape, sizes
        )


def _grid_ends(script: _Script, loop: int, spec: WindowSpec) -> list[bool]:
    """Which IMU messages of loop ``loop`` end their batch by the grid rule (quadnet.runtime.core.batches):
    per IMU, the first sample at or past each epoch's second-to-last and last grid time, on the runtime's time
    base (from the replay's first sample, which goes out alone)."""
    imu = [j for j, sh in enumerate(script.shape) if sh is not None]
    ends = [False] * len(script.base)
    if not imu:
        return ends
    t_us = unwrap_us(np.array([script.sensor_time_us[j] for j in imu], np.int64))
    t_s = (t_us + loop * (script.loop_ns // 1000) - int(t_us[0])) / 1e6
    if loop == 0:
        ends[imu[0]] = True
    epochs = np.arange(int(max(t_s.max(), 0.0) // spec.window_s) + 2)
    starts = epochs * spec.window_s
    marks = np.sort(
        np.concatenate(
            [
                starts + (spec.window_samples - 2) / spec.sample_rate_hz,
                starts + (spec.window_samples - 1) / spec.sample_rate_hz,
            ]
        )
    )
    index = np.asarray(imu)
    for topic in set(script.topic_index[j] for j in imu):
        mine = np.flatnonzero(np.asarray([script.topic_index[j] == topic for j in imu]))
        times = t_s[mine]
        if times.size > 1 and np.any(np.diff(times) < 0):
            continue  # not in time order: the size and age limits alone
        first = np.searchsorted(times, marks, side="left")
        for j in index[mine[first[first < times.size]]].tolist():
            ends[j] = True
    return ends


def _columns(msg: ImuSample) -> tuple[bytes, tuple[bool, bool, bool]]:
    """One sample's ImuBatch columns (all but the ids and times), and which optional ones it has."""
    has = tuple(msg.HasField(name) for name in ("euler_deg", "quat", "mag"))
    batch = ImuBatch(
        packet_counter=[msg.packet_counter],
        acc=[msg.acc.x, msg.acc.y, msg.acc.z],
        gyr=[msg.gyr.x, msg.gyr.y, msg.gyr.z],
    )
    if has[0]:
        batch.euler_deg.extend([msg.euler_deg.x, msg.euler_deg.y, msg.euler_deg.z])
    if has[1]:
        batch.quat.extend([msg.quat.w, msg.quat.x, msg.quat.y, msg.quat.z])
    if has[2]:
        batch.mag.extend([msg.mag.x, msg.mag.y, msg.mag.z])
    return batch.SerializeToString(), has  # type: ignore[return-value]


def replay_log(
    session: zenoh.Session,
    log_path: str | Path,
    settings: ReplaySettings,
    stop: threading.Event | None = None,
    drones: Sequence[str] | None = None,
) -> ReplayStats:
    """Publish the log on ``session`` for each of ``drones`` (default: ``settings.drone_id``), each on
    its own keys, in log-time order across them; returns when done or when ``stop`` is set."""
    stop = stop or threading.Event()
    drones = list(drones or [settings.drone_id])
    for d in drones:
        replace(settings, drone_id=d)  # the same rules for every drone id
    topics = replay_topics(log_path)
    script = _Script.load(log_path, topics, plan_for_log(read_flight_meta(log_path), settings.gnss))
    truth = topics.index(TRUTH_TOPIC) if TRUTH_TOPIC in topics else -1
    imu_type = ImuSample if settings.single_samples else ImuBatch
    publishers = [
        [
            proto_publisher(
                session,
                session.declare_keyexpr(key(d, t)),
                GroundTruth if t == TRUTH_TOPIC else imu_type,
            )
            for t in topics
        ]
        for d in drones
    ]
    matched = [[True] * len(topics) for _ in drones]
    listeners = [
        _watch_matching(p, matched[k], i)
        for k, per_drone in enumerate(publishers)
        for i, p in enumerate(per_drone)
    ]
    _wait_for_subscribers(publishers, truth, settings, stop)
    progress = _Progress()
    feedback = None
    if settings.max_speed:
        feedback = session.declare_subscriber(key("*", POSITION_TOPIC), progress.callback)
    counts = [[0] * len(topics) for _ in drones]
    lost = [0, 0]  # unmatched, refused
    t0_wall = time.monotonic()
    try:
        flow_waits, max_late_ns = _play(
            script, publishers, drones, counts, truth, settings, progress, stop, matched, lost
        )
    finally:
        if feedback is not None:
            feedback.undeclare()
        for listener in listeners:
            listener.undeclare()
        for per_drone in publishers:
            for p in per_drone:
                p.undeclare()
    by_topic = {t: sum(c[i] for c in counts) for i, t in enumerate(topics)}
    return ReplayStats(
        sum(by_topic.values()),
        by_topic,
        time.monotonic() - t0_wall,
        flow_waits,
        {d: sum(c) for d, c in zip(drones, counts, strict=True)},
        max_late_ns / 1e9,
        lost[0],
        lost[1],
    )


def _watch_matching(publisher: zenoh.Publisher, flags: list[bool], i: int) -> zenoh.MatchingListener:
    """``flags[i]`` follows whether ``publisher`` has a matching subscriber (a Zenoh callback: stores)."""

    def changed(status: zenoh.MatchingStatus) -> None:
        flags[i] = status.matching

    listener = publisher.declare_matching_listener(changed)
    flags[i] = publisher.matching_status.matching
    return listener


def _wait_for_subscribers(
    publishers: list[list[zenoh.Publisher]], truth: int, settings: ReplaySettings, stop: threading.Event
) -> None:
    """Until every drone's IMU keys have a subscriber (or ``wait_subscriber_s``)."""
    firsts = [next(p for i, p in enumerate(per_drone) if i != truth) for per_drone in publishers]
    deadline = time.monotonic() + settings.wait_subscriber_s
    while time.monotonic() < deadline:
        firsts = [p for p in firsts if not p.matching_status.matching]
        if not firsts or stop.wait(0.005):
            break


def _play(
    script: _Script,
    publishers: list[list[zenoh.Publisher]],
    drones: list[str],
    counts: list[list[int]],
    truth: int,
    settings: ReplaySettings,
    progress: _Progress,
    stop: threading.Event,
    matched: list[list[bool]],
    lost: list[int],
) -> tuple[int, int]:
    """The publishing loop. Drone k plays the log from ``start + k * stagger_s``, one group of messages
    sharing a log time (the IMUs' samples of one tick) at a time; everything due within ``_HORIZON_NS``
    goes out together (each message stamped at its own publish), then the loop sleeps."""
    n = len(script.base)
    if n == 0:
        return 0, 0
    speed = 1.0 if settings.max_speed else settings.speed
    t0_log = script.log_time_ns[0]
    # Offsets from the log start, in log ns, of each message of each loop: loop L adds L * loop_ns.
    offsets = [t - t0_log for t in script.log_time_ns]
    group_end = script.group_end
    limit_ns = None if settings.duration_s is None else int(settings.duration_s * 1e9)
    suffix = [ImuSample(drone_id=d).SerializeToString() for d in drones]
    imu_stamp, truth_stamp = ImuSample(), GroundTruth()
    # A start time already past (this process came up late) starts now: the schedule stays its own.
    start_ns = max(int((settings.start_at_unix_s or 0) * 1e9), time.time_ns())
    stagger_ns = int(settings.stagger_s * 1e9)
    # (due wall ns, drone, first message of the group, loop); drones advance in log-time order.
    heap = [(start_ns + int(k * stagger_ns), k, 0, 0) for k in range(len(drones))]
    heapq.heapify(heap)
    pending: list[collections.deque[int]] = [collections.deque() for _ in drones]
    flow_control = settings.max_speed
    timed = not settings.max_speed
    give_up_ns = None if settings.give_up_late_s is None else int(settings.give_up_late_s * 1e9)
    flow_waits = 0
    max_late_ns = 0
    loop_ns, loop_us = script.loop_ns, script.loop_ns // 1000
    base, topic_index, sensor_us = script.base, script.topic_index, script.sensor_time_us
    time_ns, wrap = time.time_ns, 1 << 32
    batches = None
    if not settings.single_samples:
        batch_settings = BatchSettings(max_age_s=settings.batch_max_age_s)
        batches = [
            _Batches(
                script,
                k,
                drones[k],
                publishers[k],
                counts[k],
                matched[k],
                lost,
                truth,
                pending[k] if flow_control else None,
                batch_settings,
            )
            for k in range(len(drones))
        ]
    grid_ends: dict[int, list[bool]] = {}

    def ends_of(loop: int) -> list[bool]:
        got = grid_ends.get(loop)
        if got is None:
            if len(grid_ends) >= 4:  # staggered drones play a loop or two apart at most
                del grid_ends[min(grid_ends)]
            got = grid_ends[loop] = _grid_ends(script, loop, DEFAULT_WINDOW)
        return got

    while heap and not stop.is_set():
        due, k, i, loop = heap[0]
        if timed:
            ahead = due - time_ns()
            if ahead > _HORIZON_NS:
                stop.wait(min(ahead - _HORIZON_NS // 2, 50_000_000) / 1e9)
                continue
            if -ahead > max_late_ns:
                max_late_ns = -ahead
                if give_up_ns is not None and max_late_ns > give_up_ns:
                    break
        elif flow_control and len(pending[k]) > settings.max_backlog_messages:
            flow_control, waited = _hold_back(pending[k], drones[k], progress, settings, stop)
            flow_waits += waited
            continue
        pubs, count, drone_suffix, shift_us = publishers[k], counts[k], suffix[k], loop * loop_us
        live = matched[k]
        end = group_end[i]
        if batches is not None:
            now = offsets[i] + loop * loop_ns
            batch = batches[k]
            batch.play(i, end, now, shift_us, ends_of(loop))
            i = end
            if i == n:
                i, loop = 0, loop + 1
            offset = offsets[i] + loop * loop_ns
            batch.expire(offset)  # due before the drone's next tick
            if (limit_ns is None and loop > 0) or (limit_ns is not None and offset >= limit_ns):
                batches[k].flush_all()
                heapq.heappop(heap)
            else:
                heapq.heapreplace(heap, (start_ns + k * stagger_ns + int(offset / speed), k, i, loop))
            continue
        for j in range(i, end):
            stamp = time_ns()
            topic = topic_index[j]
            if topic == truth:
                if loop:  # a loop's fixes would be the first flight's positions again
                    continue
                truth_stamp.timestamp_ns = stamp
                if sensor_us[j] >= 0:
                    truth_stamp.sensor_time_us = (sensor_us[j] + shift_us) % wrap
                payload = base[j] + truth_stamp.SerializeToString()
            else:
                imu_stamp.timestamp_ns = stamp
                imu_stamp.sensor_time_us = (sensor_us[j] + shift_us) % wrap
                payload = base[j] + drone_suffix + imu_stamp.SerializeToString()
                if flow_control:
                    pending[k].append(stamp)
            try:
                pubs[topic].put(payload)
            except zenoh.ZError:
                lost[1] += 1
            else:
                if not live[topic]:
                    lost[0] += 1
            count[topic] += 1
        i = end
        if i == n:
            i, loop = 0, loop + 1
        offset = offsets[i] + loop * loop_ns
        if (limit_ns is None and loop > 0) or (limit_ns is not None and offset >= limit_ns):
            heapq.heappop(heap)
        else:
            heapq.heapreplace(heap, (start_ns + k * stagger_ns + int(offset / speed), k, i, loop))
    return flow_waits, max_late_ns


class _Batches:
    """One drone's IMU samples in batches (``quadnet.runtime.core.batches``' rule, on the replay's schedule):
    each topic's pending samples, published as one ImuBatch when the rule ends it; the fixes in between."""

    def __init__(
        self,
        script: _Script,
        k: int,
        drone: str,
        publishers: list[zenoh.Publisher],
        count: list[int],
        live: list[bool],
        lost: list[int],
        truth: int,
        flow: collections.deque[int] | None,
        settings: BatchSettings,
    ) -> None:
        self.script, self.drone, self.publishers = script, drone, publishers
        self.count, self.live, self.lost, self.truth, self.flow = count, live, lost, truth, flow
        topics = len(script.topics)
        self.items: list[list[int]] = [[] for _ in range(topics)]  # pending messages per topic
        self.times: list[list[int]] = [[] for _ in range(topics)]  # their sensor times (wrapped)
        self.since = [0] * topics  # the pending batch's first sample's schedule time (log ns)
        self.bytes = [0] * topics
        self.max_samples, self.max_bytes = settings.max_samples, settings.max_bytes - 128
        self.max_age_ns = round(settings.max_age_s * 1e9)
        self._truth_stamp = GroundTruth()
        # When the oldest pending batch is due (schedule ns; _NEVER: nothing pending): called every tick of
        # every drone, expire must cost one comparison when nothing is due.
        self.due_ns = _NEVER
        self._topic_index, self._sensor_us = script.topic_index, script.sensor_time_us
        self._shape = script.shape
        self._sizes = script.sizes

    def expire(self, now_ns: int) -> None:
        """Publish the batches that are ``max_age_s`` old at ``now_ns`` on the schedule."""
        if now_ns < self.due_ns:
            return
        items, since, limit = self.items, self.since, now_ns - self.max_age_ns
        for t in sorted((t for t, p in enumerate(items) if p and since[t] <= limit), key=since.__getitem__):
            self.flush(t)

    def play(self, i: int, end: int, now_ns: int, shift_us: int, ends: list[bool]) -> None:
        """The messages [i, end) of one log time, ``now_ns`` on the schedule."""
        items, times, since, sizes = self.items, self.times, self.since, self.bytes
        if now_ns >= self.due_ns:
            self.expire(now_ns)
        topic_index, sensor_us, shape, size_of = self._topic_index, self._sensor_us, self._shape, self._sizes
        truth, max_samples, max_bytes = self.truth, self.max_samples, self.max_bytes
        for j in range(i, end):
            t = topic_index[j]
            if t == truth:
                if sensor_us[j] < 0:  # placed on arrival: after every sample before it, as one by one
                    self.flush_all()
                self._put_truth(j, shift_us)
                continue
            pending = items[t]
            if pending and shape[pending[0]] != shape[j]:
                self.flush(t)
            if not pending:
                since[t] = now_ns
                due = now_ns + self.max_age_ns
                if due < self.due_ns:
                    self.due_ns = due
            pending.append(j)
            times[t].append((sensor_us[j] + shift_us) % _WRAP)
            sizes[t] += size_of[j]
            if ends[j] or len(pending) >= max_samples or sizes[t] >= max_bytes:
                self.flush(t)

    def flush(self, t: int) -> None:
        pending = self.items[t]
        if not pending:
            return
        script = self.script
        stamp = time.time_ns()
        head = ImuBatch(
            drone_id=self.drone,
            imu_id=script.shape[pending[0]][0],  # type: ignore[index]
            timestamp_ns=[stamp] * len(pending),
            sensor_time_us=self.times[t],
        )
        columns = script.columns
        payload = b"".join([columns[j] for j in pending]) + head.SerializeToString()
        self._put(t, payload)
        if self.flow is not None:
            self.flow.append(stamp)
        pending.clear()
        self.times[t] = []
        self.bytes[t] = 0
        # The next due: the oldest of what is still pending (a drone has a few topics).
        items, since = self.items, self.since
        oldest = min((since[u] for u, p in enumerate(items) if p), default=None)
        self.due_ns = _NEVER if oldest is None else oldest + self.max_age_ns

    def flush_all(self) -> None:
        for t in sorted((t for t, p in enumerate(self.items) if p), key=lambda t: self.since[t]):
            self.flush(t)

    def _put_truth(self, j: int, shift_us: int) -> None:
        stamp = self._truth_stamp
        stamp.timestamp_ns = time.time_ns()
        us = self.script.sensor_time_us[j]
        if us >= 0:
            stamp.sensor_time_us = (us + shift_us) % _WRAP
        else:
            stamp.ClearField("sensor_time_us")
        self._put(self.truth, self.script.base[j] + stamp.SerializeToString())

    def _put(self, t: int, payload: bytes) -> None:
        try:
            self.publishers[t].put(payload)
        except zenoh.ZError:
            self.lost[1] += 1
        else:
            if not self.live[t]:
                self.lost[0] += 1
        self.count[t] += 1


_WRAP = 1 << 32
_NEVER = 1 << 62


def _hold_back(
    pending: collections.deque[int],
    drone: str,
    progress: _Progress,
    settings: ReplaySettings,
    stop: threading.Event,
) -> tuple[bool, int]:
    """Wait until the drone's backlog is under the limit. Returns (keep flow control on, 1 if it
    waited)."""
    waited = 0
    while True:
        covered = progress.covered_ns.get(drone, 0)
        while pending and pending[0] <= covered:
            pending.popleft()
        if len(pending) <= settings.max_backlog_messages:
            return True, waited
        if time.monotonic() - progress.changed_at > settings.backlog_stall_s or stop.is_set():
            pending.clear()
            return False, waited
        waited = 1
        time.sleep(0.0005)
