"""The loop of ``runtime mavlink``: one thread, woken by the autopilot's bytes or by an estimate from Zenoh.

Zenoh's callback only queues the estimate's payload (bounded) and writes one byte to a pipe the loop
selects on, so it never blocks and an estimate goes out within the loop's turn (no polling delay). Fixes
go out on ``quadnet/{drone}/truth`` as they arrive; the status on ``quadnet/{drone}/mavlink/status`` once
a second and on every change of the link.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import select
import threading
import time
from typing import Any

import zenoh

from quadnet.contract.messages_pb2 import GroundTruth, MavlinkStatus
from quadnet.runtime.core.topics import POSITION_TOPIC, TRUTH_TOPIC, key
from quadnet.runtime.edge.transport import proto_publisher
from quadnet.runtime.mavlink.fixes import PRIMARY, SECONDARY, FixBoundary
from quadnet.runtime.mavlink.link import Link, mavlink
from quadnet.runtime.mavlink.odometry import (
    MAV_FRAME_BODY_FRD,
    MAV_FRAME_LOCAL_NED,
    EstimateBoundary,
    Pose,
    Propagator,
)
from quadnet.runtime.mavlink.settings import ESTIMATOR_TYPES, MavlinkSettings

log = logging.getLogger("quadnet.runtime.mavlink")
MAVLINK_STATUS_TOPIC = "mavlink/status"
NAN = math.nan
# An estimate within this long: the heartbeat says MAV_STATE_ACTIVE (else STANDBY).
ACTIVE_WITHIN_S = 2.5
_UNKNOWN_VELOCITY_COVARIANCE = (NAN, *([0.0] * 20))
_UNKNOWN_Q = (NAN, NAN, NAN, NAN)


class _Estimates:
    """Zenoh's side: payloads queued for the loop (bounded, the oldest dropped), a byte on a pipe to wake
    it."""

    def __init__(self, capacity: int) -> None:
        self.queue: collections.deque[tuple[bytes, int]] = collections.deque()
        self.capacity = capacity
        self.overflow = 0
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_r, False)
        os.set_blocking(self.wake_w, False)

    def callback(self, sample: zenoh.Sample) -> None:
        if len(self.queue) >= self.capacity:
            self.queue.popleft()
            self.overflow += 1
        self.queue.append((sample.payload.to_bytes(), time.time_ns()))
        try:
            os.write(self.wake_w, b"\0")
        except BlockingIOError:  # the pipe is full of wake-ups already: the loop is awake
            pass

    def drain_wakeups(self) -> None:
        try:
            while os.read(self.wake_r, 4096):
                pass
        except BlockingIOError:
            pass

    def close(self) -> None:
        os.close(self.wake_r)
        os.close(self.wake_w)


class MavlinkService:
    def __init__(self, settings: MavlinkSettings, session: zenoh.Session) -> None:
        self.settings = settings
        self.session = session
        self._changed = True
        self.link = Link(settings, on_change=self._on_change)
        self.fixes = FixBoundary(settings.fixes, settings.home, settings.attitude_fresh_s)
        self.estimates = EstimateBoundary(settings.drone_id, settings.estimates, settings.quality_reference_m)
        self.inbound = _Estimates(settings.estimates.queue)
        self._estimator_type = ESTIMATOR_TYPES[settings.estimator_type]
        self._last_estimate_ns: int | None = None
        self._last_source = ""
        self._last_reset = 0
        self._next_status_ns = 0
        self.propagator = Propagator(reference_m=settings.quality_reference_m)
        self._period_ns = int(1e9 / settings.rate_hz) if settings.rate_hz > 0 else 0
        self._next_pose_ns = 0
        self._epoch_arrival_ns = 0
        self.propagated_sent = 0
        drone = settings.drone_id
        self._truth = proto_publisher(session, key(drone, TRUTH_TOPIC), GroundTruth)
        self._status = proto_publisher(session, key(drone, MAVLINK_STATUS_TOPIC), MavlinkStatus)
        self._subscriber = session.declare_subscriber(key(drone, POSITION_TOPIC), self.inbound.callback)

    def _on_change(self, _detail: str) -> None:
        self._changed = True

    def run(self, stop: threading.Event) -> MavlinkStatus:
        self.link.open(first=True)
        try:
            while not stop.is_set():
                self._turn()
        finally:
            self._subscriber.undeclare()
            self.link.state = "stopped"
            self.link.detail = "stopped"
            final = self.status()
            self._status.put(final.SerializeToString())
            self.link.close()
            self._truth.undeclare()
            self._status.undeclare()
            self.inbound.close()
        return final

    def _turn(self) -> None:
        fds = [*self.link.filenos(), self.inbound.wake_r]
        timeout_s = 0.05
        if self._period_ns and self._epoch_arrival_ns:
            timeout_s = min(timeout_s, max(0.0, (self._next_pose_ns - time.time_ns()) / 1e9))
        try:
            select.select(fds, [], [], timeout_s)
        except InterruptedError:  # a signal: the loop looks at ``stop`` next
            return
        self.inbound.drain_wakeups()
        for msg in self.link.receive():
            self._from_autopilot(msg)
        while self.inbound.queue:
            payload, at_ns = self.inbound.queue.popleft()
            pose = self.estimates.pose(payload, at_ns)
            if pose is not None:
                self._to_autopilot(pose)
                self.propagator.update(pose)
                self._epoch_arrival_ns = time.time_ns()
                self._next_pose_ns = self._epoch_arrival_ns + self._period_ns
        now_ns = time.time_ns()
        if self._period_ns and self._epoch_arrival_ns and now_ns >= self._next_pose_ns:
            self._next_pose_ns += self._period_ns
            last = self.propagator.last
            if last is not None and self.link.state == "connected":
                between = self.propagator.at(last.time_usec + (now_ns - self._epoch_arrival_ns) // 1000)
                if between is not None:
                    self._send_pose(between)
                    self.propagated_sent += 1
        active = (
            self._last_estimate_ns is not None and now_ns - self._last_estimate_ns < ACTIVE_WITHIN_S * 1e9
        )
        self.link.system_status = mavlink.MAV_STATE_ACTIVE if active else mavlink.MAV_STATE_STANDBY
        self.link.tick()
        if self._changed or now_ns >= self._next_status_ns:
            self._changed = False
            self._next_status_ns = now_ns + int(self.settings.status_period_s * 1e9)
            self._status.put(self.status().SerializeToString())

    def _from_autopilot(self, msg: Any) -> None:
        kind = msg.get_type()
        now_ns = time.time_ns()
        if kind == "ATTITUDE":
            self.fixes.attitude(msg, now_ns)
            return
        had_home = self.fixes.home is not None
        truth = self.fixes.fix(msg, PRIMARY if kind == "GPS_RAW_INT" else SECONDARY, now_ns)
        if truth is None:
            return
        self._truth.put(truth.SerializeToString())
        if not had_home:
            h = self.fixes.home
            assert h is not None
            self.link.event(
                f"home at {h.latitude_deg:.7f}, {h.longitude_deg:.7f}, {h.altitude_m:.2f} m (first 3D fix)"
            )

    def _to_autopilot(self, pose: Pose) -> None:
        link = self.link
        if link.state != "connected":
            self.estimates.counters.dropped["no_link"] += 1
            return
        self._send_pose(pose)
        self.estimates.counters.sent += 1
        self._last_estimate_ns = time.time_ns()
        if pose.reset_counter != self._last_reset:
            self._last_reset = pose.reset_counter
            link.event(f"reset_counter {pose.reset_counter}: the position was re-anchored")
        self._switch_source(pose.source)

    def _send_pose(self, pose: Pose) -> None:
        link = self.link
        if self.settings.output == "odometry":
            msg = link.mav.odometry_encode(
                pose.time_usec,
                MAV_FRAME_LOCAL_NED,
                MAV_FRAME_BODY_FRD,
                pose.north_m,
                pose.east_m,
                pose.down_m,
                _UNKNOWN_Q,
                NAN,
                NAN,
                NAN,
                NAN,
                NAN,
                NAN,
                pose.covariance,
                _UNKNOWN_VELOCITY_COVARIANCE,
                pose.reset_counter,
                self._estimator_type,
                pose.quality,
            )
        else:
            # VISION_POSITION_ESTIMATE has no "unknown" attitude: the autopilot's own, echoed (it tells it
            # nothing new; set its yaw source to the compass, never to external navigation).
            a = self.fixes.fresh_attitude(time.time_ns())
            rpy = (
                (math.radians(a.roll_deg), math.radians(a.pitch_deg), math.radians(a.heading_deg))
                if a
                else (0.0,) * 3
            )
            msg = link.mav.vision_position_estimate_encode(
                pose.time_usec,
                pose.north_m,
                pose.east_m,
                pose.down_m,
                *rpy,
                pose.covariance,
                pose.reset_counter,
            )
        link.send(msg)

    def _switch_source(self, source: str) -> None:
        """ArduPilot's EKF source set: 2 (external navigation) in dead reckoning, 1 (GNSS) on GNSS."""
        if not self.settings.source_switch or source == self._last_source:
            return
        previous, self._last_source = self._last_source, source
        wanted = {"dead_reckoning": 2.0, "gnss": 1.0}.get(source)
        if wanted is None or (previous == "" and source == "gnss"):
            return
        self.link.command(mavlink.MAV_CMD_SET_EKF_SOURCE_SET, wanted)
        self.link.event(f"EKF source set {int(wanted)} requested ({source})")

    def status(self) -> MavlinkStatus:
        link, fixes, est = self.link, self.fixes.counters, self.estimates.counters
        sysid, compid = link.autopilot or (0, 0)
        msg = MavlinkStatus(
            drone_id=self.settings.drone_id,
            timestamp_ns=time.time_ns(),
            state=link.state,
            connection=self.settings.connection,
            autopilot_system_id=sysid,
            autopilot_component_id=compid,
            autopilot=link.autopilot_kind,
            reconnects=link.reconnects,
            fixes_received=fixes.received,
            fixes_published=fixes.published,
            estimates_received=est.received + self.inbound.overflow,
            estimates_sent=est.sent,
            bad_data=link.bad_data,
            foreign_messages=link.foreign,
            output="odometry" if self.settings.output == "odometry" else "vision_position_estimate",
            reset_counter=self._last_reset,
            poses_between_sent=self.propagated_sent,
            detail=link.detail,
        )
        age = link.heartbeat_age_s()
        if age is not None:
            msg.heartbeat_age_s = age
        msg.fixes_dropped.update(fixes.dropped)
        msg.estimates_dropped.update(est.dropped)
        if self.inbound.overflow:
            msg.estimates_dropped["queue_full"] = self.inbound.overflow
        home = self.fixes.home
        if home is not None:
            msg.home_latitude_deg = home.latitude_deg
            msg.home_longitude_deg = home.longitude_deg
            msg.home_altitude_msl_m = home.altitude_m
        return msg


def summary_line(status: MavlinkStatus) -> str:
    def reasons(counts: Any) -> str:
        items = [f"{k}={v}" for k, v in sorted(counts.items()) if v]
        return f" ({', '.join(items)})" if items else ""

    return (
        f"fixes {status.fixes_received} received, {status.fixes_published} published"
        f"{reasons(status.fixes_dropped)}; estimates {status.estimates_received} received, "
        f"{status.estimates_sent} sent{reasons(status.estimates_dropped)}; reconnects {status.reconnects}, "
        f"bad data {status.bad_data}, foreign messages {status.foreign_messages}"
    )
