"""quadnet.runtime.core.frames: NED <-> ENU, compass heading -> ENU quaternion, NED <-> latitude/longitude."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.frames import (
    NED_IN_ENU_QUATERNION,
    GeodeticOrigin,
    enu_quaternion_to_heading,
    enu_to_ned,
    heading_to_enu_quaternion,
    ned_to_enu,
)
from quadnet.runtime.flightlog import read_flight, read_flight_meta

ROOT = Path(__file__).resolve().parents[1]
finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)


def rotate(q: tuple[float, float, float, float], v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion q = (x, y, z, w)."""
    x, y, z, w = q
    u = np.array([x, y, z])
    return 2 * u.dot(v) * u + (w * w - u.dot(u)) * v + 2 * w * np.cross(u, v)


@given(finite, finite, finite)
def test_ned_enu_round_trip(n: float, e: float, d: float) -> None:
    assert ned_to_enu(n, e, d) == (e, n, -d)
    assert enu_to_ned(*ned_to_enu(n, e, d)) == (n, e, d)


def test_the_ned_frame_in_enu_maps_the_axes() -> None:
    """The enu -> ned FrameTransform's rotation takes NED vectors to their ENU coordinates."""
    for ned in ([1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [3.0, -2.0, 5.0]):
        np.testing.assert_allclose(rotate(NED_IN_ENU_QUATERNION, np.array(ned)), ned_to_enu(*ned), atol=1e-12)


@pytest.mark.parametrize(
    ("heading_deg", "enu_forward"),
    [
        (0.0, (0, 1, 0)),
        (90.0, (1, 0, 0)),
        (180.0, (0, -1, 0)),
        (270.0, (-1, 0, 0)),
        (45.0, (0.7071, 0.7071, 0)),
    ],
)
def test_a_heading_points_the_body_x_axis(heading_deg: float, enu_forward: tuple[float, ...]) -> None:
    q = heading_to_enu_quaternion(heading_deg)
    assert math.isclose(sum(c * c for c in q), 1.0)
    np.testing.assert_allclose(rotate(q, np.array([1.0, 0, 0])), enu_forward, atol=1e-4)


@given(st.floats(min_value=-720, max_value=720, allow_nan=False))
def test_heading_round_trip(heading_deg: float) -> None:
    back = enu_quaternion_to_heading(*heading_to_enu_quaternion(heading_deg))
    assert abs((back - heading_deg + 180) % 360 - 180) < 1e-9


def test_geodetic_origin_of_a_straight_flight_places_every_fix() -> None:
    """The imported origin of a straight-line flight, and its truth N/E/D, give back each fix's own
    latitude/longitude/altitude to a few cm (the flat earth is fine over 100 m)."""
    path = ROOT / "data" / "flights" / "straight" / "path_01.mcap"
    origin = GeodeticOrigin.from_meta(read_flight_meta(path)["geodetic_origin"])
    assert origin is not None
    truth = read_flight(path).truth
    assert truth is not None
    lat, lon, alt = np.array(
        [
            origin.to_geodetic(n, e, d)
            for n, e, d in zip(truth.north_m, truth.east_m, truth.down_m, strict=True)
        ]
    ).T
    r = 6_378_137.0
    north_err = np.radians(lat - truth.latitude_deg) * r
    east_err = np.radians(lon - truth.longitude_deg) * r * math.cos(math.radians(origin.latitude_deg))
    assert np.sqrt(np.mean(north_err**2 + east_err**2)) < 0.1
    np.testing.assert_allclose(alt, truth.altitude_msl_m, atol=1e-3)
    back = GeodeticOrigin.from_fix(
        lat[50], lon[50], alt[50], truth.north_m[50], truth.east_m[50], truth.down_m[50]
    )
    assert back.latitude_deg == pytest.approx(origin.latitude_deg, abs=1e-9)
    assert back.longitude_deg == pytest.approx(origin.longitude_deg, abs=1e-9)


def test_origin_parsing() -> None:
    assert GeodeticOrigin.parse("32.1,34.8") == GeodeticOrigin(32.1, 34.8, 0.0)
    assert GeodeticOrigin.parse("32.1,34.8,12.5").altitude_m == 12.5
    for bad in ("32.1", "a,b", "32,34,1,2", "95,10", "10,200", "nan,1"):
        with pytest.raises(QuadnetError, match="origin"):
            GeodeticOrigin.parse(bad)
    assert GeodeticOrigin.from_meta(None) is None
    with pytest.raises(QuadnetError, match="geodetic_origin"):
        GeodeticOrigin.from_meta({"latitude_deg": 1.0})
