"""The drones one runtime serves: key expression -> route, and one pipeline per drone, made on its first
sample.

``--drone ID`` serves one drone (``quadnet/ID/**``); ``--drone '*'`` serves every drone on the network
(``quadnet/*/**``), each with its own ``Decoder``, ``Tracker``, ``Navigator`` and
``quadnet/{drone}/position`` publisher. All the trackers of a fleet write into one list (``outbox``),
so that the worker runs the models of every drone's epochs in one call per model
(``runtime.edge.inference.Inference``).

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

from proto.quadnet.v1.messages_pb2 import DroneStatus, PositionEstimate
from runtime.core.errors import QuadnetError
from runtime.core.topics import (
    BRIDGE_STATUS_TOPIC,
    KEY_PREFIX,
    POSITION_TOPIC,
    STATUS_TOPIC,
    TRUTH_TOPIC,
    imu_id_from_topic,
    key,
)
from runtime.edge.codec import Decoder
from runtime.edge.diagnostics import Counters, total
from runtime.edge.inference import ModelSet
from runtime.edge.navigation.navigator import Navigator
from runtime.edge.settings import TrackerSettings
from runtime.edge.tracker import ClosedEpoch, EpochHead, LookAhead, Tracker
from runtime.edge.transport import KeyPut

ANY_DRONE = "*"
WAKE_TOPIC = "_runtime/wake"  # the worker's session-local wake-up samples (runtime.edge.transport.Inbound)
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


@dataclass
class FleetCounters:
    """Inputs no drone could be charged with."""

    unroutable: int = 0  # not a quadnet/{drone}/... key of a usable drone id
    too_many_drones: int = 0  # a new drone id while ``max_drones`` were served
    drones_evicted: int = 0  # drones silent for ``drone_idle_s``, dropped with their state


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
    and a new id beyond the limit is dropped and counted."""

    def __init__(
        self,
        session: zenoh.Session,
        models: ModelSet,
        settings: TrackerSettings,
        drone: str,
        on_input: Callable[[str, Message], None] | None = None,
        max_drones: int = 128,
        drone_idle_s: float = 30.0,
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
        if drone != ANY_DRONE:
            self.drone(drone)  # a single drone's tracker and publisher exist from the start

    def drone(self, drone_id: str) -> Drone | None:
        """The drone's pipeline, made on its first input; None past ``max_drones``."""
        d = self.drones.get(drone_id)
        if d is None:
            if len(self.drones) >= self.max_drones:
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
            d = self.drones[drone_id] = Drone(
                decoder, tracker, navigator, publisher, status, counters, last_input_s=time.monotonic()
            )
        return d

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
        gone = [i for i, d in self.drones.items() if now_s - d.last_input_s > self.drone_idle_s]
        for drone_id in gone:
            d = self.drones.pop(drone_id)
            for k in d.keys:
                self.routes.pop(k, None)
            self.retired.add(d.counters)
            self.fleet_counters.drones_evicted += 1
        return gone

    def counters(self) -> Counters:
        """Every drone's counters added up, the evicted ones' included."""
        return total([self.retired, *(d.counters for d in self.drones.values())])
