"""An autopilot made with pymavlink, for the tests and the round-trip measurement (never used in flight).

It plays a flight log's truth as GPS_RAW_INT around a fixed geodetic origin, on the flight's schedule
(``start_unix_s`` + flight time / ``speed``, the flight's IMU-to-truth offset applied, so that a fix
arrives when its moment arrives on the IMU clock, as a live receiver's would), with a scripted GNSS outage,
fixes of type 0 between the good ones, and one jumping fix; it sends heartbeats (a PX4 quadrotor by default)
and TIMESYNC requests, answers commands, and records every ODOMETRY / VISION_POSITION_ESTIMATE, heartbeat
and command it gets with its arrival time. ``go_silent(s)`` closes its link for that long (a dropped radio,
a rebooted autopilot), ``garbage(n)`` writes random bytes into it. One thread; ``with`` starts and stops it.
"""

from __future__ import annotations

import os
import random
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # ODOMETRY (id 331) exists only in MAVLink 2

from pymavlink import mavutil

from quadnet.runtime.core.frames import GeodeticOrigin
from quadnet.runtime.core.topics import TRUTH_TOPIC
from quadnet.runtime.flightlog import iter_messages, read_flight_meta
from quadnet.runtime.mavlink.geodesy import geodetic_of

mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink
ORIGIN = GeodeticOrigin(32.7767, 35.0231, 245.0)  # any fixed origin: the periodic flights have no GPS


@dataclass(frozen=True)
class TruthFix:
    flight_s: float  # when it is due, flight seconds from the log's first IMU sample
    north_m: float
    east_m: float
    down_m: float
    speed_mps: float


def flight_fixes(log: str | Path) -> list[TruthFix]:
    """A flight log's truth, on the IMU clock (its IMU-to-truth offset applied), from its first IMU sample."""
    offset_s = float(read_flight_meta(log).get("imu_to_truth_offset_s", 0.0))
    t0_ns, out = None, []
    for m in iter_messages(log):
        if t0_ns is None and m.topic != TRUTH_TOPIC:
            t0_ns = m.log_time_ns
        if m.topic == TRUTH_TOPIC:
            out.append((m.log_time_ns, m.message))
    assert t0_ns is not None, f"{log} has no IMU samples"
    fixes = [
        TruthFix((t - t0_ns) / 1e9 + offset_s, g.north_m, g.east_m, g.down_m, g.speed_mps) for t, g in out
    ]
    return [f for f in fixes if f.flight_s >= 0.0]


@dataclass(frozen=True)
class FixScript:
    origin: GeodeticOrigin = ORIGIN
    # Flight seconds [from, to): no GPS message at all (the receiver lost every satellite).
    outage_s: tuple[float, float] | None = None
    # After every N-th good fix, also a GPS_RAW_INT of fix type 0 (no GPS); 0: never.
    no_fix_every: int = 0
    # (flight s, metres north): the first fix at or after that time is displaced so far.
    jump: tuple[float, float] | None = None
    h_acc_mm: int = 300
    v_acc_mm: int = 500
    eph: int = 80  # HDOP 0.8
    epv: int = 120


@dataclass
class Received:
    odometry: list[tuple[int, Any]] = field(default_factory=list)  # (arrival time.time_ns(), message)
    vision: list[tuple[int, Any]] = field(default_factory=list)
    heartbeats: list[tuple[int, Any]] = field(default_factory=list)
    commands: list[Any] = field(default_factory=list)
    timesync: list[tuple[int, Any]] = field(default_factory=list)  # answers to our requests
    # What was sent: (time.time_ns() at send, fix, the GPS_RAW_INT's fields) for each good fix.
    fixes_sent: list[tuple[int, TruthFix, dict[str, int]]] = field(default_factory=list)
    no_fix_sent: int = 0


class EmulatedAutopilot:
    def __init__(
        self,
        connection: str,
        system_id: int = 1,
        component_id: int = 1,
        autopilot: int = mavlink.MAV_AUTOPILOT_PX4,
    ) -> None:
        self.connection = connection
        self.system_id = system_id
        self.component_id = component_id
        self.autopilot = autopilot
        self.received = Received()
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._plan: list[tuple[float, TruthFix | None, dict[str, int]]] = []
        self._plan_index = 0
        self._silent_until = 0.0
        self._garbage: list[bytes] = []
        self._conn: Any = None
        self._thread = threading.Thread(target=self._run, name="emulated-autopilot", daemon=True)
        self._boot_ns = time.monotonic_ns()

    def __enter__(self) -> EmulatedAutopilot:
        self._open()
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        if self._conn is not None:
            self._conn.close()

    def _open(self) -> None:
        self._conn = mavutil.mavlink_connection(
            self.connection, source_system=self.system_id, source_component=self.component_id
        )

    # -- the script ------------------------------------------------------------------------------------------

    def play(self, fixes: Sequence[TruthFix], script: FixScript, start_unix_s: float, speed: float) -> None:
        """Schedule the flight's fixes (from ``start_unix_s``, ``speed`` times real time)."""
        plan: list[tuple[float, TruthFix | None, dict[str, int]]] = []
        jumped = script.jump is None
        good = 0
        for fix in fixes:
            if script.outage_s is not None and script.outage_s[0] <= fix.flight_s < script.outage_s[1]:
                continue
            north = fix.north_m
            if not jumped and script.jump is not None and fix.flight_s >= script.jump[0]:
                north += script.jump[1]
                jumped = True
            lat, lon, alt = geodetic_of(script.origin, north, fix.east_m, fix.down_m)
            fields = {
                "fix_type": mavlink.GPS_FIX_TYPE_3D_FIX,
                "lat": round(lat * 1e7),
                "lon": round(lon * 1e7),
                "alt": round(alt * 1000),
                "eph": script.eph,
                "epv": script.epv,
                "vel": min(round(fix.speed_mps * 100), 0xFFFE),
                "cog": 0xFFFF,
                "satellites_visible": 14,
                "h_acc": script.h_acc_mm,
                "v_acc": script.v_acc_mm,
            }
            due = start_unix_s + fix.flight_s / speed
            plan.append((due, fix, fields))
            good += 1
            if script.no_fix_every and good % script.no_fix_every == 0:
                plan.append((due + 0.001, None, {"fix_type": mavlink.GPS_FIX_TYPE_NO_GPS}))
        with self.lock:
            self._plan = plan
            self._plan_index = 0

    def go_silent(self, seconds: float) -> None:
        """Close the link now, open it again (a new socket: a new source port on UDP) after ``seconds``."""
        with self.lock:
            self._silent_until = time.monotonic() + seconds

    def garbage(self, n_bytes: int, seed: int = 0) -> None:
        """Random bytes (with MAVLink 2 start markers among them) into the link, in datagrams of up to 64."""
        rng = random.Random(seed)
        data = bytearray(rng.randrange(256) for _ in range(n_bytes))
        for i in range(0, len(data), 7):
            data[i] = 0xFD  # start markers, so that the parser takes some for frames
        with self.lock:
            self._garbage += [bytes(data[i : i + 64]) for i in range(0, len(data), 64)]

    def done(self) -> bool:
        with self.lock:
            return self._plan_index >= len(self._plan)

    # -- the loop --------------------------------------------------------------------------------------------

    def _run(self) -> None:
        next_heartbeat = next_timesync = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            with self.lock:
                silent = now < self._silent_until
            if silent:
                if self._conn is not None:
                    self._conn.close()
                    self._conn = None
                time.sleep(0.01)
                continue
            if self._conn is None:
                self._open()
                next_heartbeat = 0.0
            conn = self._conn
            if now >= next_heartbeat:
                conn.mav.heartbeat_send(
                    mavlink.MAV_TYPE_QUADROTOR, self.autopilot, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4
                )
                next_heartbeat = now + 1.0
            if now >= next_timesync:
                conn.mav.timesync_send(0, time.time_ns())
                next_timesync = now + 1.0
            self._send_due_fixes(conn)
            with self.lock:
                garbage, self._garbage = self._garbage, []
            for chunk in garbage:
                conn.write(chunk)
            while True:
                msg = conn.recv_msg()
                if msg is None:
                    break
                self._record(msg, conn)
            conn.select(0.002)

    def _send_due_fixes(self, conn: Any) -> None:
        now_unix = time.time()
        while True:
            with self.lock:
                if self._plan_index >= len(self._plan) or self._plan[self._plan_index][0] > now_unix:
                    return
                _due, fix, fields = self._plan[self._plan_index]
                self._plan_index += 1
            time_usec = (time.monotonic_ns() - self._boot_ns) // 1000
            full = {
                "fix_type": 0,
                "lat": 0,
                "lon": 0,
                "alt": 0,
                "eph": 0xFFFF,
                "epv": 0xFFFF,
                "vel": 0xFFFF,
                "cog": 0xFFFF,
                "satellites_visible": 0,
                **fields,
            }
            sent_ns = time.time_ns()  # before the send: the far end may have it before this thread runs again
            conn.mav.gps_raw_int_send(time_usec, **full)
            with self.lock:
                if fix is None:
                    self.received.no_fix_sent += 1
                else:
                    self.received.fixes_sent.append((sent_ns, fix, {**full, "time_usec": time_usec}))

    def _record(self, msg: Any, conn: Any) -> None:
        kind = msg.get_type()
        now_ns = time.time_ns()
        with self.lock:
            r = self.received
            if kind == "ODOMETRY":
                r.odometry.append((now_ns, msg))
            elif kind == "VISION_POSITION_ESTIMATE":
                r.vision.append((now_ns, msg))
            elif kind == "HEARTBEAT":
                r.heartbeats.append((now_ns, msg))
            elif kind == "TIMESYNC" and msg.tc1 != 0:
                r.timesync.append((now_ns, msg))
            elif kind == "COMMAND_LONG":
                r.commands.append(msg)
        if kind == "COMMAND_LONG":
            conn.mav.command_ack_send(msg.command, mavlink.MAV_RESULT_ACCEPTED)
