"""MCAP flight log writer: zstd chunks with message indexes, CRCs, one schema per protobuf message type."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path

from google.protobuf.message import Message as ProtoMessage
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from quadnet.runtime.core.errors import QuadnetError

LIBRARY = f"{LIBRARY_IDENTIFIER} quadnet-mimu quadnet.runtime.flightlog"
# One flight (~4 MB of messages) fits in a few chunks; bigger chunks compress a little better.
CHUNK_SIZE_BYTES = 4 * 1024 * 1024

# A recording's chunk is closed and flushed this often (run time): what a process killed outright loses.
RECORDING_FLUSH_EVERY_NS = 1_000_000_000
# An MCAP log or publish time is a uint64 (ns).
MAX_TIME_NS = (1 << 64) - 1


PARTIAL_SUFFIX = ".partial"


def check_recording_path(record: Path, option: str = "--record", source: Path | None = None) -> None:
    """Before anything runs: a recording goes to a new or replaceable file, never onto its own input
    (``source``, the log being replayed, or its ``.partial``) and never over an unfinished recording
    (``FILE.partial``: what a killed run left, which ``runtime recover`` makes a log)."""
    record = Path(record)
    if record.is_dir():
        raise QuadnetError(f"{option} {record} is a directory; give a file name, e.g. {record / 'run.mcap'}")
    parent = record.resolve().parent
    if parent.exists() and not parent.is_dir():
        raise QuadnetError(f"{option} {record}: {parent} is not a directory")
    partial = record.with_name(record.name + PARTIAL_SUFFIX)
    if source is not None and source.exists():
        for out in (record, partial):
            if out.exists() and out.samefile(source):
                raise QuadnetError(
                    f"{option} {record} would overwrite the log being replayed ({source}); record to another "
                    "file"
                )
    if partial.exists():
        raise QuadnetError(unfinished_text(partial, option))


def unfinished_text(partial: Path, option: str = "--record") -> str:
    return (
        f"{option}: {partial} exists, a recording that did not finish (a killed run); nothing was "
        f"overwritten: `runtime recover {partial}` makes it a complete log, or move it away"
    )


class FlightLogWriter:
    """Writes one MCAP log: zstd chunks, chunk and data-section CRCs, one schema per message type, and
    every index (chunk, message, metadata, attachment).

    The file is written as ``NAME.partial`` and renamed to ``NAME`` when closed cleanly, so a log at
    its final path is always complete. When the ``with`` block raises, the partial file is still
    finished (a valid, readable MCAP of everything written so far) and left next to the target.
    ``flush_every_ns`` (a recording): a chunk is closed and handed to the OS once its first message is
    that much log time old, so a process killed outright leaves at most about that much unwritten
    (``runtime recover`` reads the rest). The same calls in the same order give byte-identical files.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        chunk_size_bytes: int = CHUNK_SIZE_BYTES,
        flush_every_ns: int | None = None,
        partial_suffix: str = PARTIAL_SUFFIX,
        exclusive: bool = False,
    ) -> None:
        """``exclusive`` (a recording): an existing ``NAME.partial``, what an earlier run killed outright
        left, is never truncated: the writer refuses to start instead."""
        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + partial_suffix)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.partial_path, "xb" if exclusive else "wb")  # closed in close()
        except FileExistsError as exc:
            raise QuadnetError(unfinished_text(self.partial_path)) from exc
        except OSError as exc:
            raise QuadnetError(f"cannot write flight log {self.path}: {exc.strerror}") from exc
        self._writer = Writer(
            self._file,
            chunk_size=chunk_size_bytes,
            compression=CompressionType.ZSTD,
            # Message indexes too (16 uncompressed bytes a message, +21% on a flight log): Foxglove's
            # indexed reader (@mcap/core's McapIndexedReader) refuses chunk indexes without them.
            index_types=IndexType.ALL,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._writer.start(profile="", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[str, int] = {}
        self._last_time_ns = 0
        self._flush_every_ns = flush_every_ns
        self._chunk_start_ns: int | None = None
        self._closed = False
        self.message_count = 0

    def write(
        self, topic: str, log_time_ns: int, message: ProtoMessage, publish_time_ns: int | None = None
    ) -> None:
        """Append one message. Log times must not decrease (a log is replayed in file order).
        ``publish_time_ns``: the message's own time (sensor or flight time); default the log time."""
        type_name = message.DESCRIPTOR.full_name
        channel_id = self._channel_id(topic, type_name, lambda: _file_descriptor_set(type(message)))
        data = message.SerializeToString(deterministic=True)
        self._append(channel_id, topic, log_time_ns, publish_time_ns, data)

    def write_encoded(
        self,
        topic: str,
        schema_name: str,
        schema_data: bytes,
        log_time_ns: int,
        data: bytes,
        publish_time_ns: int | None = None,
    ) -> None:
        """``write`` for a message already encoded (protobuf, ``schema_data`` its FileDescriptorSet): a
        log copied record for record, as ``runtime recover`` does."""
        self._channel_id(topic, schema_name, lambda: schema_data)
        self._append(self._channels[topic][0], topic, log_time_ns, publish_time_ns, data)

    def _channel_id(self, topic: str, type_name: str, schema_data: Callable[[], bytes]) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            schema_id = self._schemas.get(type_name)
            if schema_id is None:
                schema_id = self._writer.register_schema(
                    name=type_name, encoding=SchemaEncoding.Protobuf, data=schema_data()
                )
                self._schemas[type_name] = schema_id
            channel_id = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema_id
            )
            channel = self._channels[topic] = (channel_id, type_name)
            self._sequence[topic] = 0
        elif channel[1] != type_name:
            raise QuadnetError(f"{self.path}: topic {topic!r} carries {channel[1]}, not {type_name}")
        return channel[0]

    def _append(
        self, channel_id: int, topic: str, log_time_ns: int, publish_time_ns: int | None, data: bytes
    ) -> None:
        publish_ns = log_time_ns if publish_time_ns is None else publish_time_ns
        if not (0 <= log_time_ns <= MAX_TIME_NS and 0 <= publish_ns <= MAX_TIME_NS):
            raise QuadnetError(
                f"{self.path}: log time {log_time_ns} / publish time {publish_ns} ns on {topic!r} is outside "
                "an MCAP time's range (0..2^64-1 ns)"
            )
        if log_time_ns < self._last_time_ns:
            raise QuadnetError(
                f"{self.path}: log time {log_time_ns} ns on {topic!r} is before the previous message's "
                f"{self._last_time_ns} ns; write messages in log-time order"
            )
        self._writer.add_message(
            channel_id=channel_id,
            log_time=log_time_ns,
            publish_time=publish_ns,
            sequence=self._sequence[topic] & 0xFFFFFFFF,
            data=data,
        )
        self._sequence[topic] += 1
        self._last_time_ns = log_time_ns
        self.message_count += 1
        if self._flush_every_ns is not None:
            if self._chunk_start_ns is None:
                self._chunk_start_ns = log_time_ns
            elif log_time_ns - self._chunk_start_ns >= self._flush_every_ns:
                self._writer.flush()  # the chunk, its message indexes, and the OS write (not fsync)
                self._chunk_start_ns = None

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise QuadnetError(f"{self.path}: metadata {name!r} values must be strings (keys {bad})")
        self._writer.add_metadata(name, {k: data[k] for k in sorted(data)})

    def close(self) -> None:
        """Finish the file and move it to its final path."""
        self._finish()
        try:
            os.replace(self.partial_path, self.path)
        except OSError as exc:
            raise QuadnetError(
                f"cannot move the finished log {self.partial_path} to {self.path} ({exc.strerror}); it is "
                f"complete where it is: rename it yourself"
            ) from exc

    def abandon(self) -> None:
        """Close and delete the unfinished file (a copy that failed half way)."""
        if not self._closed:
            self._closed = True
            self._file.close()
        self.partial_path.unlink(missing_ok=True)

    def _finish(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self._finish()


def _file_descriptor_set(message_type: type) -> bytes:
    return build_file_descriptor_set(message_type).SerializeToString(deterministic=True)
