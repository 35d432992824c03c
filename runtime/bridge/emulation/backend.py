"""bleak backends on a bumble central: code written against bleak's public API talks to the fake DOTs.

    BleakClient(device, disconnected_callback=cb, backend=BumbleBleakClient, bumble_central=central)
    BleakScanner.find_device_by_address(mac, 5.0, backend=BumbleBleakScanner, bumble_central=central)
    establish_connection(BleakClient, device, "imu1", backend=BumbleBleakClient, bumble_central=central)

Errors come out as a BlueZ central would give them: ``BleakError`` (a second connect while one is pending
is BlueZ's ``org.bluez.Error.InProgress``, which the bridge's one-connect-at-a-time lock must avoid) and
``TimeoutError``. Worked around in bumble 0.0.236 (pinned): two overlapping ``Device.connect`` calls corrupt
the central, and its emulated controller ignores LE Create Connection Cancel, which would leave a
pending connection blocking every later one.
"""

from __future__ import annotations

import asyncio
from typing import Any

from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import AdvertisementData, BaseBleakScanner
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakError
from bumble.controller import Controller
from bumble.core import AdvertisingData, InvalidStateError
from bumble.core import TimeoutError as BumbleTimeoutError
from bumble.device import Device, Peer
from bumble.gatt import Characteristic
from bumble.hci import Address
from bumble.host import Host
from bumble.transport.common import AsyncPipeSink

_PROPERTIES = {
    Characteristic.Properties.READ: "read",
    Characteristic.Properties.WRITE: "write",
    Characteristic.Properties.WRITE_WITHOUT_RESPONSE: "write-without-response",
    Characteristic.Properties.NOTIFY: "notify",
    Characteristic.Properties.INDICATE: "indicate",
}
_PLATFORM_ONLY = ("bluez", "winrt", "services", "_is_retry_client", "pair")


def make_device(link: object, name: str, address: str) -> Device:
    """One bumble device with its own emulated controller on ``link`` (each fake and the central)."""
    controller = Controller(name, link=link, public_address=address)
    device = Device(name=name, address=Address(address), host=Host(controller, AsyncPipeSink(controller)))
    device.emulated_controller = controller  # type: ignore[attr-defined]
    return device


def address_text(address: Address) -> str:
    return address.to_string(with_type_qualifier=False)


class BumbleBleakClient(BaseBleakClient):
    """kwargs: ``bumble_central`` (the central's Device); ``connect_faults``: a dict shared with the test,
    {address: n}: the next n connects to that address fail as BlueZ's transient abort does;
    ``notify_faults``, the same for start_notify: the link drops during the call, which then raises
    ``asyncio.CancelledError`` (bleak cancels the pending call of a link that goes away)."""

    def __init__(
        self,
        address_or_ble_device: BLEDevice | str,
        *,
        bumble_central: Device,
        connect_faults: dict[str, int] | None = None,
        notify_faults: dict[str, int] | None = None,
        mtu: int = 247,
        **kwargs: Any,
    ) -> None:
        for name in _PLATFORM_ONLY:
            kwargs.pop(name, None)
        super().__init__(
            address_or_ble_device,
            disconnected_callback=kwargs.pop("disconnected_callback", None),
            timeout=kwargs.pop("timeout", 10.0),
        )
        self._central = bumble_central
        self._want_mtu = mtu
        self._connect_faults = connect_faults if connect_faults is not None else {}
        self._notify_faults = notify_faults if notify_faults is not None else {}
        self._connection: Any = None
        self._peer: Peer | None = None
        self._characteristics: dict[int, Any] = {}
        self._mtu = 23

    @property
    def name(self) -> str:
        return self.address

    @property
    def mtu_size(self) -> int:
        return self._mtu

    @property
    def is_connected(self) -> bool:
        return self._connection is not None

    async def connect(self, pair: bool = False, **kwargs: Any) -> None:
        timeout = kwargs.get("timeout", self._timeout)
        if self._connect_faults.get(self.address, 0) > 0:
            self._connect_faults[self.address] -= 1
            await asyncio.sleep(0.01)
            raise BleakError("le-connection-abort-by-local (emulated connect fault)")
        central = self._central
        if getattr(central, "bleak_connecting", False):
            raise BleakError("[org.bluez.Error.InProgress] Operation already in progress (emulated)")
        central.bleak_connecting = True  # type: ignore[attr-defined]
        try:
            connection = await asyncio.wait_for(central.connect(Address(self.address), timeout=None), timeout)
        except InvalidStateError as exc:
            raise BleakError(f"[org.bluez.Error.InProgress] Operation already in progress ({exc})") from exc
        except (TimeoutError, BumbleTimeoutError) as exc:
            self._clear_pending()
            raise TimeoutError(f"connect to {self.address} timed out") from exc
        except asyncio.CancelledError:
            self._clear_pending()
            raise
        except Exception as exc:  # HCI errors of the emulated controller: a failed connect
            raise BleakError(f"connect failed: {exc!r}") from exc
        finally:
            central.bleak_connecting = False  # type: ignore[attr-defined]
        self._connection = connection
        connection.on("disconnection", self._on_disconnection)
        try:
            await self._discover(connection)
        except Exception as exc:  # the link dropped during the exchange or discovery
            self._connection = None
            raise BleakError(f"service discovery failed: {exc!r}") from exc

    async def _discover(self, connection: Any) -> None:
        peer = self._peer = Peer(connection)
        self._mtu = await peer.request_mtu(self._want_mtu)
        await peer.discover_services()
        services = BleakGATTServiceCollection()
        self._characteristics.clear()
        for service in peer.services:
            await service.discover_characteristics()
            bleak_service = BleakGATTService(service, service.handle, str(service.uuid).lower())
            services.add_service(bleak_service)
            for c in service.characteristics:
                props = [n for flag, n in _PROPERTIES.items() if c.properties & flag]
                services.add_characteristic(
                    BleakGATTCharacteristic(
                        c, c.handle, str(c.uuid).lower(), props, lambda: self._mtu - 3, bleak_service
                    )
                )
                self._characteristics[c.handle] = c
        self.services = services

    def _clear_pending(self) -> None:
        controller = getattr(self._central, "emulated_controller", None)
        if controller is not None:
            controller.pending_le_connection = None

    def _on_disconnection(self, _reason: int) -> None:
        self._connection = None
        if self._disconnected_callback:
            self._disconnected_callback()

    async def disconnect(self) -> None:
        connection, self._connection = self._connection, None
        if connection is not None:
            try:
                await connection.disconnect()
            except Exception:  # the link is already gone: nothing to release
                pass

    async def pair(self, *args: Any, **kwargs: Any) -> None:
        raise NotImplementedError("the fake DOTs need no pairing")

    async def unpair(self) -> None:
        raise NotImplementedError("the fake DOTs need no pairing")

    def _proxy(self, characteristic: BleakGATTCharacteristic) -> Any:
        if self._connection is None or self._peer is None:
            raise BleakError("Not connected")
        return self._characteristics[characteristic.handle]

    async def _att(self, operation: Any) -> Any:
        try:
            return await operation
        except BleakError:
            raise
        except Exception as exc:  # ATT errors, or the link gone mid-request
            raise BleakError(f"GATT operation failed: {exc!r}") from exc

    async def read_gatt_char(self, characteristic: BleakGATTCharacteristic, **kwargs: Any) -> bytearray:
        proxy = self._proxy(characteristic)
        assert self._peer is not None
        return bytearray(await self._att(self._peer.read_value(proxy)))

    async def read_gatt_descriptor(self, descriptor: Any, **kwargs: Any) -> bytearray:
        assert self._peer is not None
        return bytearray(await self._att(self._peer.read_value(descriptor.handle)))

    async def write_gatt_char(
        self, characteristic: BleakGATTCharacteristic, data: Any, response: bool
    ) -> None:
        proxy = self._proxy(characteristic)
        assert self._peer is not None
        await self._att(self._peer.write_value(proxy, bytes(data), with_response=response))

    async def write_gatt_descriptor(self, descriptor: Any, data: Any) -> None:
        assert self._peer is not None
        await self._att(self._peer.write_value(descriptor.handle, bytes(data), with_response=True))

    async def start_notify(
        self, characteristic: BleakGATTCharacteristic, callback: Any, **kwargs: Any
    ) -> None:
        proxy = self._proxy(characteristic)
        assert self._peer is not None
        if self._notify_faults.get(self.address, 0) > 0:
            self._notify_faults[self.address] -= 1
            await self.disconnect()
            raise asyncio.CancelledError()
        await self._att(self._peer.subscribe(proxy, lambda value: callback(bytearray(value))))

    async def stop_notify(self, characteristic: BleakGATTCharacteristic) -> None:
        proxy = self._proxy(characteristic)
        assert self._peer is not None
        await self._att(self._peer.unsubscribe(proxy))


class BumbleBleakScanner(BaseBleakScanner):
    """``BleakScanner(..., backend=BumbleBleakScanner, bumble_central=central)``. The emulated controller
    reports every advertisement at -50 dBm."""

    def __init__(
        self,
        detection_callback: Any,
        service_uuids: Any,
        scanning_mode: str = "active",
        *,
        bumble_central: Device,
        **kwargs: Any,
    ) -> None:
        super().__init__(detection_callback, service_uuids)
        self._central = bumble_central
        self._active = scanning_mode != "passive"

    async def start(self) -> None:
        # Several scanners at once share the central's one scan, as BlueZ's discovery sessions share the
        # adapter's (one's stop must not end another's).
        self.seen_devices = {}
        central = self._central
        central.on("advertisement", self._on_advertisement)
        central.bleak_scanners = getattr(central, "bleak_scanners", 0) + 1  # type: ignore[attr-defined]
        if central.bleak_scanners == 1:
            await central.start_scanning(active=self._active, filter_duplicates=False)

    async def stop(self) -> None:
        central = self._central
        central.remove_listener("advertisement", self._on_advertisement)
        central.bleak_scanners -= 1  # type: ignore[attr-defined]
        if central.bleak_scanners == 0:
            await central.stop_scanning()

    def _on_advertisement(self, advertisement: Any) -> None:
        name, manufacturer, tx_power = None, {}, None
        for kind, value in advertisement.data.ad_structures:
            value = bytes(value)
            if kind in (AdvertisingData.COMPLETE_LOCAL_NAME, AdvertisingData.SHORTENED_LOCAL_NAME):
                name = value.decode("utf-8", "replace")
            elif kind == AdvertisingData.MANUFACTURER_SPECIFIC_DATA and len(value) >= 2:
                manufacturer[int.from_bytes(value[:2], "little")] = value[2:]
            elif kind == AdvertisingData.TX_POWER_LEVEL and value:
                tx_power = int.from_bytes(value[:1], "little", signed=True)
        data = AdvertisementData(name, manufacturer, {}, [], tx_power, advertisement.rssi, (advertisement,))
        if not self.is_allowed_uuid(data.service_uuids):
            return
        address = address_text(advertisement.address)
        device = self.create_or_update_device(address, address, name, {"bumble": advertisement}, data)
        self.call_detection_callbacks(device, data)
