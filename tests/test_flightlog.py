"""quadnet.runtime.flightlog: the MCAP writer and reader, on messages made from real recorded rows."""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path

import numpy as np
import pytest

from quadnet.contract.messages_pb2 import GroundTruth, ImuSample, Quaternion, Vector3
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.flightlog import (
    FlightLogWriter,
    decode_metadata,
    encode_metadata,
    iter_messages,
    message_counts,
    read_flight,
    read_flight_meta,
)

ROOT = Path(__file__).resolve().parents[1]


def real_rows(fixture_dataset: Path, n: int = 60) -> list[list[float]]:
    """The first rows of a real IMU file: time, Euler x3, Acc x3, Gyr x3."""
    with open(fixture_dataset / "StraightLine" / "path_1" / "IMU_1.csv", newline="") as f:
        rows = list(csv.reader(f))[1 : n + 1]
    return [[float(x) for x in row] for row in rows]


def write_log(path: Path, rows: list[list[float]], imu_ids: tuple[int, ...] = (1, 2)) -> None:
    """The rows as two IMUs (the second one with quaternion and mag instead of Euler) and a truth row
    every 12 samples, all at the same log times, the way the importer writes a flight."""
    with FlightLogWriter(path) as writer:
        writer.add_metadata(
            "flight", encode_metadata({"folder": "straight", "path": "1", "imu_ids": list(imu_ids)})
        )
        for k, row in enumerate(rows):
            t_ns = round(row[0] * 1e6) * 1000
            for imu_id in imu_ids:
                msg = ImuSample(
                    imu_id=imu_id,
                    timestamp_ns=t_ns,
                    sensor_time_us=t_ns // 1000,
                    packet_counter=k,
                    acc=Vector3(x=row[4], y=row[5], z=row[6]),
                    gyr=Vector3(x=row[7], y=row[8], z=row[9]),
                )
                if imu_id == 1:
                    msg.euler_deg.CopyFrom(Vector3(x=row[1], y=row[2], z=row[3]))
                else:
                    msg.quat.CopyFrom(Quaternion(w=1.0, x=row[1] / 100, y=row[2] / 100, z=row[3] / 1000))
                    if k % 2 == 0:  # mag on every other sample only: the reader fills NaN in between
                        msg.mag.CopyFrom(Vector3(x=row[4], y=row[5], z=row[6]))
                writer.write(f"imu/{imu_id}", t_ns, msg)
            if k % 12 == 0:
                writer.write("truth", t_ns, GroundTruth(timestamp_ns=t_ns, north_m=row[4], height_m=row[5]))


def test_round_trip_arrays(tmp_path: Path, fixture_dataset: Path) -> None:
    rows = real_rows(fixture_dataset)
    path = tmp_path / "flight.mcap"
    write_log(path, rows)
    log = read_flight(path)
    data = np.array(rows)
    assert list(log.imus) == [1, 2]
    one, two = log.imus[1], log.imus[2]
    np.testing.assert_array_equal(one.log_time_ns, np.rint(data[:, 0] * 1e6).astype(np.int64) * 1000)
    np.testing.assert_array_equal(one.acc, data[:, 4:7])  # float64 in, float64 out: exact
    np.testing.assert_array_equal(one.gyr, data[:, 7:10])
    np.testing.assert_array_equal(one.euler_deg, data[:, 1:4])
    np.testing.assert_array_equal(one.packet_counter, np.arange(len(rows), dtype=np.uint32))
    assert one.sensor_time_us.dtype == np.uint32 and one.quat is None and one.mag is None
    assert two.euler_deg is None
    np.testing.assert_array_equal(two.quat[:, 0], 1.0)
    assert np.isnan(two.mag[1::2]).all() and np.array_equal(two.mag[::2], data[::2, 4:7])
    assert log.truth is not None and len(log.truth) == len(range(0, len(rows), 12))
    np.testing.assert_array_equal(log.truth.north_m, data[::12, 4])
    assert np.isnan(log.truth.home_distance_m).all() and np.isnan(log.truth.velocity_ned_mps).all()
    assert log.meta == {"folder": "straight", "path": 1, "imu_ids": [1, 2]}
    assert log.name == "straight/path_01" and log.imu_to_truth_offset_s == 0.0
    assert message_counts(path) == {"imu/1": len(rows), "imu/2": len(rows), "truth": 5}


def test_iter_messages_in_log_time_order_with_stable_ties(tmp_path: Path, fixture_dataset: Path) -> None:
    path = tmp_path / "flight.mcap"
    write_log(path, real_rows(fixture_dataset, 30))
    messages = list(iter_messages(path))
    times = [m.log_time_ns for m in messages]
    assert times == sorted(times)
    # at one log time: imu/1, imu/2, then truth, as written
    assert [m.topic for m in messages[:3]] == ["imu/1", "imu/2", "truth"]
    assert all(m.message.timestamp_ns == m.log_time_ns for m in messages)
    assert [m.topic for m in iter_messages(path, topics=["truth"])] == ["truth"] * 3


def test_writer_bytes_are_deterministic(tmp_path: Path, fixture_dataset: Path) -> None:
    rows = real_rows(fixture_dataset)
    write_log(tmp_path / "a.mcap", rows)
    write_log(tmp_path / "b.mcap", rows)
    digest = [hashlib.sha256((tmp_path / n).read_bytes()).hexdigest() for n in ("a.mcap", "b.mcap")]
    assert digest[0] == digest[1]


def test_writer_rejects_time_regression_and_type_change(tmp_path: Path) -> None:
    with pytest.raises(QuadnetError, match="log-time order"), FlightLogWriter(tmp_path / "x.mcap") as writer:
        writer.write("imu/1", 2000, ImuSample(imu_id=1))
        writer.write("imu/1", 1000, ImuSample(imu_id=1))
    with (
        pytest.raises(QuadnetError, match=r"carries quadnet\.v1\.ImuSample"),
        FlightLogWriter(tmp_path / "y.mcap") as w,
    ):
        w.write("imu/1", 0, ImuSample(imu_id=1))
        w.write("imu/1", 1, GroundTruth())
    with pytest.raises(QuadnetError, match="must be strings"), FlightLogWriter(tmp_path / "z.mcap") as w:
        w.add_metadata("flight", {"path": 4})  # type: ignore[dict-item]


def test_failed_write_leaves_a_readable_partial_file_and_no_final_file(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError), FlightLogWriter(path) as writer:
        writer.write("imu/1", 5, ImuSample(imu_id=1, timestamp_ns=5))
        raise RuntimeError("crash while recording")
    assert not path.exists()
    partial = read_flight(tmp_path / "run.mcap.partial")
    assert partial.imus[1].log_time_ns.tolist() == [5]


def test_metadata_encoding() -> None:
    values = {
        "folder": "vertical",
        "path": "21",
        "source_dir": "\u200f\u200fpath_21",
        "rows": {"IMU_1.csv": 3229},
    }
    encoded = encode_metadata(values)
    assert all(isinstance(v, str) for v in encoded.values())
    assert decode_metadata(encoded) == {
        "folder": "vertical",
        "path": 21,
        "source_dir": "\u200f\u200fpath_21",
        "rows": {"IMU_1.csv": 3229},
    }


@pytest.fixture
def committed_log(tmp_path: Path) -> Path:
    """A copy of a committed flight log (the test corrupts it)."""
    source = ROOT / "data" / "flights" / "vertical" / "path_21.mcap"
    if not source.is_file():
        pytest.fail(f"{source} is missing: run `trainer import-dataset ../shared/datasets/ansfl-mimu-qdr`")
    copy = tmp_path / "path_21.mcap"
    copy.write_bytes(source.read_bytes())
    return copy


def test_truncated_log_is_a_clear_error(committed_log: Path) -> None:
    data = committed_log.read_bytes()
    committed_log.write_bytes(data[: len(data) // 2])
    for reader in (read_flight, read_flight_meta, message_counts, lambda p: list(iter_messages(p))):
        with pytest.raises(QuadnetError, match=r"path_21\.mcap is corrupt or truncated"):
            reader(committed_log)


def test_flipped_byte_fails_the_crc(committed_log: Path) -> None:
    data = bytearray(committed_log.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside the (only) compressed chunk
    committed_log.write_bytes(bytes(data))
    with pytest.raises(QuadnetError, match="corrupt or truncated"):
        read_flight(committed_log)
    with pytest.raises(QuadnetError, match="corrupt or truncated"):
        list(iter_messages(committed_log))


def test_missing_or_non_mcap_file(tmp_path: Path) -> None:
    with pytest.raises(QuadnetError, match="does not exist"):
        read_flight(tmp_path / "nope.mcap")
    with pytest.raises(QuadnetError, match="does not exist"):
        list(iter_messages(tmp_path / "nope.mcap"))
    text = tmp_path / "notes.mcap"
    text.write_text("time,Acc_X\n0,1\n")
    with pytest.raises(QuadnetError, match="corrupt or truncated"):
        read_flight(text)


def test_committed_log_reads_back_with_crc_validation() -> None:
    path = ROOT / "data" / "flights" / "horizontal" / "path_04.mcap"
    log = read_flight(path)
    assert log.name == "horizontal/path_04" and list(log.imus) == [1, 2, 3, 4]
    assert log.meta["license"] == "CC BY 4.0" and "2310.13452" in log.meta["citation"]
    for imu in log.imus.values():
        assert np.all(np.diff(imu.log_time_ns) > 0)
        np.testing.assert_array_equal(imu.sensor_time_us, (imu.log_time_ns // 1000) % (1 << 32))
        assert imu.euler_deg is not None and imu.quat is None and imu.mag is None
    assert log.truth is not None and np.all(np.diff(log.truth.log_time_ns) > 0)
    assert np.isfinite(log.truth.home_distance_m).all() and np.isnan(log.truth.latitude_deg).all()
