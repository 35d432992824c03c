"""Where a run's messages go besides Zenoh: the recording (``--record``) and the live view (``--foxglove``).

The worker calls ``input`` for every input sample the tracker used, ``estimate`` for each published
PositionEstimate and ``status`` for each DroneStatus; each message goes to both, with the Foxglove messages
derived from it (``quadnet.runtime.flightlog.foxglove``, derived once for both). Two clocks per message: its
log time (the wall clock at handling, never decreasing: the order and timing a replay reproduces) and its own
time (``OwnClock``). Only a run that records or views imports the foxglove schemas.
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

from google.protobuf.message import Message

from quadnet.contract.messages_pb2 import DroneStatus, GroundTruth, ImuSample, PositionEstimate
from quadnet.runtime.core.frames import GeodeticOrigin
from quadnet.runtime.core.timebase import nearest_branch_us
from quadnet.runtime.core.topics import POSITION_TOPIC, STATUS_TOPIC, TRUTH_TOPIC, imu_topic
from quadnet.runtime.edge.live_view import LiveView
from quadnet.runtime.edge.recorder import Recorder
from quadnet.runtime.flightlog.writer import MAX_TIME_NS

if TYPE_CHECKING:
    from quadnet.runtime.flightlog.foxglove import FoxgloveTopics


class OwnClock:
    """A message's own time in ns (the MCAP publish time): an IMU sample's sensor clock (``sensor_time_us``
    unwrapped); a truth fix's ``sensor_time_us`` (the IMUs' clock, which a replay stamps) or else its
    ``timestamp_ns``; an estimate's window end on the sensor clock (the first sample's clock, where the
    tracker's time base starts, plus ``epoch_start_s`` and the window); a status' ``published_ns``.

    Always within an MCAP time's range (uint64 ns): a sensor time unwrapped before the clock's zero (a fix
    whose IMU-to-truth offset is negative, an IMU lagging the first sample, a reading just under 2^32
    beside one just over 0) is clamped to 0, so that the writer never fails on a value the boundary
    accepted. The message itself keeps its own fields (``sensor_time_us``) as they arrived."""

    def __init__(self, window_s: float) -> None:
        self.window_us = round(window_s * 1e6)
        self._last_us: dict[str, int] = {}
        self._reference_us: int | None = None  # the latest unwrapped sample time of any IMU
        self._origin_us: int | None = None  # the first one

    def _sensor_us(self, topic: str, raw_us: int) -> int:
        ref = self._last_us.get(topic, self._reference_us)
        us = raw_us if ref is None else nearest_branch_us(raw_us, ref)
        self._last_us[topic] = us
        return us

    def own_time_ns(self, topic: str, message: Message, log_time_ns: int) -> int:
        return min(max(self._own_ns(topic, message, log_time_ns), 0), MAX_TIME_NS)

    def _own_ns(self, topic: str, message: Message, log_time_ns: int) -> int:
        if topic == POSITION_TOPIC:
            if self._origin_us is None:
                return log_time_ns
            return (self._origin_us + round(message.epoch_start_s * 1e6) + self.window_us) * 1000
        if topic == STATUS_TOPIC:
            return message.published_ns
        if topic == TRUTH_TOPIC:
            if message.HasField("sensor_time_us"):
                return self._sensor_us(topic, message.sensor_time_us) * 1000
            return message.timestamp_ns or log_time_ns
        us = self._sensor_us(topic, message.sensor_time_us)
        self._reference_us = us
        if self._origin_us is None:
            self._origin_us = us
        return us * 1000


def viewer_topics(origin: GeodeticOrigin | None) -> FoxgloveTopics:
    from quadnet.runtime.flightlog.foxglove import FoxgloveTopics  # the foxglove schemas: only when asked

    return FoxgloveTopics(origin)


def contract_topics(imus: int) -> list[tuple[str, type]]:
    """The contract's topics a run of one drone with IMUs 1..imus handles, and their message types."""
    imu = [(imu_topic(k), ImuSample) for k in range(1, imus + 1)]
    return [*imu, (TRUTH_TOPIC, GroundTruth), (POSITION_TOPIC, PositionEstimate), (STATUS_TOPIC, DroneStatus)]


class Taps:
    """The recorder and the live view behind one object with the worker's calls (either may be None)."""

    def __init__(
        self,
        recorder: Recorder | None,
        view: LiveView | None,
        window_s: float,
        origin: GeodeticOrigin | None = None,
    ) -> None:
        self.recorder = recorder
        self.view = view
        self._clock = OwnClock(window_s)
        self._derived = viewer_topics(origin)
        self._last_ns = 0
        # The worker writes, the main thread closes (on a signal): after close, writes are ignored.
        self._lock = threading.Lock()
        self.closed = False

    def input(self, topic: str, message: Message) -> None:
        self._handle(topic, message)

    def estimate(self, message: Message) -> None:
        self._handle(POSITION_TOPIC, message)

    def status(self, message: Message) -> None:
        self._handle(STATUS_TOPIC, message)

    def _handle(self, topic: str, message: Message) -> None:
        with self._lock:
            if self.closed:
                return
            self._last_ns = log_ns = max(time.time_ns(), self._last_ns)
            own_ns = self._clock.own_time_ns(topic, message, log_ns)
            recorder, view = self.recorder, self.view
            if recorder is not None:
                recorder.write(topic, log_ns, own_ns, message)
            if view is not None:
                view.offer(topic, log_ns, message)
            for extra_topic, extra in self._derived.derive(topic, message, log_ns, own_ns):
                if recorder is not None:
                    recorder.write(extra_topic, log_ns, own_ns, extra)
                if view is not None:
                    view.offer(extra_topic, log_ns, extra)

    def close(self) -> None:
        """Finish the recording and stop the live view (each once)."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
        try:
            if self.recorder is not None:
                self.recorder.close()
        finally:
            if self.view is not None:
                self.view.close()
