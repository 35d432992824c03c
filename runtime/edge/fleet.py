"""The drones one runtime serves: key expression -> route, and one pipeline per drone, made on its first
sample.

``--drone ID`` serves one drone (``quadnet/ID/**``); ``--drone '*'`` serves every drone on the network
(``quadnet/*/**``), each with its own ``Decoder``, ``Tracker``, ``Navigator`` and
``quadnet/{drone}/position`` publisher. All the trackers of a fleet write into one list (``outbox``),
so that the worker runs the models of every drone's epochs in one call per model
(``quadnet.runtime.edge.inference.Inference``).

Routes are cached per key expression string, so a sample costs one dict lookup to find its drone and
topic.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum

import zenoh
from google.protobuf.message import Message

from quadnet.contract.messages_pb2 import DroneStatus, PositionEstimate
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.ratelimit import RateLimit
from quadnet.runtime.core.topics import (
    BRIDGE_STATUS_TOPIC,
    KEY_PREFIX,
    POSITION_TOPIC,
    STATUS_TOPIC,
    TRUTH_TOPIC,
    imu_id_from_topic,
    key,
)
from quadnet.runtime.edge.codec import Decoder
from quadnet.runtime.edge.diagnostics import Counters, total
from quadnet.runtime.edge.inference import ModelSet
from quadnet.runtime.edge.navigation.navigator import Navigator
from quadnet.runtime.edge.settings import TrackerSettings
from quadnet.runtime.edge.tracker import ClosedEpoch, EpochHead, LookAhead, Tracker
from quadnet.runtime.edge.transport import KeyPut, encoding_of

ANY_DRONE = "*"
_SEARCH_S = 0.05  # a full fleet is searched for a squatter's slot at most this often
_STATUS_ENCODING = encoding_of(DroneStatus)
WAKE_TOPIC = (
    "_runtime/wake"  # the worker's session-local wake-up samples (quadnet.runtime.edge.transport.Inbound)
)
_FLEET_WAKE_DRONE = "_runtime"


class Kind(Enum):
    IMU = 1
    TRUTH = 2
    OTHER = 3  # an input topic of a drone that is neither imu/K nor truth: counted as malformed
    IGNORE = 4  # estimates (this or another runtime's) on a drone's key space
    WAKE = 5


@dataclass
class Drone:
    decoder: Decoder
    tracker: Tracker
    navigator: Navigator
    publisher: KeyPut  # quadnet/{drone}/position
    status_publisher: KeyPut  # quadnet/{drone}/status
    counters: Counters
    keys: list[str] = field(default_factory=list)  # its cached routes
    last_input_s: float = 0.0  # host monotonic time of its last input message
    last_status_s: float = 0.0
    admitted_s: float = 0.0  # when it got its slot (host monotonic)
    last_used_s: float = 0.0  # when the tracker last took one of its samples (set by the worker's tick)
    used_at_tick: int = 0  # its imu_samples at that tick


@dataclass
class FleetCounters:
    """Inputs no drone could be charged with."""

    unroutable: int = 0  # not a quadnet/{drone}/... key of a usable drone id
    too_many_drones: int = 0  # a new drone id's messages while ``max_drones`` were served
    drones_evicted: int = 0  # drones silent for ``drone_idle_s``, dropped with their state
    squatters_replaced: int = 0  # drones that never closed an epoch, evicted for one that kept sending
    refusals_published: int = 0  # DroneStatus messages that told a refused drone why (rate-limited)


Route = tuple[Kind, Drone | None, int | None]


def subscription_key(drone: str) -> str:
    return f"{KEY_PREFIX}/{drone}/**"


def wake_key(drone: str) -> str:
    """Inside the subscription, so that the wake-up samples come through the same FIFO."""
    return key(_FLEET_WAKE_DRONE if drone == ANY_DRONE else drone, WAKE_TOPIC)


def check_drone(drone: str) -> str:
    if drone != ANY_DRONE:
        TrackerSettings(drone_id=drone)  # the same rules as every tracker's drone id
    return drone


class Fleet:
    """Memory is bounded whatever arrives: at most ``max_drones`` drones, each with fixed-size rings and a
    handful of cached routes; a drone that sends nothing for ``drone_idle_s`` is evicted (``evict_idle``)
    and a new id beyond the limit is dropped and counted.

    Admission a squatter cannot win: a slot held by a drone that has never closed an epoch (ids that send
    a sample now and then, to keep slots) is given up, after ``admission_grace_s``, to a refused id that
    keeps sending (``admission_messages`` of its messages refused, counted in a small table of the latest
    refused ids): the never-estimated drone with the fewest samples goes (``squatters_replaced``). A drone
    that has closed an epoch is never evicted for another, and a refused drone is told why on its status
    key (a ``DroneStatus`` at most once a second per id, ``refusal_statuses_per_s`` in all)."""

    def __init__(
        self,
        session: zenoh.Session,
        models: ModelSet,
        settings: TrackerSettings,
        drone: str,
        on_input: Callable[[str, Message], None] | None = None,
        max_drones: int = 128,
        drone_idle_s: float = 30.0,
        admission_messages: int = 32,
        admission_grace_s: float = 5.0,
        refusal_statuses_per_s: float = 10.0,
    ) -> None:
        """``drone``: one id or ``ANY_DRONE``. ``settings`` are every tracker's, with its own drone id."""
        self.session = session
        self.models = models
        self.settings = settings
        self.pattern = check_drone(drone)
        self.max_drones = 1 if drone != ANY_DRONE else max_drones
        self.drone_idle_s = drone_idle_s
        self.outbox: list[EpochHead | ClosedEpoch] = []  # every tracker's output, in order
        self.look_ahead = LookAhead()  # every tracker's; the worker switches it
        self.on_input = on_input
        self.drones: dict[str, Drone] = {}
        self.fleet_counters = FleetCounters()
        self.retired = Counters()  # what evicted drones had counted
        self.routes: dict[str, Route] = {wake_key(drone): (Kind.WAKE, None, None)}
        self._max_routes = 16 * self.max_drones + 16
        self.admission_messages = admission_messages
        self.admission_grace_s = admission_grace_s
        # Refused ids -> their refused messages since they were first refused (least recently refused first).
        self._asking: dict[str, int] = {}
        self._max_asking = 4 * self.max_drones + 64
        self._next_search_s = 0.0  # a full fleet is searched for a squatter at most every _SEARCH_S
        self._refusal_per_id = RateLimit(per_s=1.0, burst=1, max_keys=self._max_asking)
        self._refusal_all = RateLimit(per_s=refusal_statuses_per_s, burst=int(refusal_statuses_per_s) + 1)
        if drone != ANY_DRONE:
            self.drone(drone)  # a single drone's tracker and publisher exist from the start

    def drone(self, drone_id: str) -> Drone | None:
        """The drone's pipeline, made on its first input; None past ``max_drones``."""
        d = self.drones.get(drone_id)
        if d is None:
            if len(self.drones) >= self.max_drones and not self._make_room(drone_id):
                self.fleet_counters.too_many_drones += 1
                return None
            settings = replace(self.settings, drone_id=drone_id)
            spec, counters = self.models.spec, Counters()
            navigator = Navigator(settings, spec, counters, self.models)
            tracker = Tracker(
                settings,
                spec,
                self.outbox,
                navigator.add_truth,
                counters,
                stream_heads=self.models.streaming,
                look_ahead=self.look_ahead,
            )
            publisher = KeyPut(
                self.session, key(drone_id, POSITION_TOPIC), PositionEstimate, express=True, remote_only=True
            )
            status = KeyPut(self.session, key(drone_id, STATUS_TOPIC), DroneStatus, remote_only=True)
            decoder = Decoder(tracker, self.on_input)
            now = time.monotonic()
            d = self.drones[drone_id] = Drone(
                decoder,
                tracker,
                navigator,
                publisher,
                status,
                counters,
                last_input_s=now,
                admitted_s=now,
                last_used_s=now,
            )
        return d

    def _make_room(self, drone_id: str) -> bool:
        """A refused id's message: room for it when it has kept asking and a squatter's slot can go."""
        now = time.monotonic()
        asking = self._asking
        n = asking.pop(drone_id, 0) + 1
        asking[drone_id] = n
        if len(asking) > self._max_asking:
            del asking[next(iter(asking))]
        if n >= self.admission_messages and now >= self._next_search_s:
            self._next_search_s = now + _SEARCH_S
            victim = self._squatter(now)
            if victim is not None:
                self._evict(victim)
                self.fleet_counters.squatters_replaced += 1
                del asking[drone_id]
                return True
        self._tell_refused(drone_id, n)
        return False

    def _squatter(self, now: float) -> str | None:
        """The drone to give up for a newcomer: never closed an epoch, held its slot for the grace period,
        fewest samples (then the oldest); none with an epoch under way."""
        busy = {item.drone_id for item in self.outbox}
        best: tuple[int, float, str] | None = None
        for drone_id, d in self.drones.items():
            if d.counters.epochs or now - d.admitted_s < self.admission_grace_s or drone_id in busy:
                continue
            rank = (d.counters.imu_samples, d.admitted_s, drone_id)
            if best is None or rank < best:
                best = rank
        return None if best is None else best[2]

    def _tell_refused(self, drone_id: str, refused: int) -> None:
        if not (self._refusal_per_id.allow(drone_id) and self._refusal_all.allow()):
            return
        why = (
            f"refused: this runtime serves {self.max_drones} drones (--max-drones), {refused} message(s) "
            f"refused; a slot held by a drone that has not estimated for {self.admission_grace_s:g} s goes "
            f"to a drone that keeps sending"
        )
        msg = DroneStatus(drone_id=drone_id, published_ns=time.time_ns(), status=why)
        self.session.put(
            key(drone_id, STATUS_TOPIC),
            msg.SerializeToString(),
            encoding=_STATUS_ENCODING,
            allowed_destination=zenoh.Locality.REMOTE,
        )
        self.fleet_counters.refusals_published += 1

    def route(self, key_expr: str) -> Route:
        """The route of a key expression seen for the first time (cached for the drones served)."""
        parts = key_expr.split("/", 2)
        if len(parts) < 3 or parts[0] != KEY_PREFIX:
            return (Kind.IGNORE, None, None)
        drone_id, topic = parts[1], parts[2]
        if topic in (POSITION_TOPIC, STATUS_TOPIC, BRIDGE_STATUS_TOPIC, WAKE_TOPIC):  # not inputs
            return (Kind.IGNORE, None, None)
        try:
            check_drone(drone_id)
        except QuadnetError:  # not a usable drone id (e.g. a verbatim @chunk): nobody to count it on
            self.fleet_counters.unroutable += 1
            return (Kind.IGNORE, None, None)
        d = self.drone(drone_id)
        if d is None:
            return (Kind.IGNORE, None, None)
        if topic == TRUTH_TOPIC:
            route: Route = (Kind.TRUTH, d, None)
        else:
            imu_id = imu_id_from_topic(topic)
            # Stray keys are counted (malformed, unknown_imu_id) but never cached: the cache stays small.
            if imu_id is None:
                return (Kind.OTHER, d, None)
            route = (Kind.IMU, d, imu_id)
            if imu_id > self.settings.max_imus:
                return route
        if len(self.routes) < self._max_routes:
            self.routes[key_expr] = route
            d.keys.append(key_expr)
        return route

    def evict_idle(self, now_s: float) -> list[str]:
        """Drop the drones that sent nothing for ``drone_idle_s`` (a fleet runtime only)."""
        if self.pattern != ANY_DRONE:
            return []
        busy = {item.drone_id for item in self.outbox}  # an epoch under way: evicted at a later tick
        gone = [
            i for i, d in self.drones.items() if now_s - d.last_input_s > self.drone_idle_s and i not in busy
        ]
        for drone_id in gone:
            self._evict(drone_id)
            self.fleet_counters.drones_evicted += 1
        return gone

    def _evict(self, drone_id: str) -> None:
        d = self.drones.pop(drone_id)
        for k in d.keys:
            self.routes.pop(k, None)
        self.retired.add(d.counters)

    def counters(self) -> Counters:
        """Every drone's counters added up, the evicted ones' included."""
        return total([self.retired, *(d.counters for d in self.drones.values())])
