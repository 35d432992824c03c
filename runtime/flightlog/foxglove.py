"""Foxglove's well-known schemas beside the contract's messages: what Foxglove's 3D panel and map draw.

From each ``truth`` fix and each ``position`` estimate (``derive``), extra messages on ``foxglove/...``
topics (``foxglove_schemas_protobuf``; the project's readers and replays never read these topics):

    foxglove/frames             foxglove.FrameTransform  enu -> ned (the NED/ENU rotation, once a second),
                                                          enu -> truth and enu -> estimate (each fix/epoch)
    foxglove/truth_pose         foxglove.PoseInFrame     frame enu, the true position, heading as yaw
    foxglove/truth_path         foxglove.PosesInFrame    frame enu, the true track so far (a pose a second)
    foxglove/truth_location     foxglove.LocationFix     the fix's own lat/lon, else from the origin
    foxglove/estimate_pose      foxglove.PoseInFrame     the same for the runtime's estimate
    foxglove/estimate_path      foxglove.PosesInFrame
    foxglove/estimate_location  foxglove.LocationFix     only where a geodetic origin is known; with the
                                                          position's covariance (ENU, m^2) and its type
    foxglove/estimate_uncertainty  foxglove.SceneUpdate  the position's 1-sigma: a flat ellipse (line loop)
                                                          in the east-north plane and the 1-sigma ellipsoid
    foxglove/log                foxglove.Log             the drone's status without an estimate, a degraded
                                                          estimate (each time its status changes), and
                                                          the drops by reason as they grow

Frames: ``enu`` (x east, y north, z up) and ``ned`` (x north, y east, z down) share the flight's origin;
``truth`` and ``estimate`` are bodies with x along the heading and z up (heading only: the estimate has no
roll or pitch). Positions are converted by ``quadnet.runtime.core.frames``. Each message's ``timestamp`` is
its log time (Foxglove looks transforms up by it, on the timeline's clock); the MCAP publish time is the
source message's own time. A path is at most ``path_max_poses`` poses (the latest), so that a long run does
not grow each message without bound.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp

from quadnet.runtime.core.frames import (
    NED_IN_ENU_QUATERNION,
    GeodeticOrigin,
    heading_to_enu_quaternion,
    ned_to_enu,
)
from quadnet.runtime.core.topics import POSITION_TOPIC, STATUS_TOPIC, TRUTH_TOPIC, VIEWER_TOPIC_PREFIX

FOXGLOVE_PREFIX = VIEWER_TOPIC_PREFIX
FRAMES_TOPIC = "foxglove/frames"
ENU_FRAME = "enu"
NED_FRAME = "ned"
PATH_PERIOD_NS = 1_000_000_000
PATH_MAX_POSES = 600
UNCERTAINTY_TOPIC = "foxglove/estimate_uncertainty"
LOG_TOPIC = "foxglove/log"
LOG_NAME = "quadnet-runtime"
ELLIPSE_POINTS = 48
ESTIMATE_COLOR = (1.0, 0.498, 0.055)  # the layout's estimate orange (#ff7f0e)
_NOTHING: tuple[tuple[str, Message], ...] = ()


def is_foxglove_topic(topic: str) -> bool:
    return topic.startswith(FOXGLOVE_PREFIX)


class _Track:
    """One trajectory's topics (``truth`` or ``estimate``)."""

    def __init__(self, name: str, path_max_poses: int) -> None:
        self.frame = name
        self.pose_topic = f"{FOXGLOVE_PREFIX}{name}_pose"
        self.path_topic = f"{FOXGLOVE_PREFIX}{name}_path"
        self.location_topic = f"{FOXGLOVE_PREFIX}{name}_location"
        self.path: list[Pose] = []
        self.path_max = path_max_poses
        self.last_path_ns: int | None = None

    def messages(
        self,
        ned: tuple[float, float, float],
        heading_deg: float,
        log_time_ns: int,
        own_time_ns: int,
        geodetic: tuple[float, float, float] | None,
        covariance: tuple[list[float], int] | None = None,
    ) -> list[tuple[str, Message]]:
        stamp = _timestamp(log_time_ns)
        east, north, up = ned_to_enu(*ned)
        qx, qy, qz, qw = heading_to_enu_quaternion(heading_deg)
        position = Vector3(x=east, y=north, z=up)
        rotation = Quaternion(x=qx, y=qy, z=qz, w=qw)
        pose = Pose(position=position, orientation=rotation)
        out: list[tuple[str, Message]] = [
            (
                FRAMES_TOPIC,
                FrameTransform(
                    timestamp=stamp,
                    parent_frame_id=ENU_FRAME,
                    child_frame_id=self.frame,
                    translation=position,
                    rotation=rotation,
                ),
            ),
            (self.pose_topic, PoseInFrame(timestamp=stamp, frame_id=ENU_FRAME, pose=pose)),
        ]
        if self.last_path_ns is None or own_time_ns - self.last_path_ns >= PATH_PERIOD_NS * 0.95:
            self.last_path_ns = own_time_ns
            self.path.append(pose)
            if len(self.path) > self.path_max:
                del self.path[0]
            out.append((self.path_topic, PosesInFrame(timestamp=stamp, frame_id=ENU_FRAME, poses=self.path)))
        if geodetic is not None:
            lat, lon, alt = geodetic
            fix = LocationFix(timestamp=stamp, frame_id=self.frame, latitude=lat, longitude=lon, altitude=alt)
            if covariance is not None:
                fix.position_covariance.extend(covariance[0])
                fix.position_covariance_type = covariance[1]  # type: ignore[assignment]
            out.append((self.location_topic, fix))
        return out


class FoxgloveTopics:
    """Derives the ``foxglove/...`` messages of a run or a flight, in the order they are written."""

    def __init__(self, origin: GeodeticOrigin | None = None, path_max_poses: int = PATH_MAX_POSES) -> None:
        self.origin = origin
        self.truth = _Track("truth", path_max_poses)
        self.estimate = _Track("estimate", path_max_poses)
        self._last_static_ns: int | None = None
        self._last_status: str | None = None  # the estimate's, for a Log line when it changes
        self._dropped: dict[str, int] = {}  # the drops by reason the last Log said

    def topics(self) -> list[tuple[str, type]]:
        """Every topic ``derive`` writes (with this origin), and its message type."""
        out: list[tuple[str, type]] = [(FRAMES_TOPIC, FrameTransform)]
        for track in (self.truth, self.estimate):
            out += [(track.pose_topic, PoseInFrame), (track.path_topic, PosesInFrame)]
            if track is self.truth or self.origin is not None:
                out.append((track.location_topic, LocationFix))
        return [*out, (UNCERTAINTY_TOPIC, SceneUpdate), (LOG_TOPIC, Log)]

    def derive(
        self, topic: str, message: Any, log_time_ns: int, own_time_ns: int | None = None
    ) -> Sequence[tuple[str, Message]]:
        """The foxglove messages for one contract message (none for any topic but truth and position)."""
        if topic == TRUTH_TOPIC:
            ned = (message.north_m, message.east_m, message.down_m)
            if message.HasField("latitude_deg") and message.HasField("longitude_deg"):
                alt = message.altitude_msl_m if message.HasField("altitude_msl_m") else 0.0
                geodetic = (message.latitude_deg, message.longitude_deg, alt)
            else:
                geodetic = self.origin.to_geodetic(*ned) if self.origin is not None else None
            track, heading = self.truth, message.heading_deg
        elif topic == POSITION_TOPIC:
            ned = (message.north_m, message.east_m, message.down_m)
            geodetic = self.origin.to_geodetic(*ned) if self.origin is not None else None
            own = log_time_ns if own_time_ns is None else own_time_ns
            cov = enu_covariance(message)
            out = self._static(log_time_ns, own)
            out.extend(self.estimate.messages(ned, message.heading_deg, log_time_ns, own, geodetic, cov))
            if cov[1] != LocationFix.PositionCovarianceType.UNKNOWN:
                out.append((UNCERTAINTY_TOPIC, uncertainty_scene(ned, cov[0], log_time_ns)))
            if message.status != self._last_status:
                self._last_status = message.status
                level = Log.Level.WARNING if message.degraded or message.status != "ok" else Log.Level.INFO
                out.append((LOG_TOPIC, _log(log_time_ns, level, f"epoch {message.epoch}: {message.status}")))
            return out
        elif topic == STATUS_TOPIC:
            return self._status_logs(message, log_time_ns)
        else:
            return _NOTHING  # every IMU sample comes here: no allocation
        own = log_time_ns if own_time_ns is None else own_time_ns
        out = self._static(log_time_ns, own)
        out.extend(track.messages(ned, heading, log_time_ns, own, geodetic))
        return out

    def _status_logs(self, status: Any, log_time_ns: int) -> list[tuple[str, Message]]:
        """A DroneStatus (an epoch without an estimate, or every IMU silent) as a warning; the drops by
        reason, when they grew since the last status, as another."""
        self._last_status = status.status
        out = [(LOG_TOPIC, _log(log_time_ns, Log.Level.WARNING, f"epoch {status.epoch}: {status.status}"))]
        grown = {k: int(v) - self._dropped.get(k, 0) for k, v in status.dropped.items()}
        grown = {k: n for k, n in grown.items() if n > 0}
        if grown:
            self._dropped.update({k: int(v) for k, v in status.dropped.items()})
            said = ", ".join(f"{k} +{n}" for k, n in sorted(grown.items()))
            out.append((LOG_TOPIC, _log(log_time_ns, Log.Level.WARNING, f"inputs dropped: {said}")))
        return out

    def _static(self, log_time_ns: int, own_time_ns: int) -> list[tuple[str, Message]]:
        """enu -> ned, once a second: the 3D panel finds it whatever time it is asked at."""
        if self._last_static_ns is not None and own_time_ns - self._last_static_ns < PATH_PERIOD_NS:
            return []
        self._last_static_ns = own_time_ns
        qx, qy, qz, qw = NED_IN_ENU_QUATERNION
        transform = FrameTransform(
            timestamp=_timestamp(log_time_ns),
            parent_frame_id=ENU_FRAME,
            child_frame_id=NED_FRAME,
            translation=Vector3(x=0.0, y=0.0, z=0.0),
            rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
        )
        return [(FRAMES_TOPIC, transform)]


def enu_covariance(estimate: Any) -> tuple[list[float], int]:
    """The estimate's position covariance as LocationFix wants it: east, north, up, row-major, m^2, with
    its type (KNOWN with the north-east term, DIAGONAL_KNOWN without it, UNKNOWN on the scalar path, which
    has no 1-sigma)."""
    types = LocationFix.PositionCovarianceType
    s = estimate.position_sigma_m
    sigmas = (s.x, s.y, s.z)  # north, east, down
    if not estimate.HasField("position_sigma_m") or not all(math.isfinite(v) and v > 0 for v in sigmas):
        return [0.0] * 9, types.UNKNOWN
    vn, ve, vd = (v * v for v in sigmas)
    ne = estimate.position_cov_ne_m2 if estimate.HasField("position_cov_ne_m2") else math.nan
    kind = types.KNOWN if math.isfinite(ne) else types.DIAGONAL_KNOWN
    ne = ne if math.isfinite(ne) else 0.0
    return [ve, ne, 0.0, ne, vn, 0.0, 0.0, 0.0, vd], kind


def uncertainty_scene(ned: tuple[float, float, float], cov_enu: list[float], log_time_ns: int) -> SceneUpdate:
    """The 1-sigma of the position in frame enu: the east-north ellipse (the covariance's principal axes)
    as a line loop, and the ellipsoid with the up sigma, translucent. One entity, replaced each epoch."""
    east, north, up = ned_to_enu(*ned)
    ve, ne, vn, vu = cov_enu[0], cov_enu[1], cov_enu[4], cov_enu[8]
    half = 0.5 * (ve + vn)
    spread = math.hypot(0.5 * (ve - vn), ne)
    major, minor = math.sqrt(max(half + spread, 0.0)), math.sqrt(max(half - spread, 0.0))
    angle = 0.5 * math.atan2(2.0 * ne, ve - vn)  # of the major axis, from east towards north
    rotation = Quaternion(x=0.0, y=0.0, z=math.sin(angle / 2), w=math.cos(angle / 2))
    pose = Pose(position=Vector3(x=east, y=north, z=up), orientation=rotation)
    r, g, b = ESTIMATE_COLOR
    loop = [
        Point3(x=major * math.cos(t), y=minor * math.sin(t), z=0.0)
        for t in (2 * math.pi * k / ELLIPSE_POINTS for k in range(ELLIPSE_POINTS))
    ]
    entity = SceneEntity(
        timestamp=_timestamp(log_time_ns),
        frame_id=ENU_FRAME,
        id="estimate_1sigma",
        lines=[
            LinePrimitive(
                type=LinePrimitive.Type.LINE_LOOP,
                pose=pose,
                thickness=0.3,
                points=loop,
                color=Color(r=r, g=g, b=b, a=1.0),
            )
        ],
        spheres=[
            SpherePrimitive(
                pose=pose,
                size=Vector3(x=2 * major, y=2 * minor, z=2 * math.sqrt(max(vu, 0.0))),
                color=Color(r=r, g=g, b=b, a=0.2),
            )
        ],
    )
    return SceneUpdate(entities=[entity])


def _log(log_time_ns: int, level: int, text: str) -> Log:
    return Log(timestamp=_timestamp(log_time_ns), level=level, message=text, name=LOG_NAME)  # type: ignore[arg-type]


def _timestamp(time_ns: int) -> Timestamp:
    stamp = Timestamp()
    stamp.FromNanoseconds(time_ns)
    return stamp
