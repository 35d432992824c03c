"""Helpers for the bridge tests: a Zenoh subscriber that keeps what the bridge (and the runtime) publish, and
the check that a sensor's published samples are the rows its fake sent, once each, in order."""

from __future__ import annotations

import itertools
import struct
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import zenoh

from quadnet.contract.messages_pb2 import BridgeStatus, ImuBatch, ImuSample, PositionEstimate
from quadnet.runtime.bridge.emulation.fake_dot import Rows
from quadnet.runtime.core.batches import samples_of
from quadnet.runtime.core.timebase import nearest_branch_us
from quadnet.runtime.core.topics import imu_id_from_topic
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.transport import encoding_of, free_port, open_session, plan_session

BATCH = encoding_of(ImuBatch)


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@dataclass
class Collected:
    imu: dict[int, list[ImuSample]] = field(default_factory=dict)
    order: list[int] = field(default_factory=list)  # IMU id of every sample, in arrival order
    status: list[BridgeStatus] = field(default_factory=list)
    positions: list[PositionEstimate] = field(default_factory=list)
    messages: int = 0  # IMU messages (a batch is one)


class Collector:
    """This test's own Zenoh session, listening on a free loopback port; keeps ``quadnet/{drone}/**``."""

    def __init__(self, session: zenoh.Session, port: int, drone: str) -> None:
        self.session, self.port, self.drone = session, port, drone
        self.data = Collected()
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"quadnet/{drone}/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        topic = str(sample.key_expr).split("/", 2)[2]
        payload = sample.payload.to_bytes()
        with self._lock:
            k = imu_id_from_topic(topic)
            if k is not None:  # the bridge's batches, or with --single-samples one sample a message
                if sample.encoding == BATCH:
                    got = samples_of(ImuBatch.FromString(payload))
                else:
                    got = [ImuSample.FromString(payload)]
                self.data.imu.setdefault(k, []).extend(got)
                self.data.order.extend([k] * len(got))
                self.data.messages += 1
            elif topic == "bridge/status":
                self.data.status.append(BridgeStatus.FromString(payload))
            elif topic == "position":
                self.data.positions.append(PositionEstimate.FromString(payload))

    def count(self) -> int:
        with self._lock:
            return len(self.data.order)

    def wait_quiet(self, idle_s: float = 0.5, timeout_s: float = 30.0) -> None:
        """Until nothing new came for ``idle_s``."""
        deadline = time.monotonic() + timeout_s
        last, since = -1, time.monotonic()
        while time.monotonic() < deadline:
            n = self.count() + len(self.data.positions)
            if n != last:
                last, since = n, time.monotonic()
            elif time.monotonic() - since > idle_s:
                return
            time.sleep(0.02)


@contextmanager
def collector(drone: str) -> Iterator[Collector]:
    port = free_port()
    with open_session(plan_session(ZenohSettings(listen=(endpoint(port),)))) as session:
        yield Collector(session, port, drone)


def _f32(values: np.ndarray) -> tuple[float, ...]:
    return tuple(struct.unpack(f"<{len(values)}f", struct.pack(f"<{len(values)}f", *values)))


def row_index(rows: Rows) -> dict[tuple[float, ...], int]:
    """acc and gyr as float32 (as a DOT sends them) -> row, for finding which row a sample carries."""
    return {_f32(np.concatenate([rows.acc[j], rows.gyr[j]])): j for j in range(len(rows))}


@dataclass(frozen=True)
class Stream:
    rows: list[int]  # the row each sample carries, in publish order
    common_us: np.ndarray  # sensor_time_us unwrapped
    counters: np.ndarray  # packet_counter (no wrap in a test)
    counter_gaps: int  # sum of packet-counter steps over 1
    row_gaps: int  # rows the fake had between the first and last published that were not published


def check_stream(samples: list[ImuSample], rows: Rows) -> Stream:
    """Every sample is a row of its fake's, the values equal to float32; rows, counters and the common time
    strictly increase: no sample published twice or out of order."""
    index = row_index(rows)
    found = []
    for m in samples:
        key = (m.acc.x, m.acc.y, m.acc.z, m.gyr.x, m.gyr.y, m.gyr.z)
        assert key in index, f"imu {m.imu_id}: a sample that is no row of its fake: {key}"
        found.append(index[key])
    assert all(b > a for a, b in itertools.pairwise(found)), "a row twice or out of order"
    common = [int(samples[0].sensor_time_us)]
    for m in samples[1:]:
        common.append(nearest_branch_us(m.sensor_time_us, common[-1]))
    common_us = np.array(common, np.int64)
    counters = np.array([m.packet_counter for m in samples], np.int64)
    assert np.all(np.diff(common_us) > 0) and np.all(np.diff(counters) > 0)
    return Stream(
        found,
        common_us,
        counters,
        int(np.sum(np.diff(counters) - 1)),
        int(np.sum(np.diff(found) - 1)),
    )
