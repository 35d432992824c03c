"""The home point and local NED, on the WGS84 ellipsoid (pymap3d: exact ECEF transforms, no flat earth).

A fix's NED is its offset from home in the local tangent frame at home, through ECEF both ways, so it is
exact to float64 rounding at any distance (a flat-earth approximation is 1 m off at 4 km). Heights are the
receiver's MSL altitude, used as the ellipsoidal height on both ends: the geoid undulation is a constant
over a flight's few km, and cancels to a few mm.
"""

from __future__ import annotations

import pymap3d

from quadnet.runtime.core.frames import GeodeticOrigin


def ned_of(
    origin: GeodeticOrigin, latitude_deg: float, longitude_deg: float, altitude_m: float
) -> tuple[float, float, float]:
    n, e, d = pymap3d.geodetic2ned(
        latitude_deg, longitude_deg, altitude_m, origin.latitude_deg, origin.longitude_deg, origin.altitude_m
    )
    return float(n), float(e), float(d)


def geodetic_of(
    origin: GeodeticOrigin, north_m: float, east_m: float, down_m: float
) -> tuple[float, float, float]:
    """Latitude, longitude (deg) and altitude (m) of a NED offset from ``origin`` (the emulated autopilot's
    GNSS, from a flight's NED truth)."""
    lat, lon, alt = pymap3d.ned2geodetic(
        north_m, east_m, down_m, origin.latitude_deg, origin.longitude_deg, origin.altitude_m
    )
    return float(lat), float(lon), float(alt)
