"""``runtime bridge`` settings: frozen dataclasses, units in the names, one ``DEFAULTS``, validated once."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from quadnet.runtime.bridge.protocol import FILTER_PROFILES, LIVE_RATES_HZ, PAYLOADS, mac_octets
from quadnet.runtime.bridge.timebase import TimeBaseSettings
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.manifest import TRAJECTORIES
from quadnet.runtime.edge.settings import TrackerSettings, ZenohSettings

SYNC_MODES = ("auto", "on", "off")
MAX_SENSORS = 8  # the runtime accepts IMU ids 1..8 (quadnet.runtime.edge.settings.TrackerSettings.max_imus)


@dataclass(frozen=True)
class SensorSpec:
    imu_id: int
    address: str  # the MAC (Linux/BlueZ); bleak's device identifier elsewhere


def parse_sensor(text: str) -> SensorSpec:
    """``K=MAC`` (``--sensor 1=D4:22:CD:00:3E:BC``)."""
    k, sep, address = text.partition("=")
    if not sep or not k.strip().isdigit() or not address.strip():
        raise QuadnetError(f"--sensor {text!r}: expected K=MAC, e.g. 1=D4:22:CD:00:3E:BC")
    address = address.strip().upper()
    mac_octets(address)
    return SensorSpec(int(k), address)


@dataclass(frozen=True)
class BridgeSettings:
    drone_id: str = "drone1"
    sensors: tuple[SensorSpec, ...] = ()
    payload: str = "custom5"
    rate_hz: int = 60
    sync: str = "auto"  # auto: sync unless every sensor reports synced; on: always; off: never
    filter_profile: str = "general"
    heading_reset: bool = False
    record: Path | None = None
    trajectory: str = "horizontal"  # written into the recording, for `runtime --replay`
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    # A streaming sensor silent this long is reconnected (in the background; the others go on).
    silence_s: float = 1.0
    # The BLE connect: finding the advertising sensor, then bleak-retry-connector's attempts.
    scan_timeout_s: float = 10.0
    connect_attempts: int = 4
    # At the start the sensors come up side by side; once one is up and none has finished coming up (or
    # failing) for this long, those up are started and the others join when they come.
    startup_settle_s: float = 3.0
    # Between reconnection attempts of one sensor: doubling from the first to the last.
    reconnect_backoff_s: tuple[float, float] = (0.5, 5.0)
    # Synchronisation (XD0506P 5.3.5): reconnect this long after StartSync (the sync takes ~12 s), and give
    # up on a sensor that has not reconnected this long after.
    sync_wait_s: float = 14.0
    sync_give_up_s: float = 48.0
    message_timeout_s: float = 3.0  # a 7003 answer (sync status, stop sync)
    gatt_timeout_s: float = 5.0  # one read or write
    status_period_s: float = 1.0
    low_battery_percent: int = 10
    # A sensor whose first notifications all arrive shorter than the payload: the link's MTU is too small.
    truncated_limit: int = 3
    timebase: TimeBaseSettings = field(default_factory=TimeBaseSettings)
    # The samples go out in ImuBatch messages (quadnet.runtime.core.batches: a batch ends this long after its
    # first sample's arrival, at 8 samples, and right after an epoch's last two grid times); True: one
    # ImuSample per notification.
    single_samples: bool = False
    batch_max_age_s: float = 0.05

    def __post_init__(self) -> None:
        TrackerSettings(drone_id=self.drone_id)  # the runtime's rules for a drone id
        if not (math.isfinite(self.batch_max_age_s) and 0 < self.batch_max_age_s <= 1):
            raise QuadnetError(f"--batch-ms must be within 0..1000 ms, got {self.batch_max_age_s * 1e3:g}")
        ids = [s.imu_id for s in self.sensors]
        if len(set(ids)) != len(ids) or not all(1 <= k <= MAX_SENSORS for k in ids):
            raise QuadnetError(f"--sensor ids must be distinct and within 1..{MAX_SENSORS}, got {ids}")
        addresses = [s.address for s in self.sensors]
        if len(set(addresses)) != len(addresses):
            raise QuadnetError(f"two --sensor entries name the same sensor: {addresses}")
        if self.payload not in PAYLOADS:
            raise QuadnetError(f"--payload must be one of {', '.join(PAYLOADS)}, got {self.payload!r}")
        if self.rate_hz not in LIVE_RATES_HZ:
            raise QuadnetError(f"--rate {self.rate_hz}: a DOT streams live at {LIVE_RATES_HZ} Hz")
        if self.sync not in SYNC_MODES:
            raise QuadnetError(f"--sync must be one of {', '.join(SYNC_MODES)}, got {self.sync!r}")
        if self.filter_profile not in FILTER_PROFILES:
            raise QuadnetError(f"--filter must be one of {', '.join(FILTER_PROFILES)}")
        if self.trajectory not in TRAJECTORIES:
            raise QuadnetError(f"--trajectory must be one of {', '.join(TRAJECTORIES)}")
        for name in (
            "silence_s",
            "scan_timeout_s",
            "sync_wait_s",
            "sync_give_up_s",
            "status_period_s",
            "startup_settle_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise QuadnetError(f"{name} must be a positive number of seconds, got {value}")
        if self.sync_give_up_s < self.sync_wait_s:
            raise QuadnetError("sync_give_up_s must not be shorter than sync_wait_s")
        if self.connect_attempts < 1 or self.truncated_limit < 1:
            raise QuadnetError("connect_attempts and truncated_limit must be >= 1")
        if not 0 < self.reconnect_backoff_s[0] <= self.reconnect_backoff_s[1]:
            raise QuadnetError("reconnect_backoff_s must be (first, last) with 0 < first <= last")


DEFAULTS = BridgeSettings()
