"""Salvage an unfinished flight log (``NAME.mcap.partial`` of a run killed outright) into a complete one.

A log is written chunk by chunk (``FlightLogWriter``); a process killed with SIGKILL or a power cut
leaves the chunks it had written, and no summary or footer, so the indexed readers refuse it. This reads
the file front to back as the mcap stream reader does, keeps every record up to the first one that is
cut off or fails its CRC, and writes those messages (bytes, times and schemas unchanged) and metadata
records as a complete log, plus a ``recovery`` metadata record saying what was salvaged and lost.
"""

from __future__ import annotations

import io
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.flightlog.metadata import encode_metadata
from quadnet.runtime.flightlog.reader import READ_ERRORS, check_chunk, read_bytes
from quadnet.runtime.flightlog.writer import PARTIAL_SUFFIX, FlightLogWriter

MCAP_MAGIC = b"\x89MCAP0\r\n"
RECOVERY_METADATA = "recovery"


@dataclass
class Salvage:
    """What one pass over an unfinished log found."""

    path: Path
    size_bytes: int
    good_bytes: int = 0  # up to the end of the last record read whole
    chunks: int = 0
    complete: bool = False  # the file ends with its footer: nothing was lost
    stopped_by: str = ""  # why the reading stopped before the end (empty when complete)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    # Messages left out, by why: a channel never declared, or one that is not protobuf with a schema (a
    # crafted or damaged file; what the project writes declares both before its messages).
    skipped: dict[str, int] = field(default_factory=dict)

    @property
    def by_topic(self) -> dict[str, int]:
        counts = Counter(self.channels[m.channel_id].topic for m in self.messages)
        return dict(sorted(counts.items()))

    @property
    def lost_bytes(self) -> int:
        return self.size_bytes - self.good_bytes


def salvage(path: str | os.PathLike[str]) -> Salvage:
    """Every whole record of the log at ``path``, in file order, up to the first bad or cut-off one."""
    path = Path(path)
    data = read_bytes(path)
    found = Salvage(path, len(data))
    if not data:
        raise QuadnetError(
            f"{path} is empty: the run ended before its first chunk reached the disk, nothing to recover"
        )
    if data[:MAGIC_SIZE] != MCAP_MAGIC[: min(len(data), MAGIC_SIZE)] or len(data) < MAGIC_SIZE:
        raise QuadnetError(f"{path} is not an MCAP flight log (it does not start with the MCAP magic)")
    stream = io.BytesIO(data)
    found.good_bytes = MAGIC_SIZE
    try:
        for record in StreamReader(stream, emit_chunks=True, validate_crcs=True).records:
            if isinstance(record, Chunk):
                check_chunk(record)
                _add_records(found, breakup_chunk(record, validate_crc=True))
                found.chunks += 1
            elif isinstance(record, Schema | Channel):
                _add_records(found, [record])
            elif isinstance(record, Metadata):
                found.metadata.append(record)
            elif isinstance(record, DataEnd):
                found.good_bytes = stream.tell()
                break  # the summary follows: everything it indexes was read already
            found.good_bytes = stream.tell()
            if isinstance(record, Footer):
                break
    except (*READ_ERRORS, McapError) as exc:
        if found.good_bytes < len(data):
            found.stopped_by = f"a cut-off or damaged record: {type(exc).__name__}: {exc}".rstrip(": ")
    _keep_usable(found)
    found.complete = not found.stopped_by and not found.skipped and _has_footer(data)
    if not found.complete and not found.stopped_by:
        found.stopped_by = (
            "a record cut off by the end of the file"
            if found.good_bytes < len(data)
            else "the file ends after a whole record, with no summary and footer"
        )
    return found


def _add_records(found: Salvage, records: list) -> None:
    for item in records:
        if isinstance(item, Message):
            found.messages.append(item)
        elif isinstance(item, Channel):
            found.channels[item.id] = item
        elif isinstance(item, Schema):
            found.schemas[item.id] = item


def _keep_usable(found: Salvage) -> None:
    """Only the messages whose channel is declared, protobuf, with its schema: the others are counted."""
    usable: dict[int, bool] = {}
    for channel_id, channel in found.channels.items():
        schema = found.schemas.get(channel.schema_id)
        usable[channel_id] = channel.message_encoding == "protobuf" and schema is not None
    kept = []
    for message in found.messages:
        ok = usable.get(message.channel_id)
        if ok:
            kept.append(message)
        else:
            why = "an undeclared channel" if ok is None else "a channel without a protobuf schema"
            found.skipped[why] = found.skipped.get(why, 0) + 1
    found.messages = kept


def _has_footer(data: bytes) -> bool:
    return len(data) >= 2 * MAGIC_SIZE and data[-MAGIC_SIZE:] == MCAP_MAGIC


def default_output(path: Path) -> Path:
    """``NAME.mcap.partial`` -> ``NAME.mcap``; anything else -> ``NAME.recovered.mcap``."""
    if path.name.endswith(PARTIAL_SUFFIX) and len(path.name) > len(PARTIAL_SUFFIX):
        return path.with_name(path.name[: -len(PARTIAL_SUFFIX)])
    return path.with_name(f"{path.stem}.recovered.mcap")


def write_salvage(found: Salvage, out: Path) -> None:
    """The salvaged records as a complete log at ``out`` (written beside it first, as every log)."""
    if not found.messages:
        skipped = "".join(f", {n} message(s) of {why}" for why, n in found.skipped.items())
        raise QuadnetError(
            f"{found.path} holds no recoverable message ({found.size_bytes} bytes, {found.chunks} complete "
            f"chunk(s){skipped}): nothing to recover"
        )
    if out.resolve() == found.path.resolve():
        raise QuadnetError(f"the recovered log must not overwrite {found.path}; give -o OUT.mcap")
    if out.exists():
        raise QuadnetError(f"{out} exists already; give another -o OUT.mcap or remove it")
    writer = FlightLogWriter(out, partial_suffix=".recovering")
    try:
        for record in found.metadata:
            writer.add_metadata(record.name, record.metadata)
        writer.add_metadata(RECOVERY_METADATA, encode_metadata(recovery_meta(found)))
        for message in found.messages:
            channel = found.channels[message.channel_id]
            schema = found.schemas[channel.schema_id]
            writer.write_encoded(
                channel.topic, schema.name, schema.data, message.log_time, message.data, message.publish_time
            )
    except BaseException:
        writer.abandon()
        raise
    writer.close()


def recovery_meta(found: Salvage) -> dict[str, object]:
    first = found.messages[0].log_time if found.messages else 0
    last = found.messages[-1].log_time if found.messages else 0
    return {
        "source": found.path.name,
        "messages": len(found.messages),
        "by_topic": found.by_topic,
        "chunks": found.chunks,
        "first_log_time_ns": first,
        "last_log_time_ns": last,
        "lost_bytes": found.lost_bytes,
        "stopped_by": found.stopped_by,
        "skipped": dict(found.skipped),
    }
