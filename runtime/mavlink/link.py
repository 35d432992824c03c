"""MAVLink over one transport: frames in and out (pymavlink's codec, the ardupilotmega dialect, a superset
of common), whose autopilot it is, whether it is alive, heartbeats out, the transport reopened after it fails.

The autopilot is the first flight controller whose heartbeat arrives (``--target-system 0``) or the one
named; messages of any other system are counted and ignored, and on UDP the replies go to the address the
autopilot's heartbeats come from, never to whoever else writes to the port. The link is ``waiting`` until
that heartbeat, ``connected`` while heartbeats come, ``lost`` after ``link_timeout_s`` without one (a stream
link is then closed and reopened, with backoff, as after any failure), and ``connected`` again with the next
heartbeat (``reconnects``). TIMESYNC requests are answered on the UNIX clock, the clock of the estimates'
``time_usec``, so that PX4 can place them on its own. Nothing here blocks longer than a stream write's
timeout.
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.mavlink.settings import MavlinkSettings
from quadnet.runtime.mavlink.transport import (
    Endpoint,
    LinkClosed,
    Transport,
    open_transport,
    parse_connection,
)

log = logging.getLogger("quadnet.runtime.mavlink")
# What the service gets (the rest is the link's own business, or ignored).
FORWARDED = frozenset({"GPS_RAW_INT", "GPS2_RAW", "ATTITUDE"})
# HEARTBEAT.type values that are not a flight controller even with an autopilot field set.
NOT_A_VEHICLE = frozenset(
    {
        mavlink.MAV_TYPE_GCS,
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink.MAV_TYPE_GIMBAL,
        mavlink.MAV_TYPE_ADSB,
        mavlink.MAV_TYPE_CAMERA,
    }
)
AUTOPILOT_NAMES = {
    mavlink.MAV_AUTOPILOT_PX4: "px4",
    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot",
    mavlink.MAV_AUTOPILOT_GENERIC: "generic",
}
# Whatever pymavlink's decoder raises on hostile bytes besides MAVError (a robust parser returns BAD_DATA).
DECODE_ERRORS = (mavlink.MAVError, struct.error, ValueError, TypeError, IndexError, KeyError)


def _decoder() -> Any:
    d = mavlink.MAVLink(None)
    d.robust_parsing = True
    return d


class Link:
    def __init__(
        self,
        settings: MavlinkSettings,
        on_change: Callable[[str], None] | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.settings = settings
        self.endpoint: Endpoint = parse_connection(settings.connection, settings.baud)
        self.clock = clock
        self.on_change = on_change or (lambda _detail: None)
        self.mav = mavlink.MAVLink(self, srcSystem=settings.system_id, srcComponent=settings.component_id)
        self.transport: Transport | None = None
        self._stream = _decoder()
        self.state = "waiting"
        self.detail = f"waiting for the autopilot on {settings.connection}"
        self.autopilot: tuple[int, int] | None = None
        if settings.target_system:
            self.autopilot = (settings.target_system, settings.target_component)
        self.autopilot_kind = ""
        self.last_heartbeat_ns: int | None = None
        self.reconnects = 0
        self.bad_data = 0
        self.foreign = 0
        self.unsent = 0
        self.sent = 0
        self._ever_connected = False
        self._next_open_ns = 0
        self._backoff_s = settings.reconnect_backoff_s[0]
        self._open_failing = False
        self._next_heartbeat_ns = 0
        self.system_status = mavlink.MAV_STATE_STANDBY

    # -- the transport ------------------------------------------------------------------------------------

    def open(self, first: bool = False) -> None:
        """Open the transport now (the first time: a port that cannot be bound is the user's error)."""
        try:
            self.transport = open_transport(self.endpoint)
        except OSError as exc:
            # A port that cannot be bound is the user's to fix; an autopilot not there yet (a TCP server
            # not up, a USB device not plugged in) is waited for.
            if first and self.endpoint.binds:
                raise QuadnetError(f"cannot open {self.settings.connection}: {exc.strerror or exc}") from exc
            self._retry_later(f"cannot open {self.settings.connection}: {exc.strerror or exc}")
            return
        self._stream = _decoder()
        self._open_failing = False
        self._backoff_s = self.settings.reconnect_backoff_s[0]
        log.info("link open: %s", self.settings.connection)

    def _retry_later(self, why: str) -> None:
        if not self._open_failing:  # once per failure streak, not at every retry
            self.event(f"{why}; retrying")
        self._open_failing = True
        self._next_open_ns = self.clock() + int(self._backoff_s * 1e9)
        self._backoff_s = min(self._backoff_s * 2, self.settings.reconnect_backoff_s[1])

    def _drop_transport(self, why: str) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        if self.state == "connected":
            self.state = "lost"
            why = f"link lost: {why}"
        self._retry_later(why)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None

    def filenos(self) -> list[int]:
        return self.transport.filenos() if self.transport is not None else []

    # pymavlink's MAVLink object writes each frame it packs here.
    def write(self, buf: bytes) -> None:
        if self.transport is None:
            self.unsent += 1
            return
        try:
            ok = self.transport.write(bytes(buf))
        except LinkClosed as exc:
            self._drop_transport(str(exc))
            ok = False
        if ok:
            self.sent += 1
        else:
            self.unsent += 1

    def send(self, message: Any) -> None:
        self.mav.send(message)

    # -- in ---------------------------------------------------------------------------------------------

    def receive(self) -> list[Any]:
        """The autopilot's messages for the service (GPS_RAW_INT, GPS2_RAW, ATTITUDE), each checked to be
        the autopilot's; heartbeats, TIMESYNC and command answers are handled here."""
        if self.transport is None:
            return []
        try:
            chunks = self.transport.read()
        except LinkClosed as exc:
            self._drop_transport(str(exc))
            return []
        out: list[Any] = []
        for data, sender in chunks:
            for msg in self._parse(data):
                if self._accept(msg, sender):
                    out.append(msg)
        return out

    def _parse(self, data: bytes) -> list[Any]:
        decoder = _decoder() if self.endpoint.datagrams else self._stream
        try:
            messages = decoder.parse_buffer(data) or []
        except DECODE_ERRORS:
            self.bad_data += 1
            if not self.endpoint.datagrams:
                self._stream = _decoder()
            return []
        if self.endpoint.datagrams and decoder.buf_len() > 0:
            self.bad_data += 1  # a datagram ending inside a frame: cut short, or garbage that looks like one
        good = []
        for msg in messages:
            if msg.get_type() == "BAD_DATA":
                self.bad_data += 1
            else:
                good.append(msg)
        return good

    def _accept(self, msg: Any, sender: object) -> bool:
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT" and self.autopilot is None and self._is_flight_controller(msg, src):
            self.autopilot = src
        if src != self.autopilot:
            self.foreign += 1
            return False
        if kind == "HEARTBEAT":
            self._heartbeat(msg, sender)
            return False
        if kind == "TIMESYNC":
            if msg.tc1 == 0:  # a request: answer with our clock, its stamp mirrored
                self.send(self.mav.timesync_encode(time.time_ns(), msg.ts1))
            return False
        if kind == "COMMAND_ACK":
            result = "accepted" if msg.result == mavlink.MAV_RESULT_ACCEPTED else f"result {msg.result}"
            log.info("autopilot answered command %d: %s", msg.command, result)
            return False
        return kind in FORWARDED

    def _is_flight_controller(self, msg: Any, src: tuple[int, int]) -> bool:
        s = self.settings
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type in NOT_A_VEHICLE:
            return False
        return src[1] == s.target_component

    def _heartbeat(self, msg: Any, sender: object) -> None:
        self.last_heartbeat_ns = self.clock()
        self.autopilot_kind = AUTOPILOT_NAMES.get(msg.autopilot, f"autopilot {msg.autopilot}")
        if self.transport is not None and self.endpoint.kind == "udpin" and sender is not None:
            self.transport.answer(sender)
        if self.state != "connected":
            if self._ever_connected:
                self.reconnects += 1
            self._ever_connected = True
            sysid, compid = self.autopilot or (0, 0)
            self._set_state("connected", f"connected to {self.autopilot_kind} {sysid}/{compid}")
            self._request_streams()
            self._next_heartbeat_ns = 0  # say who we are at once

    def _request_streams(self) -> None:
        if self.settings.gps_rate_hz <= 0 or self.autopilot is None:
            return
        interval_us = round(1e6 / self.settings.gps_rate_hz)
        for msg_id in (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,):
            self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), float(interval_us))

    def command(self, command: int, *params: float) -> None:
        if self.autopilot is None:
            return
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.send(self.mav.command_long_encode(self.autopilot[0], self.autopilot[1], command, 0, *p))

    # -- time -----------------------------------------------------------------------------------------------

    def tick(self) -> None:
        """Heartbeat out when due, the link's liveness, a failed transport reopened when due."""
        now = self.clock()
        if self.transport is None:
            if now >= self._next_open_ns:
                self.open()
            return
        if self.state == "connected" and self.last_heartbeat_ns is not None:
            silent_s = (now - self.last_heartbeat_ns) / 1e9
            if silent_s > self.settings.link_timeout_s:
                why = f"no heartbeat for {silent_s:.1f} s"
                if self.endpoint.datagrams:
                    self._set_state("lost", f"link lost: {why}")  # nothing to reopen: keep listening
                else:
                    self._drop_transport(why)
                    return
        if now >= self._next_heartbeat_ns:
            self._next_heartbeat_ns = now + int(self.settings.heartbeat_period_s * 1e9)
            self.send(
                self.mav.heartbeat_encode(
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                    mavlink.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    self.system_status,
                )
            )

    def heartbeat_age_s(self) -> float | None:
        if self.last_heartbeat_ns is None:
            return None
        return (self.clock() - self.last_heartbeat_ns) / 1e9

    def _set_state(self, state: str, detail: str) -> None:
        self.state = state
        self.event(detail)

    def event(self, detail: str) -> None:
        self.detail = detail
        log.info("%s", detail)
        self.on_change(detail)
