"""A fake Movella DOT: a bumble GATT server with every characteristic the bridge uses, replaying rows.

Behaviour as the specification and the manual describe it (XD0506P rev C, XD0502P): rate and filter writes
are ignored while measuring or synced; the measurement goes on while the link is down (its samples are
lost); a sync runs while disconnected, takes 12 s, and then puts the clock on the root's; GetSyncStatus and
StopSync answer on 7003, the sync acknowledge is read from 7002; a power-off report precedes a power off.

Time: each row has a recorded time (us); the world maps recorded time onto its simulated clock, so that the
fakes emit their rows as the recorded sensors sampled them. What a fake sends as SampleTimeFine is its own
clock model of the recorded time (``SensorClock``): the recorded SampleTimeFine itself for sensors synced
as in the recording, or its own start and drift, and the root's after a sync.
"""

from __future__ import annotations

import asyncio
import random
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from bumble.core import UUID, AdvertisingData
from bumble.device import Device
from bumble.gatt import Characteristic, CharacteristicValue, Service

from quadnet.runtime.bridge import protocol as P

if TYPE_CHECKING:
    from quadnet.runtime.bridge.emulation.world import World

WRAP = 1 << 32
SYNC_PERIOD_S = 12.0  # XD0506P 5.3.5: "about 12 seconds to finish the sync period"
_CUSTOM5 = struct.Struct("<I10f")
_RATE = struct.Struct("<I6f")


@dataclass(frozen=True)
class Rows:
    """One sensor's samples: recorded time (us, unwrapped), quaternion w,x,y,z, acc m/s^2, gyr deg/s."""

    time_us: np.ndarray  # int64 [n]
    quat: np.ndarray  # float64 [n, 4]
    acc: np.ndarray  # float64 [n, 3]
    gyr: np.ndarray  # float64 [n, 3]

    def __len__(self) -> int:
        return len(self.time_us)


@dataclass(frozen=True)
class SensorClock:
    """SampleTimeFine as a function of recorded time: ``start_us`` at recorded time ``at_us``, then running
    ``drift_ppm`` fast, mod 2^32."""

    start_us: int
    at_us: int
    drift_ppm: float = 0.0

    def raw(self, recorded_us: int) -> int:
        return int(self.start_us + (recorded_us - self.at_us) * (1.0 + self.drift_ppm * 1e-6)) % WRAP


@dataclass
class Faults:
    drop_every: int = 0  # lose every Nth notification
    drop_prob: float = 0.0
    drop_next: int = 0  # lose the next N (a silent link)
    mtu_cap: int | None = None  # 23: no MTU exchange, notifications cut to 20 bytes
    sync_result: int = 0x00  # 0x05 / 0x07 / 0x08: refuse a sync with that result
    pad_payload: bool = False  # zero padding up to the characteristic's length (3.2 allows it)
    seed: int = 1
    rng: random.Random = field(default_factory=random.Random)


def _uuid(short: int) -> UUID:
    return UUID(P.uuid(short))


def _device_control(tag: str, rate_hz: int) -> bytearray:
    b = bytearray(32)
    b[3], b[5] = 10, 30  # power saving after 10 min advertising, 30 min connected (the defaults)
    name = tag.encode()[:16]
    b[7], b[8 : 8 + len(name)] = len(name), name
    struct.pack_into("<H", b, 24, rate_hz)
    return b


def _device_info(mac: str, firmware: tuple[int, int, int], serial: int) -> bytes:
    return struct.pack(
        "<6s3BH5BIQ6s", P.mac_octets(mac)[::-1], *firmware, 2023, 7, 1, 12, 0, 0, 0x0100, serial, b"XS-T02"
    )


def _sync_answer(sy_id: int, code: int) -> bytes:
    return P.frame(P.MID_SYNC, bytes((sy_id, code)))


class FakeDot:
    def __init__(
        self,
        world: World,
        device: Device,
        mac: str,
        rows: Rows,
        clock: SensorClock,
        synced: bool = False,
        faults: Faults | None = None,
        name: str = "Movella DOT",
        battery_percent: int = 87,
        serial: int = 0,
    ) -> None:
        self.world, self.device, self.mac, self.rows, self.name = world, device, mac.upper(), rows, name
        self.faults = faults or Faults()
        self.faults.rng.seed(self.faults.seed)
        self.own_clock = clock
        self.clock = clock
        self.synced = synced
        self.device_control = _device_control(name, 60)
        self.battery = [battery_percent, 0]
        self.serial = serial
        self.measuring, self.mode_id = False, P.CUSTOM_MODE_5.mode_id
        self.heading_status, self.heading_result = 8, 0
        self.sync_root: FakeDot | None = None
        self.sync_state: str | None = None  # "armed" -> "running" -> "done"
        self.ack = bytes(5)
        self.row = 0  # the next row to emit
        self.sent = self.dropped = 0
        self.first_row: int | None = None
        self.last_row: int | None = None
        self.finished = False
        self.powered = True
        self.sample_times: dict[int, tuple[int, float]] = {}  # SampleTimeFine -> (row, simulated time sent)
        self.events: list[str] = []
        self._task: asyncio.Task | None = None
        self.on_finished: Callable[[FakeDot], None] | None = None
        self._build_gatt()
        device.on(device.EVENT_CONNECTION, self._on_connection)

    # ------------------------------------------------------------------------------------------ GATT

    def _build_gatt(self) -> None:
        C, V = Characteristic, CharacteristicValue
        R, W, N = C.Properties.READ, C.Properties.WRITE, C.Properties.NOTIFY
        readable, both = C.READABLE, C.READABLE | C.WRITEABLE
        self.report_chr = C(_uuid(P.DEVICE_REPORT), N, readable, bytes(36))
        self.payload_chr = {
            ch: C(_uuid(ch), N, readable, bytes(n)) for ch, n in P.PAYLOAD_CHARACTERISTIC_BYTES.items()
        }
        self.battery_chr = C(_uuid(P.BATTERY), R | N, readable, V(read=lambda _c: bytes(self.battery)))
        self.message_chr = C(_uuid(P.MESSAGE_NOTIFY), N, readable, bytes(160))
        info = _device_info(self.mac, (2, 6, 0), self.serial)
        self.device.add_services(
            [
                Service(
                    _uuid(0x1000),
                    [
                        C(_uuid(P.DEVICE_INFO), R, readable, info),
                        C(
                            _uuid(P.DEVICE_CONTROL),
                            R | W,
                            both,
                            V(read=self._read_ctl, write=self._write_ctl),
                        ),
                        self.report_chr,
                    ],
                ),
                Service(
                    _uuid(0x2000),
                    [
                        C(
                            _uuid(P.MEASUREMENT_CONTROL),
                            R | W,
                            both,
                            V(read=self._read_meas, write=self._write_meas),
                        ),
                        *self.payload_chr.values(),
                        C(
                            _uuid(P.HEADING_CONTROL),
                            R | W,
                            both,
                            V(read=self._read_heading, write=self._write_heading),
                        ),
                        C(
                            _uuid(P.HEADING_STATUS),
                            R,
                            readable,
                            V(read=lambda _c: bytes((self.heading_result,))),
                        ),
                    ],
                ),
                Service(_uuid(0x3000), [self.battery_chr]),
                Service(
                    _uuid(0x7000),
                    [
                        C(_uuid(P.MESSAGE_CONTROL), W, C.WRITEABLE, V(write=self._write_message)),
                        C(_uuid(P.MESSAGE_ACK), R, readable, V(read=lambda _c: self.ack)),
                        self.message_chr,
                    ],
                ),
            ]
        )

    def advertising_data(self) -> bytes:
        return bytes(
            AdvertisingData(
                [
                    (AdvertisingData.FLAGS, bytes((0x06,))),
                    (AdvertisingData.COMPLETE_LOCAL_NAME, self.name.encode()),
                    # The payload after the company id is not in the public spec: the MAC here is a stand-in.
                    (
                        AdvertisingData.MANUFACTURER_SPECIFIC_DATA,
                        struct.pack("<H", P.COMPANY_ID) + P.mac_octets(self.mac)[::-1],
                    ),
                ]
            )
        )

    async def start(self) -> None:
        await self.device.power_on()
        if self.faults.mtu_cap:
            self.device.gatt_server.max_mtu = self.faults.mtu_cap
        await self.advertise()

    async def advertise(self) -> None:
        await self.device.start_advertising(
            auto_restart=True,
            advertising_data=self.advertising_data(),
            advertising_interval_min=100,
            advertising_interval_max=100,
        )

    @property
    def connections(self) -> list[Any]:
        return list(self.device.connections.values())

    def _on_connection(self, connection: Any) -> None:
        self.events.append("connect")
        connection.on(connection.EVENT_DISCONNECTION, self._on_disconnection)

    def _on_disconnection(self, reason: int) -> None:
        self.events.append(f"disconnect:{reason}")
        if self.sync_state == "armed":  # StartSync written and the link is down: the sync period runs
            self.sync_state = "running"
            self._spawn(self._run_sync())

    def _spawn(self, coroutine: Any) -> asyncio.Task:
        return asyncio.get_running_loop().create_task(coroutine)

    # -------------------------------------------------------------------------------------- writes

    @property
    def output_rate_hz(self) -> int:
        return struct.unpack_from("<H", self.device_control, 24)[0]

    def _read_ctl(self, _connection: Any) -> bytes:
        return bytes(self.device_control)

    def _write_ctl(self, _connection: Any, value: bytes) -> None:
        v = bytes(value).ljust(32, b"\0")
        visit = v[0]
        locked = self.measuring or self.synced  # Table 7: not after measurement or sync start
        if visit & P.DeviceControl.POWER_OFF and v[2] & 0x01:
            self.events.append("power_off_command")
            self._spawn(self.power_off())
            return
        if visit & P.DeviceControl.OUTPUT_RATE and not locked:
            if struct.unpack_from("<H", v, 24)[0] in (*P.LIVE_RATES_HZ, 120):
                self.device_control[24:26] = v[24:26]
        if visit & P.DeviceControl.FILTER and not locked and v[26] in P.FILTER_PROFILES.values():
            self.device_control[26] = v[26]

    def _read_meas(self, _connection: Any) -> bytes:
        return bytes((1, 1 if self.measuring else 0, self.mode_id))

    def _write_meas(self, _connection: Any, value: bytes) -> None:
        if len(value) < 3 or value[0] != 1:
            return
        if value[1] == 1 and not self.measuring and value[2] in (m.mode_id for m in P.PAYLOADS.values()):
            self.mode_id, self.measuring = value[2], True
            self._task = self._spawn(self._stream())
            self.events.append(f"start:{value[2]}")
        elif value[1] == 0 and self.measuring:
            self._stop_measuring()
            self.events.append("stop")

    def _stop_measuring(self) -> None:
        self.measuring = False
        if self._task is not None:
            self._task.cancel()
            self._task = None

    def _read_heading(self, _connection: Any) -> bytes:
        return struct.pack("<H", self.heading_status)

    def _write_heading(self, _connection: Any, value: bytes) -> None:
        command = struct.unpack_from("<H", bytes(value).ljust(2, b"\0"))[0]
        if command == 1:  # 3.6: during a measurement with orientation; a second reset needs a revert first
            ok = self.measuring and self.mode_id == P.CUSTOM_MODE_5.mode_id and self.heading_status != 1
            self.heading_status = 1 if ok else self.heading_status
            self.heading_result = 1 if ok else 0
        elif command == 7 and self.measuring:
            self.heading_status, self.heading_result = 7, 1

    def _write_message(self, connection: Any, value: bytes) -> None:
        try:
            mid, data = P.parse_message(bytes(value))
        except P.ProtocolError:
            return
        if mid != P.MID_SYNC or not data:
            return
        if data[0] == P.SY_GET_STATUS:
            self._spawn(
                self._notify_message(
                    connection, _sync_answer(P.SY_STATUS, P.SYNCED if self.synced else P.UNSYNCED)
                )
            )
        elif data[0] == P.SY_START and len(data) >= 7:
            root = P.format_mac(data[1:7][::-1])
            self.events.append(f"start_sync:{root}")
            self.sync_root = self.world.fake(root)
            self.sync_state = "armed"
            self.ack = P.frame(P.MID_SYNC, bytes((P.SY_ACK, 0x00)))  # the receipt; the result replaces it
        elif data[0] == P.SY_STOP:
            ok = self.synced
            self.synced, self.sync_state, self.clock = False, None, self.own_clock
            self._spawn(self._notify_message(connection, _sync_answer(P.SY_STOP_RESULT, 0 if ok else 1)))

    async def _notify_message(self, connection: Any, message: bytes) -> None:
        await asyncio.sleep(0)
        try:
            await self.device.notify_subscriber(connection, self.message_chr, message)
        except Exception:  # the link went meanwhile: the answer is lost, as over a real radio
            pass

    async def _run_sync(self) -> None:
        end = self.world.clock.now() + SYNC_PERIOD_S
        while self.world.clock.now() < end:
            await self.world.clock.sleep(0.25)
            if self.connections:  # reconnected before the sync period ended (an assumption: it fails)
                self.sync_state, self.ack = None, P.frame(P.MID_SYNC, bytes((P.SY_ACK, 0x05)))
                return
        root = self.sync_root
        result = self.faults.sync_result
        if root is None or root.sync_state not in ("running", "done"):
            result = result or 0x08
        if result == 0:
            self.synced, self.clock = True, root.own_clock if root is not None else self.own_clock
        self.sync_state = "done"
        self.ack = P.frame(P.MID_SYNC, bytes((P.SY_ACK, result)))
        self.events.append(f"sync_done:{result}")

    # ------------------------------------------------------------------------------------- stream

    def _payload(self, j: int) -> bytes:
        rows, raw = self.rows, self.clock.raw(int(self.rows.time_us[j]))
        if self.mode_id == P.CUSTOM_MODE_5.mode_id:
            data = _CUSTOM5.pack(raw, *rows.quat[j], *rows.acc[j], *rows.gyr[j])
        else:
            data = _RATE.pack(raw, *rows.acc[j], *rows.gyr[j])
        if self.faults.pad_payload:
            mode = next(m for m in P.PAYLOADS.values() if m.mode_id == self.mode_id)
            data = data.ljust(P.PAYLOAD_CHARACTERISTIC_BYTES[mode.characteristic], b"\0")
        return data

    def _drop(self) -> bool:
        f = self.faults
        if f.drop_next > 0:
            f.drop_next -= 1
            return True
        if f.drop_every and (self.sent + self.dropped + 1) % f.drop_every == 0:
            return True
        return f.drop_prob > 0 and f.rng.random() < f.drop_prob

    async def _stream(self) -> None:
        """From the first row not yet due, each row at its recorded time; silent after the last."""
        mode = next(m for m in P.PAYLOADS.values() if m.mode_id == self.mode_id)
        characteristic = self.payload_chr[mode.characteristic]
        world, rows = self.world, self.rows
        j = max(self.row, int(np.searchsorted(rows.time_us, world.recorded_us(world.clock.now()), "left")))
        while j < len(rows):
            due = world.sim_time_s(int(rows.time_us[j]))
            await world.clock.sleep_until(due)
            payload = self._payload(j)
            self.row = j + 1
            j += 1
            if self._drop():
                self.dropped += 1
                continue
            connections = self.connections
            if not connections:
                continue  # measuring while disconnected: the sample is lost
            raw = struct.unpack_from("<I", payload)[0]
            try:
                for connection in connections:
                    await self.device.notify_subscriber(connection, characteristic, payload)
            except Exception:  # the link dropped while notifying: lost
                continue
            self.sent += 1
            self.sample_times[raw] = (j - 1, due)
            self.first_row = j - 1 if self.first_row is None else self.first_row
            self.last_row = j - 1
        self.finished = True
        if self.on_finished is not None:
            self.on_finished(self)

    # --------------------------------------------------------------------------------------- faults

    async def set_battery(self, percent: int, charging: bool = False) -> None:
        self.battery = [percent, 1 if charging else 0]
        await self.device.notify_subscribers(self.battery_chr, bytes(self.battery))

    async def press_button(self, clicks: int = 1) -> None:
        ms = int(self.world.clock.now() * 1000) & 0xFFFFFFFF
        report = bytes((4 + clicks, 4)) + struct.pack("<I", ms) + bytes(30)
        await self.device.notify_subscribers(self.report_chr, report)

    async def link_loss(self, reason: int = 0x08) -> None:
        """Every link dropped (0x08: connection timeout, what a central sees on radio loss)."""
        for connection in self.connections:
            try:
                await connection.disconnect(reason=reason)
            except Exception:  # already going down
                pass

    async def power_off(self) -> None:
        """The power-off report (type 1), then no measurement, no link, no advertising."""
        await self.device.notify_subscribers(self.report_chr, bytes((P.REPORT_POWER_OFF,)) + bytes(35))
        await asyncio.sleep(0)
        self.powered = False
        self._stop_measuring()
        await self._go_silent(0x13)
        self.events.append("powered_off")

    async def reboot(self, down_s: float = 2.0) -> None:
        """Power cycle: link, measurement, sync and heading lost; SampleTimeFine restarts at 0."""
        self._stop_measuring()
        await self._go_silent(0x08)
        await self.world.clock.sleep(down_s)
        self.synced, self.sync_state, self.heading_status = False, None, 8
        self.own_clock = self.clock = SensorClock(0, self.world.recorded_us(self.world.clock.now()))
        await self.advertise()
        self.events.append("rebooted")

    async def _go_silent(self, reason: int) -> None:
        for advertiser in (self.device.legacy_advertiser, self.device.legacy_advertising_set):
            if advertiser is not None:
                advertiser.auto_restart = False
        await self.link_loss(reason)
        try:
            await self.device.stop_advertising()
        except Exception:  # not advertising
            pass

    def close(self) -> None:
        self._stop_measuring()

    def report(self) -> dict[str, Any]:
        return {
            "mac": self.mac,
            "sent": self.sent,
            "dropped": self.dropped,
            "first_row": self.first_row,
            "last_row": self.last_row,
            "finished": self.finished,
            "events": self.events,
        }
