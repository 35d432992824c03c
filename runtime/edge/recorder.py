"""``--record FILE.mcap``: every input sample and every estimate of a run in one flight log.

Topics as in the contract (``imu/K``, ``truth``, ``position``, ``status``) and Foxglove's views of the
trajectories (``foxglove/...``, ``quadnet.runtime.flightlog.foxglove``). Log time = when the runtime handled
the message (wall clock, never decreasing), so a replay of the recording reproduces the arrival order and
timing, and the same estimates; publish time = the message's own time
(``quadnet.runtime.edge.taps.OwnClock``). Written through ``quadnet.runtime.flightlog.FlightLogWriter``: the
file appears at its path only once complete; ``close`` (also on SIGINT/SIGTERM) finishes it. Until then
``FILE.mcap.partial`` gets a chunk each ``RECORDING_FLUSH_EVERY_NS`` of run time, so a process killed outright
loses about that much (``runtime recover FILE.mcap.partial`` turns the rest into a complete log).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from google.protobuf.message import Message

from quadnet.runtime.flightlog import (
    FLIGHT_METADATA,
    RECORDING_FLUSH_EVERY_NS,
    FlightLogWriter,
    encode_metadata,
)

RUN_METADATA = "runtime"
# About a second of a run per chunk: what a kill -9 can cost. Each chunk is compressed on its own, so
# smaller chunks cost size (measured on a real-time recording: see the README).


class Recorder:
    def __init__(
        self, path: str | Path, flight_meta: Mapping[str, object], run_meta: Mapping[str, object]
    ) -> None:
        self.path = Path(path)
        self._writer = FlightLogWriter(self.path, flush_every_ns=RECORDING_FLUSH_EVERY_NS, exclusive=True)
        self._writer.add_metadata(FLIGHT_METADATA, encode_metadata(dict(flight_meta)))
        self._writer.add_metadata(RUN_METADATA, encode_metadata(dict(run_meta)))

    def write(self, topic: str, log_time_ns: int, own_time_ns: int, message: Message) -> None:
        self._writer.write(topic, log_time_ns, message, publish_time_ns=own_time_ns)

    @property
    def message_count(self) -> int:
        return self._writer.message_count

    def close(self) -> None:
        self._writer.close()
