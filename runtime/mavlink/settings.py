"""``runtime mavlink`` settings: frozen dataclasses, units in the names, one ``DEFAULTS``, validated once."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.frames import GeodeticOrigin
from quadnet.runtime.edge.settings import TrackerSettings, ZenohSettings

OUTPUTS = ("odometry", "vision")
# MAV_ESTIMATOR_TYPE names PX4 routes into its external-vision fusion (mavlink_receiver: VISION, VIO and
# UNKNOWN), and the others a user may want to name.
ESTIMATOR_TYPES = {"unknown": 0, "naive": 1, "vision": 2, "vio": 3, "gps": 4, "gps_ins": 5, "mocap": 6}


@dataclass(frozen=True)
class FixLimits:
    """What a GNSS message from the autopilot must satisfy to become a fix (the rest is counted)."""

    # GPS_FIX_TYPE 3 (3D) and better (DGPS, RTK float/fixed, static, PPP: 4..8) are published.
    min_fix_type: int = 3
    max_fix_type: int = 8
    # MSL altitude a receiver may report (mm in the message): below the Dead Sea to above any multirotor.
    altitude_range_m: tuple[float, float] = (-500.0, 12_000.0)
    # A fix this far from home is no fix of this flight (the runtime's own bound on a truth position).
    max_distance_m: float = 100_000.0
    # Accuracies past this are no accuracy (h_acc/v_acc are uint32 mm: 4294 km at most).
    max_sigma_m: float = 1000.0
    # HDOP/VDOP -> 1-sigma when h_acc/v_acc are not reported: the user equivalent range error (SPS GPS,
    # single frequency: about 5 m); per horizontal axis HDOP * UERE / sqrt(2).
    uere_m: float = 5.0
    # An older time_usec than the receiver's last is out of order, unless it is this much older (the
    # autopilot rebooted: its clock restarted), which starts the receiver's clock anew.
    clock_restart_s: float = 10.0
    # GPS2_RAW is published only while GPS_RAW_INT has given no 3D fix for this long (one fix stream:
    # two receivers a few cm apart would make the position jitter between them).
    failover_s: float = 1.5


@dataclass(frozen=True)
class EstimateLimits:
    """What a PositionEstimate from Zenoh must satisfy to be sent to the autopilot."""

    max_payload_bytes: int = 4096
    max_position_m: float = 100_000.0
    # An estimate whose window ended this long ago is history, not a position (the autopilot's EKF keeps
    # a delay buffer of a few hundred ms at most).
    max_age_s: float = 2.0
    # Estimates waiting for the loop (it sends each at once; this only bounds a stalled loop's memory).
    queue: int = 64


@dataclass(frozen=True)
class MavlinkSettings:
    drone_id: str = "drone1"
    # pymavlink's connection strings: udpin:HOST:PORT, udpout:HOST:PORT, udp: (= udpin), tcp:HOST:PORT,
    # tcpin:HOST:PORT, or a serial device DEVICE[,BAUD].
    connection: str = "udpin:0.0.0.0:14540"
    baud: int = 921_600
    # This process on the MAVLink network: the drone's system id, a companion component
    # (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY = 197).
    system_id: int = 1
    component_id: int = 197
    # The autopilot served: 0 = the first flight controller whose heartbeat arrives (then locked).
    target_system: int = 0
    target_component: int = 1
    output: str = "odometry"
    estimator_type: str = "vio"
    heartbeat_period_s: float = 1.0
    # Poses sent per second: each epoch's as it arrives, and between epochs the last one moved on by its
    # velocity (odometry.Propagator), because the autopilots fuse no slower stream; 0: the epochs only.
    rate_hz: float = 10.0
    # The autopilot silent this long: link lost (a stream link is reopened).
    link_timeout_s: float = 3.0
    # Reopening a link that failed: doubling from the first to the last.
    reconnect_backoff_s: tuple[float, float] = (0.25, 2.0)
    # Ask the autopilot for GPS_RAW_INT at this rate when its heartbeat appears
    # (MAV_CMD_SET_MESSAGE_INTERVAL); 0: leave its streams as configured.
    gps_rate_hz: float = 5.0
    # ArduPilot: switch the EKF source set (MAV_CMD_SET_EKF_SOURCE_SET) to 2 when the estimates turn to
    # dead reckoning and back to 1 when they are on GNSS again.
    source_switch: bool = False
    # ODOMETRY.quality = 100 * reference / horizontal 1-sigma (100 at or under it, at least 1).
    quality_reference_m: float = 1.0
    # An ATTITUDE older than this is not the drone's attitude (fixes' roll/pitch/heading, vision output).
    attitude_fresh_s: float = 1.0
    status_period_s: float = 1.0
    home: GeodeticOrigin | None = None
    fixes: FixLimits = field(default_factory=FixLimits)
    estimates: EstimateLimits = field(default_factory=EstimateLimits)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)

    def __post_init__(self) -> None:
        TrackerSettings(drone_id=self.drone_id)  # the runtime's rules for a drone id
        if not self.connection.strip():
            raise QuadnetError("--connection is empty; e.g. udpin:0.0.0.0:14540 or /dev/ttyACM0,921600")
        for name, value in (("--system-id", self.system_id), ("--component-id", self.component_id)):
            if not 1 <= value <= 255:
                raise QuadnetError(f"{name} must be within 1..255, got {value}")
        if not 0 <= self.target_system <= 255 or not 0 <= self.target_component <= 255:
            raise QuadnetError(
                f"--target-system/--target-component must be within 0..255, got "
                f"{self.target_system}/{self.target_component}"
            )
        if self.output not in OUTPUTS:
            raise QuadnetError(f"--output must be one of {', '.join(OUTPUTS)}, got {self.output!r}")
        if self.estimator_type not in ESTIMATOR_TYPES:
            raise QuadnetError(
                f"--estimator-type must be one of {', '.join(ESTIMATOR_TYPES)}, got {self.estimator_type!r}"
            )
        positive = {
            "--heartbeat-s": self.heartbeat_period_s,
            "--link-timeout-s": self.link_timeout_s,
            "quality_reference_m": self.quality_reference_m,
            "status_period_s": self.status_period_s,
            "attitude_fresh_s": self.attitude_fresh_s,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise QuadnetError(f"{name} must be a positive number of seconds, got {value}")
        if not (math.isfinite(self.gps_rate_hz) and 0 <= self.gps_rate_hz <= 50):
            raise QuadnetError(f"--gps-rate-hz must be within 0..50 (0: leave it), got {self.gps_rate_hz}")
        if not (math.isfinite(self.rate_hz) and 0 <= self.rate_hz <= 50):
            raise QuadnetError(f"--rate-hz must be within 0..50 (0: one per epoch), got {self.rate_hz}")
        if not 50 <= self.baud <= 10_000_000:
            raise QuadnetError(f"--baud {self.baud} is no serial rate")


DEFAULTS = MavlinkSettings()
