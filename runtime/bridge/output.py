"""What the bridge puts out: ``ImuBatch`` (or with ``--single-samples`` ``ImuSample``) on
``quadnet/{drone}/imu/{k}`` and ``BridgeStatus`` on
``quadnet/{drone}/bridge/status`` (through the project's Zenoh adapter: reliable, congestion control BLOCK),
and with ``--record`` the same samples as an MCAP flight log (one ImuSample each).

The recording is a flight log like ``data/flights`` (topics ``imu/K``, plus ``bridge/status``), with the
``flight`` metadata record of an imported Xsens session (``trainer import-xsens``) and ``recorded_by``: log
time = arrival (wall clock, as ``runtime --record``); ``sensor_time_us`` is the common time base, so
``runtime --replay``, the trainer and the evaluation read it as any flight.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import zenoh
from google.protobuf.message import Message

from quadnet.contract.messages_pb2 import BridgeStatus, ImuBatch, ImuSample
from quadnet.runtime.core.topics import BRIDGE_STATUS_TOPIC, imu_topic, key
from quadnet.runtime.edge.transport import proto_publisher
from quadnet.runtime.flightlog import (
    FLIGHT_METADATA,
    RECORDING_FLUSH_EVERY_NS,
    FlightLogWriter,
    encode_metadata,
)

RECORDED_BY = "runtime bridge --record"


class Publishers:
    """One declared publisher per IMU key and one for the status."""

    def __init__(
        self, session: zenoh.Session, drone_id: str, imu_ids: list[int], batched: bool = True
    ) -> None:
        kind = ImuBatch if batched else ImuSample  # the encoding's schema tells the runtime which
        self.imu = {k: proto_publisher(session, key(drone_id, imu_topic(k)), kind) for k in imu_ids}
        self.status = proto_publisher(session, key(drone_id, BRIDGE_STATUS_TOPIC), BridgeStatus)

    def close(self) -> None:
        for publisher in (*self.imu.values(), self.status):
            publisher.undeclare()


class BridgeRecorder:
    """``--record``: every published message; the metadata is written at close, when the sensors are known."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._writer = FlightLogWriter(self.path, flush_every_ns=RECORDING_FLUSH_EVERY_NS, exclusive=True)
        self._last_ns = 0
        self.closed = False
        self.session = time.strftime("%Y%m%d_%H%M%S")

    def write(self, topic: str, stamp_ns: int, message: Message) -> None:
        if self.closed:
            return
        self._last_ns = max(self._last_ns, stamp_ns)  # log time never decreases (the wall clock may)
        self._writer.write(topic, self._last_ns, message)

    @property
    def message_count(self) -> int:
        return self._writer.message_count

    def close(self, meta: Mapping[str, Any]) -> None:
        if self.closed:
            return
        self.closed = True
        self._writer.add_metadata(FLIGHT_METADATA, encode_metadata(dict(meta)))
        self._writer.close()


def flight_metadata(
    drone_id: str, trajectory: str, session: str, sensors: list[dict[str, Any]], notes: list[str]
) -> dict[str, Any]:
    """The recording's ``flight`` record, with the keys of an imported Xsens session where they apply."""
    return {
        "folder": "live",
        "session": session,
        "drone_id": drone_id,
        "trajectory": trajectory,
        "imu_count": str(len(sensors)),
        "imu_ids": [s["imu_id"] for s in sensors],
        "sensors": sensors,
        "source": "runtime bridge: Movella/Xsens DOT sensors over Bluetooth Low Energy",
        "recorded_by": RECORDED_BY,
        "time_base": (
            "log time = arrival at the bridge (wall clock, ns); ImuSample.sensor_time_us = the bridge's "
            "common time base (SampleTimeFine re-based onto one clock for all sensors, continuous per "
            "sensor); packet_counter derived from it (steps over 1 are lost samples)"
        ),
        "notes": notes,
        "imu_to_truth_offset_s": 0.0,
    }
