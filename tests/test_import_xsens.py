"""trainer import-xsens on real Xsens DOT exports (StraightLine/RAW of the dataset)."""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path

import numpy as np
import pytest

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.flightlog import message_counts, read_flight, read_flight_meta
from quadnet.trainer.cli import main
from quadnet.trainer.xsens import import_xsens

ROOT = Path(__file__).resolve().parents[1]
SESSION_2 = (  # argument order = IMU ids 1..4
    "Xsens DOT1_D422CD003EBC_20220707_111438.csv",
    "Xsens DOT2_D422CD003B0C_20220707_111437.csv",
    "Xsens DOT4_D422CD003ED6_20220707_111438.csv",
    "Xsens DOT7_D422CD004217_20220707_111437.csv",
)
WRAP = 1 << 32


@pytest.fixture
def exports(fixture_dataset: Path) -> list[Path]:
    return [fixture_dataset / "StraightLine" / "RAW" / name for name in SESSION_2]


def stf_and_values(path: Path) -> tuple[list[str], np.ndarray]:
    """Header and rows (trailing empty cell removed), parsed independently of the importer."""
    with open(path, newline="") as f:
        rows = [[c.strip() for c in r if c.strip() != ""] for r in csv.reader(f)]
    return rows[0], np.array([[float(x) for x in r] for r in rows[1:]])


def test_real_exports(exports: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "session.mcap"
    meta = import_xsens(exports, out, {})
    log = read_flight(out)
    assert list(log.imus) == [1, 2, 3, 4] and log.truth is None and log.folder == "xsens"
    assert meta["rows"] == {SESSION_2[0]: 150, SESSION_2[1]: 150, SESSION_2[2]: 150, SESSION_2[3]: 158}
    assert meta["dropped"] == {"non_finite": 1}
    (nan_row,) = [r for r in meta["repairs"] if r["kind"] == "non_finite"]
    assert (
        nan_row["file"] == SESSION_2[3]
        and nan_row["line"] == 156
        and "NaN, NaN, NaN, Infinity" in nan_row["row"]
    )
    assert [s["tag"] for s in meta["sensors"]] == ["Xsens DOT1", "Xsens DOT2", "Xsens DOT4", "Xsens DOT7"]
    assert meta["sensors"][0]["address"] == "D422CD003EBC" and meta["session"] == "20220707_111437"
    assert log.imus[3].mag is None  # the DOT4 exports have no Mag columns
    assert all(log.imus[k].mag is not None for k in (1, 2, 4))
    first = {}
    for imu_id, path in enumerate(exports, start=1):
        header, values = stf_and_values(path)
        assert header[-3:] == (["Mag_X", "Mag_Y", "Mag_Z"] if imu_id != 3 else ["Gyr_X", "Gyr_Y", "Gyr_Z"])
        values = values[np.all(np.isfinite(values), axis=1)]
        imu = log.imus[imu_id]
        assert len(imu) == len(values)
        np.testing.assert_array_equal(imu.sensor_time_us, values[:, 0].astype(np.uint32))
        np.testing.assert_array_equal(imu.euler_deg, values[:, 1:4])
        np.testing.assert_array_equal(imu.acc, values[:, 4:7])
        np.testing.assert_array_equal(imu.gyr, values[:, 7:10])
        if imu.mag is not None:
            np.testing.assert_array_equal(imu.mag, values[:, 10:13])
        first[imu_id] = int(values[0, 0])
    # aligned by SampleTimeFine: log time = STF - the earliest first STF (DOT2's), on one shared clock
    origin = min(first.values())
    assert origin == 677516336 == meta["sensor_time_origin_us"]
    for imu in log.imus.values():
        np.testing.assert_array_equal(imu.log_time_ns, (imu.sensor_time_us.astype(np.int64) - origin) * 1000)
        assert np.all((imu.log_time_ns // 1000) % 8333 == 0)  # every DOT samples on the same 120 Hz ticks
    assert [int(log.imus[k].log_time_ns[0]) for k in (1, 2, 3, 4)] == [66_664_000, 0, 24_999_000, 16_666_000]
    assert meta["notes"] and "first sample's Acc and Gyr are all zero" in meta["notes"][0]


def test_deterministic(exports: list[Path], tmp_path: Path) -> None:
    import_xsens(exports, tmp_path / "a.mcap", {})
    import_xsens(exports, tmp_path / "b.mcap", {})
    assert (
        hashlib.sha256((tmp_path / "a.mcap").read_bytes()).digest()
        == hashlib.sha256((tmp_path / "b.mcap").read_bytes()).digest()
    )


def shifted_copy(path: Path, out: Path, shift_us: int) -> Path:
    """The export with every SampleTimeFine moved by shift_us modulo 2^32 (the uint32 clock wraps)."""
    lines = path.read_text().splitlines()
    rows = [lines[0]]
    for line in lines[1:]:
        stf, rest = line.split(",", 1)
        rows.append(f"{(int(stf) + shift_us) % WRAP},{rest}")
    out.write_text("\n".join(rows) + "\n")
    return out


def test_sample_time_fine_wrap(exports: list[Path], tmp_path: Path) -> None:
    import_xsens(exports[:2], tmp_path / "plain.mcap", {})
    reference = read_flight(tmp_path / "plain.mcap")
    _, dot1 = stf_and_values(exports[0])
    # DOT1 starts 10 us after the wrap, DOT2 (66.7 ms earlier) before it: still aligned
    shift = WRAP - int(dot1[0, 0]) + 10
    copies = [shifted_copy(p, tmp_path / p.name, shift) for p in exports[:2]]
    meta = import_xsens(copies, tmp_path / "wrapped.mcap", {})
    wrapped = read_flight(tmp_path / "wrapped.mcap")
    for imu_id in (1, 2):
        np.testing.assert_array_equal(wrapped.imus[imu_id].log_time_ns, reference.imus[imu_id].log_time_ns)
    (wrap,) = [r for r in meta["repairs"] if r["kind"] == "clock_wrap"]
    assert wrap["file"] == SESSION_2[1] and wrap["line"] == 10  # DOT2 row 8 is the first after the wrap
    assert int(wrapped.imus[1].sensor_time_us[0]) == 10  # sensor time kept as recorded


def test_preamble_packet_counter_and_quaternion(exports: list[Path], tmp_path: Path) -> None:
    """The other layout the DOT app writes: lines before the header, PacketCounter, quaternions."""
    header, values = stf_and_values(exports[2])
    roll, pitch, yaw = (np.radians(values[:, k]) for k in (1, 2, 3))
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll / 2),
        np.sin(roll / 2),
        np.cos(pitch / 2),
        np.sin(pitch / 2),
        np.cos(yaw / 2),
        np.sin(yaw / 2),
    )
    quat = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=1,
    )
    preamble = ["DOT Data Exporter,,", "Device tag:,Xsens DOT4", "Filter profile:,General"]
    lines = [
        *preamble,
        "PacketCounter,SampleTimeFine,Quat_W,Quat_X,Quat_Y,Quat_Z," + ",".join(header[4:10]) + ",",
    ]
    for k, row in enumerate(values):
        cells = [
            str(100 + k),
            str(int(row[0])),
            *(repr(float(q)) for q in quat[k]),
            *(repr(float(v)) for v in row[4:10]),
        ]
        lines.append(",".join(cells) + ", ")
    lines[len(preamble) + 1 + 7] = lines[len(preamble) + 1 + 7].replace(repr(float(quat[7, 1])), "NaN")
    path = tmp_path / "dot4_quat.csv"
    path.write_text("\n".join(lines) + "\n")
    meta = import_xsens([path], tmp_path / "quat.mcap", {"license": "CC BY 4.0"})
    imu = read_flight(tmp_path / "quat.mcap").imus[1]
    keep = np.arange(len(values)) != 7
    assert imu.euler_deg is None and imu.mag is None
    np.testing.assert_array_equal(imu.quat, quat[keep])
    np.testing.assert_array_equal(imu.acc, values[keep, 4:7])
    np.testing.assert_array_equal(imu.packet_counter, 100 + np.flatnonzero(keep))
    assert meta["sensors"][0]["preamble"] == preamble and meta["license"] == "CC BY 4.0"
    assert [r["line"] for r in meta["repairs"]] == [len(preamble) + 2 + 7]


def test_clear_errors(exports: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(QuadnetError, match=r"do not exist: .*missing\.csv"):
        import_xsens([exports[0], tmp_path / "missing.csv"], tmp_path / "x.mcap", {})
    no_time = tmp_path / "no_time.csv"
    no_time.write_text("PacketCounter,Acc_X,Acc_Y,Acc_Z,Gyr_X,Gyr_Y,Gyr_Z,\n1,0,0,9.8,0,0,0,\n")
    with pytest.raises(QuadnetError, match="no SampleTimeFine column"):
        import_xsens([no_time], tmp_path / "x.mcap", {})
    no_header = tmp_path / "notes.csv"
    no_header.write_text("just,some,text\n1,2,3\n")
    with pytest.raises(QuadnetError, match="not a DOT export"):
        import_xsens([no_header], tmp_path / "x.mcap", {})
    capsys.readouterr()  # the progress bars of the calls above
    assert main(["import-xsens", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("trainer: error:")
    assert not (tmp_path / "x.mcap").exists()


def test_cli_writes_the_log(exports: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "session.mcap"
    assert main(["import-xsens", *map(str, exports), "--out", str(out), "--license", "CC BY 4.0"]) == 0
    assert "rows dropped: {'non_finite': 1}" in capsys.readouterr().out
    assert read_flight_meta(out)["license"] == "CC BY 4.0"


@pytest.mark.parametrize("session", ["20220707_111109", "20220707_111437"])
def test_committed_raw_sessions(shared_dataset: Path, session: str) -> None:
    path = ROOT / "data" / "xsens" / f"{session}.mcap"
    meta = read_flight_meta(path)
    counts = message_counts(path)
    for sensor in meta["sensors"]:
        source = shared_dataset / "StraightLine" / "RAW" / sensor["file"]
        rows = source.read_bytes().count(b"\n") - 1
        assert meta["rows"][sensor["file"]] == rows
        dropped = sum(meta["dropped_by_file"].get(sensor["file"], {}).values())
        assert counts[f"imu/{sensor['imu_id']}"] == rows - dropped
