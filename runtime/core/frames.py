"""Frames for viewers: the project's NED positions and compass headings in ENU, and as latitude/longitude.

The project's frame is NED (x north, y east, z down, metres from the flight's origin) with the heading
clockwise from north. Viewers such as Foxglove's 3D panel and map work in ENU (x east, y north, z up) with
yaw counter-clockwise from east. Quaternions are (x, y, z, w), Foxglove's order. Latitude/longitude from a
geodetic origin use a flat earth (the equatorial radius): within a few km of the origin that is off by
less than the GNSS fixes themselves (checked on the straight-line flights: 3-4 cm RMS).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from quadnet.runtime.core.errors import QuadnetError

EARTH_RADIUS_M = 6_378_137.0
# The rotation taking ENU axes to NED axes (x and y swapped, z flipped), as the pose of a frame "ned" in a
# frame "enu": a half turn about the diagonal (x + y) / sqrt(2).
NED_IN_ENU_QUATERNION = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)


def ned_to_enu(north: float, east: float, down: float) -> tuple[float, float, float]:
    return east, north, -down


def enu_to_ned(east: float, north: float, up: float) -> tuple[float, float, float]:
    return north, east, -up


def heading_to_enu_quaternion(heading_deg: float) -> tuple[float, float, float, float]:
    """A compass heading (clockwise from north) as the ENU rotation of a body whose x axis points along
    it: yaw = 90 deg - heading about +z (up)."""
    half = math.radians(90.0 - heading_deg) / 2
    return 0.0, 0.0, math.sin(half), math.cos(half)


def enu_quaternion_to_heading(x: float, y: float, z: float, w: float) -> float:
    """The heading of an ENU body rotation (its yaw; the inverse of ``heading_to_enu_quaternion``), in
    [0, 360)."""
    yaw_deg = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    return (90.0 - yaw_deg) % 360.0


@dataclass(frozen=True)
class GeodeticOrigin:
    """Where the NED origin is on the earth: degrees, degrees, metres above mean sea level."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float = 0.0

    def __post_init__(self) -> None:
        values = (self.latitude_deg, self.longitude_deg, self.altitude_m)
        if not all(math.isfinite(v) for v in values):
            raise QuadnetError(f"geodetic origin must be finite numbers, got {values}")
        if not (-89.0 <= self.latitude_deg <= 89.0 and -180.0 <= self.longitude_deg <= 180.0):
            raise QuadnetError(
                f"geodetic origin latitude must be within +-89 deg and longitude +-180 deg, got "
                f"{self.latitude_deg}, {self.longitude_deg}"
            )

    @classmethod
    def parse(cls, text: str) -> GeodeticOrigin:
        """``LAT,LON`` or ``LAT,LON,ALT`` (degrees, degrees, metres)."""
        parts = text.split(",")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if len(values) not in (2, 3):
            raise QuadnetError(f"origin {text!r} must be LAT,LON[,ALT] in degrees and metres")
        return cls(*values)

    @classmethod
    def from_fix(
        cls,
        latitude_deg: float,
        longitude_deg: float,
        altitude_m: float,
        north: float,
        east: float,
        down: float,
    ) -> GeodeticOrigin:
        """The origin of a NED frame in which a fix at (lat, lon, alt) sits at (north, east, down)."""
        lat0 = latitude_deg - math.degrees(north / EARTH_RADIUS_M)
        lon0 = longitude_deg - math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return cls(lat0, lon0, altitude_m + down)

    def to_geodetic(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        """(latitude deg, longitude deg, altitude m) of a NED point."""
        lat = self.latitude_deg + math.degrees(north / EARTH_RADIUS_M)
        lon = self.longitude_deg + math.degrees(
            east / (EARTH_RADIUS_M * math.cos(math.radians(self.latitude_deg)))
        )
        return lat, lon, self.altitude_m - down

    def as_meta(self) -> dict[str, float]:
        return {
            "latitude_deg": self.latitude_deg,
            "longitude_deg": self.longitude_deg,
            "altitude_msl_m": self.altitude_m,
        }

    @classmethod
    def from_meta(cls, value: object) -> GeodeticOrigin | None:
        """From a flight log's ``geodetic_origin`` metadata value (None when absent)."""
        if value is None:
            return None
        if not isinstance(value, dict):
            raise QuadnetError(f"flight metadata geodetic_origin must be an object, got {value!r}")
        try:
            return cls(
                float(value["latitude_deg"]),
                float(value["longitude_deg"]),
                float(value.get("altitude_msl_m", 0.0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise QuadnetError(f"flight metadata geodetic_origin {value!r} is not lat/lon/alt") from exc
