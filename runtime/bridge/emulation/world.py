"""The emulated radio: fake DOTs and the bridge's central on one bumble ``LocalLink``, each with its own
emulated controller, on a simulated clock that runs ``speed`` times faster than real time.

    world = await World.create([FakeSpec(mac, rows), ...], speed=5.0)
    bridge = Bridge(settings, world.backend(), publishers)          # bleak over bumble, the world's clock

``--emulate SPEC.json`` (``emulated``) builds the world from a file:

    {"speed": 5, "log": "data/xsens/20220707_111109.mcap", "every": 2, "seconds": 24, "synced": true,
     "sensors": [{"mac": "D4:22:CD:00:3E:BC", "imu": 1}, ...], "report": "fakes.json"}

``log``: the rows come from that flight log's ``imu/K`` (``imu``: which K; ``every``: every Nth row, 2 makes
the 120 Hz recordings 60 Hz; ``seconds`` of it); without it, a synthetic hover. ``synced``: the fakes
start synced as the recorded DOTs were (their SampleTimeFine is the log's); else each has its own clock
(``start_us``, ``drift_ppm``). ``report``: what each fake sent, written when the world closes.
``stop_when_finished``: the bridge stops once every fake has sent its last row.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import sys
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from bumble.link import LocalLink

from quadnet.runtime.bridge.emulation.backend import BumbleBleakClient, BumbleBleakScanner, make_device
from quadnet.runtime.bridge.emulation.fake_dot import FakeDot, Faults, Rows, SensorClock
from quadnet.runtime.bridge.sensor import BleBackend
from quadnet.runtime.core.errors import QuadnetError

# The four DOTs of the recorded sessions (data/xsens metadata).
MACS = ("D4:22:CD:00:3E:BC", "D4:22:CD:00:3B:0C", "D4:22:CD:00:3E:D6", "D4:22:CD:00:42:17")
CENTRAL_ADDRESS = "F0:F0:F0:F0:F0:F0"


class SimClock:
    """Simulated seconds = real seconds since creation x ``speed``; the bridge's ``Clock`` too."""

    def __init__(self, speed: float = 1.0) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise QuadnetError(f"emulation speed must be positive, got {speed}")
        self.speed = speed
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speed

    def now_us(self) -> int:
        return int(self.now() * 1e6)

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds) / self.speed)

    async def sleep_until(self, t: float) -> None:
        ahead = t - self.now()
        if ahead > 0:
            await asyncio.sleep(ahead / self.speed)


# ------------------------------------------------------------------------------------------------- rows


def quat_from_euler_deg(euler_deg: np.ndarray) -> np.ndarray:
    """[n, 3] roll, pitch, yaw (deg, the DOT's ZYX Euler output) -> [n, 4] w, x, y, z, composed as
    q = q_z(yaw) q_y(pitch) q_x(roll) from the three elementary rotations."""
    half = np.radians(np.asarray(euler_deg, np.float64)) / 2.0
    c, s = np.cos(half), np.sin(half)
    zero = np.zeros(len(half))
    qx = np.stack([c[:, 0], s[:, 0], zero, zero], 1)
    qy = np.stack([c[:, 1], zero, s[:, 1], zero], 1)
    qz = np.stack([c[:, 2], zero, zero, s[:, 2]], 1)
    return _quat_multiply(qz, _quat_multiply(qy, qx))


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        1,
    )


def rows_from_log(path: str | Path, every: int = 2, seconds: float | None = None) -> dict[int, Rows]:
    """Each ``imu/K`` of a flight log as rows: every ``every``-th sample (plain decimation: real rows, 2
    makes 120 Hz 60 Hz), the first ``seconds`` of flight; SampleTimeFine unwrapped on one branch."""
    from quadnet.runtime.core.timebase import imu_clocks_us
    from quadnet.runtime.flightlog import read_flight

    flight = read_flight(path)
    clocks = imu_clocks_us(flight)
    origin = min(int(us[0]) for us in clocks.values() if us.size)
    out = {}
    for k, imu in flight.imus.items():
        us = clocks[k][::every]
        keep = slice(None) if seconds is None else us < origin + seconds * 1e6
        if imu.euler_deg is None:
            raise QuadnetError(f"{path}: imu/{k} has no euler_deg to make the fake's quaternion from")
        quat = quat_from_euler_deg(imu.euler_deg[::every])
        out[k] = Rows(us[keep], quat[keep], imu.acc[::every][keep], imu.gyr[::every][keep])
    return out


def synthetic_rows(seconds: float = 60.0, rate_hz: int = 60, start_us: int = 100_000_000) -> Rows:
    """A hover turning at 10 deg/s."""
    n = int(seconds * rate_hz)
    k = np.arange(n)
    yaw = 10.0 * k / rate_hz
    euler = np.stack([np.zeros(n), np.zeros(n), (yaw + 180.0) % 360.0 - 180.0], 1)
    acc = np.stack([0.02 * np.sin(k / 7), np.full(n, -0.01), np.full(n, 9.81)], 1)
    gyr = np.stack([np.zeros(n), np.zeros(n), np.full(n, 10.0)], 1)
    time_us = start_us + np.rint(k * 1e6 / rate_hz).astype(np.int64)
    return Rows(time_us, quat_from_euler_deg(euler), acc, gyr)


# ------------------------------------------------------------------------------------------------ world


@dataclass
class FakeSpec:
    mac: str
    rows: Rows
    synced: bool = False  # on the recording's (synced) clock from the start
    start_us: int | None = None  # own clock: SampleTimeFine at the first row (default: the row's time)
    drift_ppm: float = 0.0
    faults: Faults = field(default_factory=Faults)


class World:
    def __init__(self, speed: float, lead_s: float) -> None:
        self.clock = SimClock(speed)
        self.link = LocalLink()
        self.lead_s = lead_s
        self.central = make_device(self.link, "bridge", CENTRAL_ADDRESS)
        self.fakes: list[FakeDot] = []
        self.connect_faults: dict[str, int] = {}
        self.notify_faults: dict[str, int] = {}
        self.finished = asyncio.Event()
        self._anchor: tuple[float, int] | None = None  # (simulated s, recorded us) of the first row due

    @classmethod
    async def create(cls, specs: list[FakeSpec], speed: float = 5.0, lead_s: float = 0.5) -> World:
        # The fakes keep measuring after a disconnect: bumble's controller would log each lost packet.
        logging.getLogger("bumble.controller").setLevel(logging.ERROR)
        world = cls(speed, lead_s)
        for i, spec in enumerate(specs):
            rows = spec.rows
            first = int(rows.time_us[0])
            own = SensorClock(first if spec.start_us is None else spec.start_us, first, spec.drift_ppm)
            device = make_device(world.link, f"dot{i + 1}", spec.mac)
            fake = FakeDot(
                world, device, spec.mac, rows, own, synced=spec.synced, faults=spec.faults, serial=i + 1
            )
            fake.on_finished = world._fake_finished
            await fake.start()
            world.fakes.append(fake)
        await world.central.power_on()
        return world

    def backend(self, stop_when_finished: bool = False) -> BleBackend:
        return BleBackend(
            name=f"emulated x{self.clock.speed:g}",
            client_kwargs={
                "backend": BumbleBleakClient,
                "bumble_central": self.central,
                "connect_faults": self.connect_faults,
                "notify_faults": self.notify_faults,
            },
            scanner_kwargs={"backend": BumbleBleakScanner, "bumble_central": self.central},
            clock=self.clock,
            finished=self.finished if stop_when_finished else None,
        )

    def fake(self, mac: str) -> FakeDot | None:
        return next((f for f in self.fakes if f.mac == mac.upper()), None)

    # The recorded rows' time <-> simulated time: the earliest first row is due ``lead_s`` after the first
    # time anyone asks (the first measurement start), so that sensors started together all begin at row 0.
    def _anchored(self) -> tuple[float, int]:
        if self._anchor is None:
            self._anchor = (self.clock.now() + self.lead_s, min(int(f.rows.time_us[0]) for f in self.fakes))
        return self._anchor

    def recorded_us(self, sim_s: float) -> int:
        t0, r0 = self._anchored()
        return r0 + round((sim_s - t0) * 1e6)

    def sim_time_s(self, recorded_us: int) -> float:
        t0, r0 = self._anchored()
        return t0 + (recorded_us - r0) / 1e6

    def _fake_finished(self, _fake: FakeDot) -> None:
        if all(f.finished or not f.powered for f in self.fakes):
            self.finished.set()

    def report(self) -> dict[str, Any]:
        return {"speed": self.clock.speed, "fakes": [f.report() for f in self.fakes]}

    def close(self) -> None:
        for f in self.fakes:
            f.close()


# ------------------------------------------------------------------------------------------ --emulate


def load_spec(path: str | Path) -> dict[str, Any]:
    try:
        spec = json.loads(Path(path).read_text())
    except OSError as exc:
        raise QuadnetError(f"--emulate {path}: {exc.strerror}") from exc
    except ValueError as exc:
        raise QuadnetError(f"--emulate {path}: not JSON ({exc})") from exc
    if not isinstance(spec, dict) or not isinstance(spec.get("sensors"), list) or not spec["sensors"]:
        raise QuadnetError(f"--emulate {path}: needs a 'sensors' list of {{'mac': ...}}")
    return spec


_SPEC_KEYS = {
    "speed",
    "log",
    "every",
    "seconds",
    "synced",
    "sensors",
    "report",
    "lead_s",
    "stop_when_finished",
}
_SENSOR_KEYS = {"mac", "imu", "faults", "start_us", "drift_ppm"}
_FAULT_KEYS = {f.name for f in fields(Faults)} - {"rng"}


def _known(where: str, given: object, known: set[str]) -> dict[str, Any]:
    if not isinstance(given, dict):
        raise QuadnetError(f"--emulate: {where} must be an object, got {type(given).__name__}")
    unknown = sorted(set(given) - known)
    if unknown:
        raise QuadnetError(
            f"--emulate: unknown key(s) {', '.join(map(repr, unknown))} in {where}; known: "
            f"{', '.join(sorted(known))}"
        )
    return given


def _fault_values(i: int, given: dict[str, Any]) -> dict[str, Any]:
    """Each fault's value as its field's type (a number where a number is meant)."""
    defaults = Faults()
    out = {}
    for name, value in given.items():
        kind = type(getattr(defaults, name))
        kind = int if kind is type(None) else kind  # mtu_cap: None or an ATT MTU
        if kind is bool:
            ok = isinstance(value, bool)
        else:
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            ok = ok and (kind is float or float(value).is_integer()) and value >= 0
        if not ok:
            raise QuadnetError(
                f"--emulate: sensors[{i}].faults.{name} must be a {'true/false' if kind is bool else ''}"
                f"{'non-negative ' + kind.__name__ if kind is not bool else ''}, got {value!r}"
            )
        out[name] = kind(value)
    return out


def check_spec(spec: dict[str, Any]) -> None:
    """Every key of a SPEC.json known and every fault of the right type (before anything runs)."""
    _known("the spec", spec, _SPEC_KEYS)
    for i, s in enumerate(spec["sensors"]):
        _known(f"sensors[{i}]", s, _SENSOR_KEYS)
        _fault_values(i, _known(f"sensors[{i}].faults", s.get("faults") or {}, _FAULT_KEYS))


def fake_specs(spec: dict[str, Any]) -> list[FakeSpec]:
    """The fakes a SPEC.json describes; every key checked (one error line, never a traceback)."""
    check_spec(spec)
    try:
        return _fake_specs(spec)
    except (TypeError, ValueError) as exc:
        raise QuadnetError(f"--emulate: a value of the wrong type in the spec ({exc})") from exc


def _fake_specs(spec: dict[str, Any]) -> list[FakeSpec]:
    log = spec.get("log")
    by_imu = rows_from_log(log, int(spec.get("every", 2)), spec.get("seconds")) if log else {}
    out = []
    for i, s in enumerate(spec["sensors"]):
        imu = int(s.get("imu", i + 1))
        if log and imu not in by_imu:
            raise QuadnetError(f"--emulate: {log} has no imu/{imu}")
        rows = by_imu[imu] if log else synthetic_rows(float(spec.get("seconds", 60.0)))
        given = s.get("faults") or {}
        faults = Faults(**_fault_values(i, given)) if given else Faults(seed=i + 1)
        out.append(
            FakeSpec(
                str(s.get("mac", MACS[i % len(MACS)])),
                rows,
                synced=bool(spec.get("synced", False)),
                start_us=None if s.get("start_us") is None else int(s["start_us"]),
                drift_ppm=float(s.get("drift_ppm", 0.0)),
                faults=faults,
            )
        )
    return out


@asynccontextmanager
async def emulated(path: str | Path) -> AsyncIterator[BleBackend]:
    """``--emulate SPEC.json``: the world for as long as the bridge runs; the report written at the end."""
    spec = load_spec(path)
    world = await World.create(
        fake_specs(spec), float(spec.get("speed", 1.0)), float(spec.get("lead_s", 0.5))
    )

    async def announce() -> None:
        await world.finished.wait()
        print("bridge: emulation: every fake DOT has sent its last row", file=sys.stderr, flush=True)

    announcer = asyncio.create_task(announce())
    try:
        yield world.backend(stop_when_finished=bool(spec.get("stop_when_finished", False)))
    finally:
        announcer.cancel()
        world.close()
        if spec.get("report"):
            Path(spec["report"]).write_text(json.dumps(world.report(), indent=1))
