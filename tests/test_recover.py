"""Crash-safe recordings: a real runtime killed with SIGKILL mid-run leaves a ``.partial`` recording that
holds all but about the last second, ``runtime recover`` makes it a complete log that ``runtime --replay``
plays, and what is not a log at all is one error line."""

from __future__ import annotations

import re
import signal
import time
from pathlib import Path

import pytest
from _runtime_support import HORIZONTAL_04, Proc, need_flight, need_models

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.flightlog import RECORDING_FLUSH_EVERY_NS as FLUSH_EVERY_NS
from quadnet.runtime.flightlog import iter_messages, read_flight, read_flight_meta, topic_summary
from quadnet.runtime.flightlog.recover import salvage

EPOCH_LINE = re.compile(r"^epoch\s+(\d+)\s")


@pytest.fixture(scope="module")
def killed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int, int]:
    """(the partial recording, the epochs the runtime had printed, the wall clock at the kill in ns):
    flight 4 at twice real time, recorded, SIGKILLed after 6 epochs."""
    out = tmp_path_factory.mktemp("killed") / "run.mcap"
    args = ["--models", str(need_models()), "--mode", "rda", "--replay", str(need_flight(HORIZONTAL_04))]
    rt = Proc([*args, "--speed", "2", "--record", str(out)])
    try:
        rt.wait_for(r"^epoch\s+6\s", timeout_s=60, stream="stdout")
        rt.signal(signal.SIGKILL)
        killed_ns = time.time_ns()
        assert rt.wait(10) == -signal.SIGKILL
    finally:
        rt.kill()
    printed = sum(1 for line in rt.stdout if EPOCH_LINE.match(line))
    assert not out.exists()
    return out.with_name(out.name + ".partial"), printed, killed_ns


def test_a_killed_recording_loses_about_a_second(killed: tuple[Path, int, int]) -> None:
    partial, printed, killed_ns = killed
    with pytest.raises(QuadnetError, match=r"unfinished .* `runtime recover "):
        read_flight(partial)
    found = salvage(partial)
    assert not found.complete and found.chunks >= 3 and found.by_topic["position"] >= 1
    last_s = (killed_ns - found.messages[-1].log_time) / 1e9
    # A chunk reaches the disk once its first message is FLUSH_EVERY_NS old: what is lost is that much
    # and the time since the last message (a loaded machine adds scheduling delay; bound it at 2 s).
    assert last_s < FLUSH_EVERY_NS / 1e9 + 1.0, last_s
    # At twice real time, a second of run time is two epochs.
    assert printed - found.by_topic["position"] <= 2 * 2 + 1, (printed, found.by_topic)


def test_runtime_recover_makes_a_complete_log_that_replays(
    killed: tuple[Path, int, int], tmp_path: Path
) -> None:
    partial, _, _ = killed
    out = tmp_path / "recovered.mcap"
    rec = Proc(["recover", str(partial), "-o", str(out)])
    assert rec.wait(60) == 0, rec.output()
    found = salvage(partial)
    summary = "\n".join(rec.stdout)
    assert (
        f"recovered {len(found.messages)} messages (" in summary
        and f"position {found.by_topic['position']}" in summary
    )
    assert re.search(r"^lost: (the \d+ bytes after offset \d+|nothing on disk) \(", summary, re.M), summary
    assert partial.exists()  # kept
    # complete: the strict reader checks every CRC and the footer
    log = read_flight(out)
    assert sum(len(v) for v in log.imus.values()) == sum(
        n for t, n in found.by_topic.items() if t.startswith("imu/")
    )
    assert {t: n for t, (_, n) in topic_summary(out).items()} == found.by_topic
    meta = read_flight_meta(out)
    assert meta["recorded_by"] == "runtime --record"
    recovered = list(iter_messages(out, ["position"]))
    salvaged = [m for m in found.messages if found.channels[m.channel_id].topic == "position"]
    assert [m.log_time_ns for m in recovered] == [m.log_time for m in salvaged]
    # and it plays
    args = ["--models", str(need_models()), "--mode", "rda", "--replay", str(out), "--max"]
    replay = Proc(args)
    assert replay.wait(60) == 0, replay.output()
    assert any(line.startswith("summary ") for line in replay.stdout), replay.output()
    # a second recovery into the same file is refused, in one line
    again = Proc(["recover", str(partial), "-o", str(out)])
    assert again.wait(30) == 2 and [line for line in again.stderr if line] == [
        f"runtime: error: {out} exists already; give another -o OUT.mcap or remove it"
    ]


def test_a_recording_cut_mid_chunk_keeps_the_chunks_before(
    killed: tuple[Path, int, int], tmp_path: Path
) -> None:
    partial, _, _ = killed
    data = partial.read_bytes()
    cut = tmp_path / "cut.mcap.partial"
    cut.write_bytes(data[: len(data) * 2 // 3])
    rec = Proc(["recover", str(cut)])
    assert rec.wait(60) == 0, rec.output()
    whole, part = salvage(partial), salvage(cut)
    assert 0 < len(part.messages) < len(whole.messages) and part.lost_bytes > 0
    assert read_flight(tmp_path / "cut.mcap").imus  # the default output: the name without .partial


@pytest.mark.parametrize(
    ("content", "why"),
    [
        (b"", "is empty"),
        (b"this is not a flight log at all, just bytes" * 10, "is not an MCAP flight log"),
        (b"\x89MCAP0\r\n\x01\x20\x00\x00", "holds no recoverable message"),
    ],
)
def test_what_is_not_a_log_is_one_error_line(content: bytes, why: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap.partial"
    path.write_bytes(content)
    rec = Proc(["recover", str(path)])
    assert rec.wait(30) == 2, rec.output()
    lines = [line for line in rec.stderr if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("runtime: error: ") and why in lines[0], lines
    assert not (tmp_path / "bad.mcap").exists()


def crafted_partial(tmp_path: Path, tail: bytes) -> tuple[Path, int]:
    """A real unfinished recording (two chunks of IMU samples, as a killed run leaves), then ``tail``;
    returns (its path, the samples in it)."""
    from mcap.data_stream import RecordBuilder  # noqa: F401  (the crafted records below)

    from quadnet.contract.messages_pb2 import ImuSample, Vector3
    from quadnet.runtime.flightlog import FlightLogWriter

    writer = FlightLogWriter(tmp_path / "src.mcap", flush_every_ns=1)
    for j in range(3):
        writer.write("imu/1", j, ImuSample(imu_id=1, sensor_time_us=j, acc=Vector3(z=9.8), gyr=Vector3()))
    writer._file.flush()
    data = writer.partial_path.read_bytes()
    writer.abandon()
    path = tmp_path / "crafted.mcap.partial"
    path.write_bytes(data + tail)
    return path, 2  # the third sample's chunk is still open


def chunk_bytes(records: bytes, compress: bool) -> bytes:
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk

    data = zstandard.ZstdCompressor(write_content_size=False).compress(records) if compress else records
    b = RecordBuilder()
    Chunk(
        message_start_time=0,
        message_end_time=0,
        uncompressed_size=len(records),
        uncompressed_crc=0,
        compression="zstd" if compress else "",
        data=data,
    ).write(b)
    return b.end()


def message_records(n: int, channel_id: int) -> bytes:
    from mcap.data_stream import RecordBuilder
    from mcap.records import Message

    b = RecordBuilder()
    for _ in range(n):
        Message(channel_id=channel_id, sequence=0, log_time=10, publish_time=0, data=b"x").write(b)
    return b.end()


def test_c2_bug9_a_message_of_an_undeclared_channel_is_skipped_not_a_traceback(tmp_path: Path) -> None:
    """Campaign 2, bug 9: a crafted partial whose chunk names a channel never declared (before: a KeyError
    traceback): the declared messages are recovered, the others counted and said."""
    path, good = crafted_partial(tmp_path, chunk_bytes(message_records(5, channel_id=77), compress=False))
    rec = Proc(["recover", str(path)])
    assert rec.wait(60) == 0, rec.output()
    out = "\n".join(rec.output())
    assert f"recovered {good} messages (imu/1 {good})" in out, out
    assert "skipped: 5 messages (5 of an undeclared channel)" in out and "Traceback" not in out
    assert sum(len(v.acc) for v in read_flight(tmp_path / "crafted.mcap").imus.values()) == good


def test_c2_bug9_a_chunk_that_claims_gigabytes_is_refused_before_it_is_decompressed(tmp_path: Path) -> None:
    """A few KB of zstd that expand to a million message records (before: a 34 KB crafted partial took
    `runtime recover` to 2.16 GB): the chunk is refused by its claim, what came before is recovered."""
    bomb = chunk_bytes(message_records(1_000_000, channel_id=1), compress=True)
    assert len(bomb) < 100_000
    path, good = crafted_partial(tmp_path, bomb)
    found = salvage(path)
    assert len(found.messages) == good and "claims" in found.stopped_by, found.stopped_by
    rec = Proc(["recover", str(path)])
    assert rec.wait(60) == 0, rec.output()
    assert any("lost: the " in line and "claims" in line for line in rec.stdout), rec.output()
