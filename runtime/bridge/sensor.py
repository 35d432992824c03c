"""One DOT's BLE session on bleak's public API: find, connect (bleak-retry-connector, one sensor at a time),
configure, synchronise, stream, stop. The order of calls is the specification's (XD0506P rev C, 3.8, 5.3.5);
``quadnet.runtime.bridge.bridge`` decides when to make them.

The same code drives a real DOT through the platform's bleak backend (BlueZ on Linux) and a fake one
through any other backend (``BleBackend``: bleak's ``backend=`` keyword and the scanner's), with the clock
the backend brings (the emulation runs faster than real time).
"""

from __future__ import annotations

import asyncio
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from bleak import BleakClient, BleakScanner
from bleak.exc import BleakError
from bleak_retry_connector import establish_connection

from quadnet.runtime.bridge import protocol as P
from quadnet.runtime.bridge.settings import BridgeSettings, SensorSpec
from quadnet.runtime.core.errors import QuadnetError


class Clock(Protocol):
    """The bridge's time: sample arrival times and every timeout of the bridge's own."""

    def now_us(self) -> int: ...

    async def sleep(self, seconds: float) -> None: ...


class MonotonicClock:
    def now_us(self) -> int:
        return time.monotonic_ns() // 1000

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)


@dataclass(frozen=True)
class BleBackend:
    """How the bridge reaches BLE: bleak's platform backend by default; another one (the emulation) passes
    its classes as bleak's ``backend=`` keyword (with whatever else they take) and its own clock."""

    name: str = "bleak"
    client_kwargs: Mapping[str, Any] = field(default_factory=dict)
    scanner_kwargs: Mapping[str, Any] = field(default_factory=dict)
    clock: Clock = field(default_factory=MonotonicClock)
    # Set by an emulation whose devices have nothing more to send: the bridge then stops as on SIGINT.
    finished: asyncio.Event | None = None


class LinkError(QuadnetError):
    """A sensor's link did not do what the bridge asked (not found, GATT error, no answer)."""


class LinkTooSmall(LinkError):
    """The link cannot carry a payload with acceleration and angular rate (its ATT MTU): retrying cannot
    help, the sensor is left out."""


# What a BLE operation may raise when the link or the device misbehaves: the sensor is reconnected.
LINK_ERRORS = (BleakError, TimeoutError, EOFError, OSError, LinkError)

# (session, sample time us, arrival us, wall ns, perf ns at the callback, quaternion or None, acc, gyr)
SampleSink = Callable[["DotSession", int, int, int, int, P.Quat | None, P.Vec3, P.Vec3], None]
EventSink = Callable[["DotSession", str, bool], None]  # (session, what happened, is it a warning)


def _locked_client(lock: asyncio.Lock) -> type[BleakClient]:
    """bleak's client whose every connect attempt holds ``lock`` (BlueZ refuses concurrent connects)."""

    class OneConnectAtATime(BleakClient):
        async def connect(self, *args: Any, **kwargs: Any) -> None:
            async with lock:
                await super().connect(*args, **kwargs)

    return OneConnectAtATime


class DotSession:
    def __init__(
        self,
        spec: SensorSpec,
        settings: BridgeSettings,
        backend: BleBackend,
        connect_lock: asyncio.Lock,
        on_sample: SampleSink,
        on_event: EventSink,
    ) -> None:
        self.imu_id = spec.imu_id
        self.address = spec.address
        self.settings = settings
        self.backend = backend
        self.clock = backend.clock
        self.connect_lock = connect_lock  # one connect at a time over the whole bridge (BlueZ: InProgress)
        self.on_sample = on_sample
        self.on_event = on_event
        self.wanted = P.PAYLOADS[settings.payload]
        self.mode = self.wanted
        self.client: BleakClient | None = None
        self.info: P.DeviceInfo | None = None
        self.mtu = 0
        self.rate_hz = settings.rate_hz
        self.filter_profile = P.FILTER_PROFILES[settings.filter_profile]
        self.synced = False
        self.battery: tuple[int, bool] | None = None
        self.low_battery = False
        self.powered_off = False
        self.disconnected = asyncio.Event()
        self.trouble = asyncio.Event()  # set from a callback when the session must be restarted
        self.too_small: str | None = None
        self.last_notification_us = 0
        self.notifications = 0
        self.truncated = 0
        self._short_run = 0  # truncated notifications since the last good one
        self._good_this_link = 0
        self._messages: asyncio.Queue[bytes] = asyncio.Queue()

    @property
    def connected(self) -> bool:
        return self.client is not None and self.client.is_connected

    # ------------------------------------------------------------------------------------- connection

    async def connect(self) -> None:
        """Find the advertising sensor and connect (one at a time over the bridge), then read what it is,
        subscribe to its report, battery and message notifications."""
        self.disconnected.clear()
        self.trouble.clear()
        # Found outside the lock (a sensor that is off must not hold the others' reconnects back), connected
        # under it.
        device = await BleakScanner.find_device_by_address(
            self.address, timeout=self.settings.scan_timeout_s, **self.backend.scanner_kwargs
        )
        if device is None:
            raise LinkError(f"not advertising within {self.settings.scan_timeout_s:g} s (off or away?)")
        # The lock is held for one attempt at a time (the client's connect takes it), the library's pauses
        # between attempts are outside it: a sensor that refuses every connect must not hold the others'
        # connects back (all its retries under the lock: the others started 10 s late).
        self.client = await establish_connection(
            _locked_client(self.connect_lock),
            device,
            f"imu{self.imu_id}",
            disconnected_callback=self._on_disconnect,
            max_attempts=self.settings.connect_attempts,
            **self.backend.client_kwargs,
        )
        try:
            self.info = P.parse_device_info(await self._read(P.DEVICE_INFO))
            if self.info.mac != self.address and ":" in self.address:
                self.on_event(self, f"reports MAC {self.info.mac}, not {self.address}", True)
            await self.client.start_notify(P.uuid(P.DEVICE_REPORT), self._on_report)
            await self.client.start_notify(P.uuid(P.BATTERY), self._on_battery)
            await self.client.start_notify(P.uuid(P.MESSAGE_NOTIFY), self._on_message)
            self._set_battery(P.parse_battery(await self._read(P.BATTERY)))
            with warnings.catch_warnings():  # BlueZ: "Using default MTU value" until a notification says
                warnings.simplefilter("ignore")
                self.mtu = int(self.client.mtu_size)
        except BaseException:
            await self.disconnect()
            raise
        self.powered_off = False
        self._good_this_link = 0
        self._short_run = 0

    async def disconnect(self) -> None:
        client, self.client = self.client, None
        if client is not None:
            try:
                await asyncio.wait_for(client.disconnect(), self.settings.gatt_timeout_s)
            except LINK_ERRORS:
                pass  # already gone: nothing left to release

    def _on_disconnect(self, _client: BleakClient) -> None:
        self.disconnected.set()

    # ----------------------------------------------------------------------------------- configuration

    async def configure(self) -> None:
        """Rate and filter profile by read-modify-write of 1002, then read back: a DOT that is measuring or
        synced keeps its own without an error (Table 7), and it is the read-back that the bridge uses."""
        ctl = P.DeviceControl.parse(await self._read(P.DEVICE_CONTROL))
        wanted = (self.settings.rate_hz, P.FILTER_PROFILES[self.settings.filter_profile])
        if (ctl.output_rate_hz, ctl.filter_profile) != wanted:
            await self._write(P.DEVICE_CONTROL, ctl.with_rate_and_filter(*wanted))
            ctl = P.DeviceControl.parse(await self._read(P.DEVICE_CONTROL))
        if ctl.output_rate_hz not in P.LIVE_RATES_HZ:
            raise LinkError(f"runs at {ctl.output_rate_hz} Hz, not a live-streaming rate")
        if (ctl.output_rate_hz, ctl.filter_profile) != wanted:
            self.on_event(
                self,
                f"keeps {ctl.output_rate_hz} Hz / filter {ctl.filter_profile}, not {wanted[0]} Hz / "
                f"{wanted[1]} (it was measuring or synced, when both are locked)",
                True,
            )
        self.rate_hz, self.filter_profile = ctl.output_rate_hz, ctl.filter_profile

    # ---------------------------------------------------------------------------------- synchronisation

    async def sync_status(self) -> bool:
        self.synced = (await self._request(P.GET_SYNC_STATUS, "status")).ok
        return self.synced

    async def stop_sync(self) -> bool:
        return (await self._request(P.STOP_SYNC, "stop_result")).ok

    async def start_sync(self, root_mac: str) -> None:
        await self._write(P.MESSAGE_CONTROL, P.start_sync(root_mac))

    async def read_sync_ack(self) -> P.SyncMessage:
        return P.parse_sync(await self._read(P.MESSAGE_ACK))

    async def _request(self, message: bytes, kind: str) -> P.SyncMessage:
        """Write a message to 7001 and wait for its answer on 7003 (5.3.4)."""
        while not self._messages.empty():
            self._messages.get_nowait()
        await self._write(P.MESSAGE_CONTROL, message)
        deadline = self.clock.now_us() + int(self.settings.message_timeout_s * 1e6)
        while self.clock.now_us() < deadline:
            try:
                raw = await asyncio.wait_for(self._messages.get(), self.settings.message_timeout_s)
            except TimeoutError:
                break
            answer = P.parse_sync(raw)
            if answer.kind == kind:
                return answer
        raise LinkError(f"no {kind} answer to {message.hex()} within {self.settings.message_timeout_s:g} s")

    # ------------------------------------------------------------------------------------------ stream

    def choose_payload(self) -> P.PayloadMode:
        """The requested payload if the link's MTU carries it, rate quantities if only they fit. An MTU of
        23 may also mean "not reported" (bleak on BlueZ): then the notifications' lengths decide."""
        if self.too_small:
            raise LinkTooSmall(self.too_small)
        if self.mtu <= P.DEFAULT_ATT_MTU:
            return self.mode
        mode = P.payload_for_mtu(self.wanted, self.mtu)
        if mode is None:
            self.too_small = self._too_small_text(self.mtu - P.ATT_HEADER_BYTES)
            raise LinkTooSmall(self.too_small)
        if mode is not self.mode:
            self.on_event(self, self._fallback_text(f"ATT MTU {self.mtu}", mode), True)
        return mode

    async def start(self) -> None:
        """Notifications on the payload's characteristic first, then the start command (3.8); a DOT keeps
        measuring while its link is down (manual XD0502P 3.3.6), so after a reconnect it may already run."""
        self.mode = mode = self.choose_payload()
        assert self.client is not None
        await self.client.start_notify(P.uuid(mode.characteristic), self._on_payload)
        measuring, current = P.parse_measurement_state(await self._read(P.MEASUREMENT_CONTROL))
        if measuring and current == mode.mode_id:
            return
        if measuring:
            await self._write(P.MEASUREMENT_CONTROL, P.measurement_control(False, current))
        await self._write(P.MEASUREMENT_CONTROL, P.measurement_control(True, mode.mode_id))

    async def stop(self) -> None:
        """Stop the measurement, then the notifications (3.8)."""
        if self.client is None:
            return
        await self._write(P.MEASUREMENT_CONTROL, P.measurement_control(False, self.mode.mode_id))
        await self.client.stop_notify(P.uuid(self.mode.characteristic))

    async def reset_heading(self) -> bool:
        """Heading reset (3.6): during a measurement with orientation; 2007 says whether it took."""
        await self._write(P.HEADING_CONTROL, P.HEADING_RESET)
        return (await self._read(P.HEADING_STATUS))[:1] == b"\x01"

    def _on_payload(self, _characteristic: object, data: bytearray) -> None:
        arrival_us = self.clock.now_us()
        wall_ns = time.time_ns()
        perf_ns = time.perf_counter_ns()
        self.last_notification_us = arrival_us
        self.notifications += 1
        try:
            if self.mode is P.CUSTOM_MODE_5:
                t_us, quat, acc, gyr = P.decode_custom5(data)
            else:
                t_us, acc, gyr = P.decode_rate(data)
                quat = None
        except P.Truncated:
            self._truncated(len(data))
            return
        self._short_run = 0
        self._good_this_link += 1
        self.on_sample(self, t_us, arrival_us, wall_ns, perf_ns, quat, acc, gyr)

    def _truncated(self, length: int) -> None:
        """Notifications cut short: the link's MTU is smaller than the payload (no MTU exchange)."""
        self.truncated += 1
        self._short_run += 1
        if self._good_this_link or self._short_run < self.settings.truncated_limit or self.too_small:
            return
        fits = P.payload_for_mtu(self.wanted, length + P.ATT_HEADER_BYTES)
        if fits is not None and fits is not self.mode:
            self.on_event(self, self._fallback_text(f"notifications cut to {length} bytes", fits), True)
            self.mode = fits
        else:
            self.too_small = self._too_small_text(length)
        self.trouble.set()

    def _fallback_text(self, why: str, mode: P.PayloadMode) -> str:
        return (
            f"{why}: streams {mode.name} ({mode.size_bytes} bytes: acc and gyr, no orientation) instead of "
            f"{self.wanted.name} ({self.wanted.size_bytes} bytes)"
        )

    def _too_small_text(self, payload_bytes: int) -> str:
        return (
            f"the link carries {payload_bytes}-byte notifications (ATT MTU {payload_bytes + 3}): no DOT "
            f"payload with acc and gyr fits ({P.RATE_QUANTITIES.name} needs {P.RATE_QUANTITIES.size_bytes}); "
            "the host's Bluetooth stack did not exchange a larger MTU"
        )

    # --------------------------------------------------------------------------------- notifications

    def _on_report(self, _characteristic: object, data: bytearray) -> None:
        try:
            report = P.parse_device_report(data)
        except P.ProtocolError:
            return
        if report.kind == "power_off":
            self.powered_off = True
            self.on_event(self, "power-off report (button held, power-off command, or battery < 2 %)", True)
        elif report.kind == "button":
            self.on_event(self, f"button: {report.clicks} click(s)", False)
        elif report.kind == "power_saving":
            self.on_event(self, "entered power saving", True)

    def _on_battery(self, _characteristic: object, data: bytearray) -> None:
        try:
            self._set_battery(P.parse_battery(data))
        except P.ProtocolError:
            pass  # a malformed battery notification: the last level stands

    def _set_battery(self, battery: tuple[int, bool]) -> None:
        self.battery = battery
        low = battery[0] <= self.settings.low_battery_percent and not battery[1]
        if low and not self.low_battery:
            self.on_event(self, f"battery low: {battery[0]} %", True)
        self.low_battery = low

    def _on_message(self, _characteristic: object, data: bytearray) -> None:
        self._messages.put_nowait(bytes(data))

    # ------------------------------------------------------------------------------------------- GATT

    async def _read(self, characteristic: int) -> bytearray:
        if self.client is None:
            raise LinkError("not connected")
        return await asyncio.wait_for(
            self.client.read_gatt_char(P.uuid(characteristic)), self.settings.gatt_timeout_s
        )

    async def _write(self, characteristic: int, data: bytes) -> None:
        if self.client is None:
            raise LinkError("not connected")
        await asyncio.wait_for(
            self.client.write_gatt_char(P.uuid(characteristic), data, response=True),
            self.settings.gatt_timeout_s,
        )
