"""Names of the wire and log contract: Zenoh key expressions, MCAP topics, encoding.

The MCAP topic of a message is the key-expression suffix after ``quadnet/{drone}/``, so a replay and a
recording use the same names. The message types themselves are ``quadnet.contract.messages_pb2``'s.
"""

from __future__ import annotations

ENCODING = "application/protobuf"
KEY_PREFIX = "quadnet"
TRUTH_TOPIC = "truth"
POSITION_TOPIC = "position"
STATUS_TOPIC = "status"
BRIDGE_STATUS_TOPIC = "bridge/status"
IMU_TOPIC_PREFIX = "imu/"
# MCAP topics for viewers (Foxglove's schemas, quadnet.runtime.flightlog.foxglove), derived from the others:
# never published on Zenoh, never a flight's input.
VIEWER_TOPIC_PREFIX = "foxglove/"


def imu_topic(imu_id: int) -> str:
    return f"{IMU_TOPIC_PREFIX}{imu_id}"


def imu_id_from_topic(topic: str) -> int | None:
    """The IMU id of an ``imu/K`` topic (or key suffix), None for any other topic or a malformed K."""
    if not topic.startswith(IMU_TOPIC_PREFIX):
        return None
    tail = topic[len(IMU_TOPIC_PREFIX) :]
    return int(tail) if tail.isdigit() and int(tail) > 0 else None


def key(drone_id: str, topic: str) -> str:
    """Zenoh key expression of an MCAP topic for one drone: ``quadnet/{drone}/{topic}``."""
    return f"{KEY_PREFIX}/{drone_id}/{topic}"


def schema_name(message_type: type) -> str:
    """Full protobuf name, used as the Zenoh encoding schema and the MCAP schema name."""
    return message_type.DESCRIPTOR.full_name  # type: ignore[attr-defined]
