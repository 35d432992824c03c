"""Flight logs as MCAP files (protobuf messages): the one adapter between the project and the mcap libraries.

A flight log holds ``imu/K`` topics (``quadnet.v1.ImuSample``), an optional ``truth`` topic
(``quadnet.v1.GroundTruth``) and a metadata record ``flight`` whose values are strings (JSON where
structured), and for viewers the trajectories in Foxglove's schemas on ``foxglove/...`` topics
(``quadnet.runtime.flightlog.foxglove``), which the readers here skip. Log time is flight time in ns (an
imported flight) or arrival time (a recording, whose publish time is each message's own time). Every chunk has
its message indexes, so Foxglove's indexed reader plays the files. The trainer loads whole flights with
``read_flight``; the runtime replays them with ``iter_messages``, records its runs with ``FlightLogWriter``,
and salvages a killed run's ``.partial`` file with ``quadnet.runtime.flightlog.recover``.
"""

from quadnet.runtime.flightlog.metadata import FLIGHT_METADATA, decode_metadata, encode_metadata
from quadnet.runtime.flightlog.reader import (
    LogMessage,
    iter_messages,
    message_counts,
    read_flight,
    read_flight_meta,
    topic_summary,
)
from quadnet.runtime.flightlog.writer import RECORDING_FLUSH_EVERY_NS, FlightLogWriter, check_recording_path

__all__ = [
    "FLIGHT_METADATA",
    "RECORDING_FLUSH_EVERY_NS",
    "FlightLogWriter",
    "LogMessage",
    "check_recording_path",
    "decode_metadata",
    "encode_metadata",
    "iter_messages",
    "message_counts",
    "read_flight",
    "read_flight_meta",
    "topic_summary",
]
