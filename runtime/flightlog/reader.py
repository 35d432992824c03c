"""MCAP flight log reader: the ``flight`` metadata, message counts, decoded messages in log-time order, and
whole flights as numpy arrays (``quadnet.runtime.core.flight.FlightLog``). Every failure to read a log is a
``QuadnetError`` naming the file.
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Iterable, Iterator
from operator import attrgetter
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import zstandard
from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from mcap_protobuf.decoder import DecoderFactory

from quadnet.runtime.core.batches import samples_of, well_formed
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog, ImuArrays, TruthArrays
from quadnet.runtime.core.topics import TRUTH_TOPIC, VIEWER_TOPIC_PREFIX, imu_id_from_topic
from quadnet.runtime.flightlog.metadata import FLIGHT_METADATA, decode_metadata

# What a corrupt or truncated file can raise from inside the mcap, zstandard and protobuf libraries.
READ_ERRORS = (McapError, ValueError, struct.error, zstandard.ZstdError, DecodeError, KeyError, EOFError)


# No chunk this project writes comes near these (4 MiB chunks, compressed about 1.85x): a chunk that
# claims more is a crafted or damaged one, refused before it is decompressed (a few KB of zstd can claim,
# and expand to, gigabytes).
MAX_CHUNK_BYTES = 64 << 20
MAX_CHUNK_RATIO = 50


def check_chunk(chunk: Chunk) -> None:
    """Raise (``McapError``, a read error) for a chunk whose claimed size no flight log has."""
    size, packed = chunk.uncompressed_size, len(chunk.data)
    if size > MAX_CHUNK_BYTES or (chunk.compression and size > MAX_CHUNK_RATIO * packed + (1 << 20)):
        raise McapError(
            f"a chunk claims {size} bytes uncompressed from {packed} ({chunk.compression or 'none'}): past "
            f"{MAX_CHUNK_BYTES >> 20} MiB or {MAX_CHUNK_RATIO}x, not a flight log's chunk"
        )


class LogMessage(NamedTuple):
    topic: str
    log_time_ns: int
    message: Any  # a decoded protobuf message


def read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError as exc:
        raise QuadnetError(f"flight log {path} does not exist") from exc
    except OSError as exc:
        raise QuadnetError(f"cannot read flight log {path}: {exc.strerror}") from exc


def _corrupt(path: Path, exc: BaseException) -> QuadnetError:
    if path.name.endswith(".partial"):
        return QuadnetError(
            f"flight log {path} is unfinished (a run or import that did not end; {type(exc).__name__}: "
            f"{exc}): `runtime recover {path}` turns what it holds into a complete log"
        )
    return QuadnetError(
        f"flight log {path} is corrupt or truncated ({type(exc).__name__}: {exc}); re-create it "
        f"(e.g. `trainer import-dataset`), or salvage what it holds with `runtime recover {path}`"
    )


def read_flight_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Only the ``flight`` metadata record (no message is decoded); {} when the log has none."""
    path = Path(path)
    data = read_bytes(path)
    try:
        reader = make_reader(io.BytesIO(data), validate_crcs=True)
        for record in reader.iter_metadata():
            if record.name == FLIGHT_METADATA:
                return decode_metadata(record.metadata)
    except READ_ERRORS as exc:
        raise _corrupt(path, exc) from exc
    return {}


def topic_summary(path: str | os.PathLike[str]) -> dict[str, tuple[str, int]]:
    """Topic -> (schema name, messages), from the log's summary (nothing decoded, CRCs not checked)."""
    path = Path(path)
    data = read_bytes(path)
    try:
        summary = make_reader(io.BytesIO(data)).get_summary()
    except READ_ERRORS as exc:
        raise _corrupt(path, exc) from exc
    if summary is None or summary.statistics is None:
        raise QuadnetError(f"flight log {path} has no summary statistics; re-create it")
    counts = summary.statistics.channel_message_counts
    out = {}
    for c, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        out[channel.topic] = (schema.name if schema is not None else "", counts.get(c, 0))
    return dict(sorted(out.items()))


def message_counts(path: str | os.PathLike[str]) -> dict[str, int]:
    """Messages per topic, from the log's summary statistics."""
    return {topic: n for topic, (_, n) in topic_summary(path).items()}


def read_flight(path: str | os.PathLike[str]) -> FlightLog:
    """Load a whole flight log into numpy arrays, validating every CRC of the file on the way.

    One sequential pass of the mcap stream reader: chunk CRCs and the data-section CRC (which covers
    the metadata) are checked, and the footer must be there (a truncated file fails).
    """
    path = Path(path)
    data = read_bytes(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    payloads: dict[int, list[bytes]] = {}
    times: dict[int, list[int]] = {}
    meta: dict[str, Any] = {}
    try:
        # emit_chunks: the library reads the file structure and checks the data-section CRC; each chunk is
        # decompressed and CRC-checked by the library too, and only its message records are split here.
        for record in StreamReader(io.BytesIO(data), emit_chunks=True, validate_crcs=True).records:
            chunk_records = _chunk_records(record, payloads, times) if isinstance(record, Chunk) else [record]
            for item in chunk_records:
                if isinstance(item, Schema):
                    schemas[item.id] = item
                elif isinstance(item, Channel):
                    channels[item.id] = item
                    payloads.setdefault(item.id, [])
                    times.setdefault(item.id, [])
                elif isinstance(item, Message):
                    payloads[item.channel_id].append(item.data)
                    times[item.channel_id].append(item.log_time)
                elif isinstance(item, Metadata) and item.name == FLIGHT_METADATA:
                    meta = decode_metadata(item.metadata)
        factory = DecoderFactory()
        imus: dict[int, ImuArrays] = {}
        truth: TruthArrays | None = None
        for channel_id in sorted(channels):
            channel = channels[channel_id]
            imu_id = imu_id_from_topic(channel.topic)
            if imu_id is None and channel.topic != TRUTH_TOPIC:
                continue  # e.g. `position` or `foxglove/...` in a recorded run: not a flight's inputs
            decoder = factory.decoder_for(channel.message_encoding, schemas.get(channel.schema_id))
            if decoder is None:
                raise QuadnetError(f"flight log {path}: topic {channel.topic!r} is not protobuf-encoded")
            messages = [decoder(b) for b in payloads[channel_id]]
            log_times = times[channel_id]
            if imu_id is not None and messages and _is_batch(messages[0]):
                log_times, messages = _batch_samples(path, channel.topic, log_times, messages)
            log_time_ns = np.array(log_times, dtype=np.int64)
            if imu_id is not None:
                imus[imu_id] = _imu_arrays(imu_id, log_time_ns, messages)
            else:
                truth = _truth_arrays(log_time_ns, messages)
    except READ_ERRORS as exc:
        raise _corrupt(path, exc) from exc
    except AttributeError as exc:  # a topic whose schema is not the contract's message
        raise QuadnetError(f"flight log {path}: unexpected message type ({exc})") from exc
    return FlightLog(path=path, meta=meta, imus=dict(sorted(imus.items())), truth=truth)


def iter_messages(path: str | os.PathLike[str], topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
    """Decoded messages in log-time order (ties in file order), for replay. Chunk CRCs are validated.
    ``topics`` None: every topic but the ``foxglove/...`` ones (for viewers, derived from the others)."""
    path = Path(path)
    try:
        stream = open(path, "rb")  # closed by the with below, also when the caller stops early
    except FileNotFoundError as exc:
        raise QuadnetError(f"flight log {path} does not exist") from exc
    except OSError as exc:
        raise QuadnetError(f"cannot read flight log {path}: {exc.strerror}") from exc
    with stream:
        try:
            reader = make_reader(stream, validate_crcs=True, decoder_factories=[DecoderFactory()])
            if topics is not None:
                selected = list(topics)
            else:
                summary = reader.get_summary()
                channels = summary.channels.values() if summary is not None else ()
                selected = [c.topic for c in channels if not c.topic.startswith(VIEWER_TOPIC_PREFIX)]
            for _schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=selected, log_time_order=True
            ):
                if _is_batch(decoded):  # an ImuBatch channel: its samples one by one, at its log time
                    for sample in _samples(path, channel.topic, decoded):
                        yield LogMessage(channel.topic, message.log_time, sample)
                else:
                    yield LogMessage(channel.topic, message.log_time, decoded)
        except READ_ERRORS as exc:
            raise _corrupt(path, exc) from exc


def _is_batch(message: Any) -> bool:
    return message.DESCRIPTOR.full_name == _BATCH


def _samples(path: Path, topic: str, batch: Any) -> list[Any]:
    if not well_formed(batch):
        raise QuadnetError(f"flight log {path}: an ImuBatch on {topic!r} whose columns disagree in length")
    return samples_of(batch)  # type: ignore[arg-type]


def _batch_samples(
    path: Path, topic: str, log_times: list[int], batches: list[Any]
) -> tuple[list[int], list[Any]]:
    """An ImuBatch channel's samples (an IMU's channel carries one kind, told by its schema), each at its
    batch's log time."""
    times, samples = [], []
    for t, batch in zip(log_times, batches, strict=True):
        got = _samples(path, topic, batch)
        samples += got
        times += [t] * len(got)
    return times, samples


_BATCH = "quadnet.v1.ImuBatch"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time (MCAP spec)


def _chunk_records(
    chunk: Chunk, payloads: dict[int, list[bytes]], times: dict[int, list[int]]
) -> list[Schema | Channel]:
    """Split one chunk: each message's data and log time go to its channel's lists; returns the schema
    and channel records (which precede their messages).

    The mcap library builds a Python object and several small reads per message record, which is most of
    the time of loading a flight; the fixed 22-byte message header is cheaper to unpack in one go.
    """
    check_chunk(chunk)
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    buf = stream.read(size)
    out: list[Schema | Channel] = []
    offset = 0
    message = Opcode.MESSAGE
    while offset < size:
        opcode, length = _RECORD_HEAD.unpack_from(buf, offset)
        body = offset + _RECORD_HEAD.size
        end = body + length
        if end > size:
            raise McapError(f"chunk record at {offset} runs past the end of its chunk")
        if opcode == message:
            channel_id, _sequence, log_time, _publish = _MESSAGE_HEAD.unpack_from(buf, body)
            payloads[channel_id].append(buf[body + _MESSAGE_HEAD.size : end])
            times[channel_id].append(log_time)
        elif opcode == Opcode.SCHEMA:
            out.append(Schema.read(ReadDataStream(io.BytesIO(buf[body:end]))))
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(ReadDataStream(io.BytesIO(buf[body:end])))
            payloads.setdefault(channel.id, [])
            times.setdefault(channel.id, [])
            out.append(channel)
        offset = end
    return out


def _sorted_by_time(log_time_ns: np.ndarray, messages: list[Any]) -> tuple[np.ndarray, list[Any]]:
    if log_time_ns.size > 1 and np.any(np.diff(log_time_ns) < 0):
        order = np.argsort(log_time_ns, kind="stable")
        return log_time_ns[order], [messages[i] for i in order]
    return log_time_ns, messages


def _vectors(messages: list[Any], name: str, components: str) -> np.ndarray | None:
    """[n, len(components)] float64 of an optional sub-message, NaN rows where absent, None if never set."""
    present = [m.HasField(name) for m in messages]
    if not any(present):
        return None
    if all(present):
        vectors = [getattr(m, name) for m in messages]
        columns = [
            np.fromiter(map(attrgetter(c), vectors), dtype=np.float64, count=len(vectors)) for c in components
        ]
        return np.stack(columns, axis=1)
    nan = (np.nan,) * len(components)
    rows = [
        tuple(getattr(v, c) for c in components) if p else nan
        for v, p in zip((getattr(m, name) for m in messages), present, strict=True)
    ]
    return np.array(rows, dtype=np.float64).reshape(len(messages), len(components))


def _imu_arrays(imu_id: int, log_time_ns: np.ndarray, messages: list[Any]) -> ImuArrays:
    log_time_ns, messages = _sorted_by_time(log_time_ns, messages)
    n = len(messages)
    nan3 = np.full((n, 3), np.nan)
    acc = _vectors(messages, "acc", "xyz")
    gyr = _vectors(messages, "gyr", "xyz")
    return ImuArrays(
        imu_id=imu_id,
        log_time_ns=log_time_ns,
        sensor_time_us=np.fromiter((m.sensor_time_us for m in messages), dtype=np.uint32, count=n),
        packet_counter=np.fromiter((m.packet_counter for m in messages), dtype=np.uint32, count=n),
        acc=acc if acc is not None else nan3,
        gyr=gyr if gyr is not None else nan3,
        euler_deg=_vectors(messages, "euler_deg", "xyz"),
        quat=_vectors(messages, "quat", "wxyz"),
        mag=_vectors(messages, "mag", "xyz"),
    )


_TRUTH_SCALARS = (
    "north_m",
    "east_m",
    "down_m",
    "height_m",
    "speed_mps",
    "heading_deg",
    "roll_deg",
    "pitch_deg",
)
_TRUTH_OPTIONAL = ("home_distance_m", "latitude_deg", "longitude_deg", "altitude_msl_m", "source_time_ms")


def _truth_arrays(log_time_ns: np.ndarray, messages: list[Any]) -> TruthArrays:
    log_time_ns, messages = _sorted_by_time(log_time_ns, messages)
    n = len(messages)
    columns: dict[str, np.ndarray] = {}
    for name in _TRUTH_SCALARS:
        columns[name] = np.fromiter((getattr(m, name) for m in messages), dtype=np.float64, count=n)
    for name in _TRUTH_OPTIONAL:
        columns[name] = np.fromiter(
            (getattr(m, name) if m.HasField(name) else np.nan for m in messages), dtype=np.float64, count=n
        )
    velocity = _vectors(messages, "velocity_ned_mps", "xyz")
    columns["velocity_ned_mps"] = velocity if velocity is not None else np.full((n, 3), np.nan)
    return TruthArrays(log_time_ns=log_time_ns, **columns)
