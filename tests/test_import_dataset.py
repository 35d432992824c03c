"""trainer import-dataset: real flights CSV -> MCAP -> arrays, every trap of DATA.md, the committed logs."""

from __future__ import annotations

import csv
import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.flight import FlightLog
from quadnet.runtime.flightlog import message_counts, read_flight, read_flight_meta
from quadnet.runtime.flightlog.foxglove import is_foxglove_topic
from quadnet.trainer.cli import main
from quadnet.trainer.importer import find_flights, import_dataset, import_flight, path_number
from quadnet.trainer.offsets import estimate_offset, imu_attitude

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "data" / "flights"
RLM = "\u200f"


def csv_values(path: Path) -> tuple[list[str], np.ndarray, list[str]]:
    """Header, float64 rows and raw lines of a CSV file, parsed independently of the importer."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header = [h.strip() for h in rows[0]]
    return header, np.array([[float(x) for x in r] for r in rows[1:]]), path.read_text().splitlines()[1:]


def import_one(root: Path, folder: str, number: int, out: Path) -> FlightLog:
    flight = next(f for f in find_flights(root) if (f.folder, f.number) == (folder, number))
    import_flight(flight, out)
    return read_flight(flight.out_path(out))


def flight_dir(root: Path, top: str, number: int) -> Path:
    return next(p for p in (root / top).iterdir() if path_number(p.name) == number)


def check_against_csv(log: FlightLog, directory: Path) -> None:
    """Every kept row of every file equals the CSV (exactly: float64 on both sides); every source row is
    either in the log or counted as dropped."""
    meta = log.meta
    for imu_id, imu in log.imus.items():
        name = f"IMU_{imu_id}.csv"
        header, values, _ = csv_values(directory / name)
        assert meta["rows"][name] == len(values)
        assert len(imu) == len(values) - sum(meta["dropped_by_file"].get(name, {}).values())
        rows = imu.packet_counter.astype(np.int64)  # the 0-based source row of each sample
        col = {h: i for i, h in enumerate(header)}
        t_us = np.rint(values[rows, col["time"]] * 1e6).astype(np.int64)
        t_us[t_us < 0] += 1 << 32  # the one wrapped clock (Vertical path 21)
        np.testing.assert_array_equal(imu.log_time_ns, t_us * 1000)
        np.testing.assert_array_equal(
            imu.euler_deg, values[rows][:, [col["Euler_X"], col["Euler_Y"], col["Euler_Z"]]]
        )
        np.testing.assert_array_equal(imu.acc, values[rows][:, [col["Acc_X"], col["Acc_Y"], col["Acc_Z"]]])
        np.testing.assert_array_equal(imu.gyr, values[rows][:, [col["Gyr_X"], col["Gyr_Y"], col["Gyr_Z"]]])
        np.testing.assert_allclose(imu.acc.astype(np.float32), values[rows][:, 4:7].astype(np.float32))
    header, gt, _ = csv_values(directory / "GT.csv")
    col = {h: i for i, h in enumerate(header)}
    truth = log.truth
    assert truth is not None and len(truth) == len(gt) - sum(
        meta["dropped_by_file"].get("GT.csv", {}).values()
    )
    np.testing.assert_array_equal(
        truth.log_time_ns, np.rint(gt[:, col["time"]] * 1e6).astype(np.int64) * 1000
    )
    for csv_name, field in {
        "distance(meters)": "home_distance_m",
        "speed(m/s)": "speed_mps",
        "compass_heading(degrees)": "heading_deg",
        "pitch(degrees)": "pitch_deg",
        "roll(degrees)": "roll_deg",
        "height_above_takeoff(meters)": "height_m",
        "North": "north_m",
        "East": "east_m",
        "Down": "down_m",
    }.items():
        np.testing.assert_array_equal(getattr(truth, field), gt[:, col[csv_name]])
    if (directory / "GTExtended.csv").exists():
        header, ext, _ = csv_values(directory / "GTExtended.csv")
        col = {h: i for i, h in enumerate(header)}
        np.testing.assert_array_equal(truth.source_time_ms, ext[:, col["time(millisecond)"]])
        np.testing.assert_array_equal(truth.latitude_deg, ext[:, col["latitude"]])
        np.testing.assert_array_equal(truth.longitude_deg, ext[:, col["longitude"]])
        np.testing.assert_array_equal(truth.altitude_msl_m, ext[:, col["altitude_above_seaLevel(meters)"]])
        speeds = ext[:, [col["xSpeed(m/s)"], col["ySpeed(m/s)"], col["zSpeed(m/s)"]]]
        np.testing.assert_array_equal(truth.velocity_ned_mps, speeds)
        # the columns both files carry are equal, so GT.csv's copy stands for them
        np.testing.assert_array_equal(ext[:, col["North"]], truth.north_m)


# ------------------------------------------------------------------------------------- real flights


@pytest.fixture(scope="module")
def small_real_flights(
    shared_dataset: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, FlightLog]:
    """The shortest flight of each folder, imported from the shared dataset."""
    out = tmp_path_factory.mktemp("flights")
    picks = {"horizontal": 12, "vertical": 11, "straight": 3}
    return {folder: import_one(shared_dataset, folder, n, out) for folder, n in picks.items()}


@pytest.mark.parametrize(
    ("folder", "top", "number"),
    [("horizontal", "Horizontal", 12), ("vertical", "Vertical", 11), ("straight", "StraightLine", 3)],
)
def test_round_trip_real_flight(
    small_real_flights: dict[str, FlightLog], shared_dataset: Path, folder: str, top: str, number: int
) -> None:
    log = small_real_flights[folder]
    assert log.meta["folder"] == folder and log.meta["path"] == number and log.meta["imu_count"] == 4
    check_against_csv(log, flight_dir(shared_dataset, top, number))


def test_velocity_columns_are_north_east_down(small_real_flights: dict[str, FlightLog]) -> None:
    """xSpeed/ySpeed follow the derivative of North/East (the sign and axis check behind the mapping)."""
    truth = small_real_flights["straight"].truth
    assert truth is not None
    t = truth.log_time_ns / 1e9
    for axis, position in ((0, truth.north_m), (1, truth.east_m)):
        derivative = np.gradient(position, t)
        assert np.sqrt(np.mean((truth.velocity_ned_mps[:, axis] - derivative) ** 2)) < 0.3
        assert np.corrcoef(truth.velocity_ned_mps[:, axis], derivative)[0, 1] > 0.9


def test_patched_rows_with_copied_digits_are_found(shared_dataset: Path, tmp_path: Path) -> None:
    """Vertical path 7 IMU_1 line 2477: a repeated timestamp whose values are edited copies of the
    neighbouring rows' values (not round numbers)."""
    log = import_one(shared_dataset, "vertical", 7, tmp_path)
    (repair,) = [r for r in log.meta["repairs"] if r["kind"] == "patched_duplicate"]
    assert repair["file"] == "IMU_1.csv" and repair["line"] == 2477
    assert "5 carry a neighbouring row's trailing digits" in repair["detail"]
    check_against_csv(log, flight_dir(shared_dataset, "Vertical", 7))


# --------------------------------------------------------------------------------- the traps (fixtures)


@pytest.fixture(scope="module")
def fixture_logs(fixture_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fixture_flights")
    import_dataset(fixture_dataset, out)
    return out


def test_invisible_folder_names(fixture_dataset: Path, fixture_logs: Path) -> None:
    flights = {(f.folder, f.number): f for f in find_flights(fixture_dataset)}
    assert set(flights) == {("horizontal", 4), ("vertical", 21), ("straight", 1)}
    assert flights["vertical", 21].directory.name == f"{RLM}{RLM}path_21"
    meta = read_flight_meta(fixture_logs / "vertical" / "path_21.mcap")
    assert meta["source_dir"] == f"{RLM}{RLM}path_21" and meta["path"] == 21
    assert (
        path_number(f"{RLM}{RLM}path_7") == 7 and path_number("path_x") is None and path_number("RAW") is None
    )


def test_clock_wrap(fixture_dataset: Path, fixture_logs: Path) -> None:
    log = read_flight(fixture_logs / "vertical" / "path_21.mcap")
    imu = log.imus[1]
    assert len(imu) == 700 and np.all(np.diff(imu.log_time_ns) > 0)
    np.testing.assert_array_equal(imu.packet_counter, np.arange(700))
    # CSV line 682 reads -4289.300856 s: -4289300856 us + 2^32 us = 5.666440 s, one step after 5.658107 s
    assert imu.log_time_ns[679] == 5_658_107_000 and imu.log_time_ns[680] == 5_666_440_000
    np.testing.assert_array_equal(imu.sensor_time_us, imu.log_time_ns // 1000)
    (wrap,) = [r for r in log.meta["repairs"] if r["kind"] == "clock_wrap"]
    assert wrap["file"] == "IMU_1.csv" and wrap["line"] == 682 and "-4289.300856" in wrap["detail"]
    assert log.meta["dropped"] == {}


def test_single_imu_flight(fixture_logs: Path) -> None:
    log = read_flight(fixture_logs / "vertical" / "path_21.mcap")
    assert list(log.imus) == [1] and log.meta["imu_count"] == 1 and log.meta["imu_ids"] == [1]
    counts = message_counts(log.path)
    assert {t: n for t, n in counts.items() if not is_foxglove_topic(t)} == {"imu/1": 700, "truth": 59}
    assert (
        counts["foxglove/truth_pose"] == 59
    )  # one Foxglove pose per fix (quadnet.runtime.flightlog.foxglove)


def test_patched_duplicates(fixture_dataset: Path, fixture_logs: Path) -> None:
    log = read_flight(fixture_logs / "horizontal" / "path_04.mcap")
    assert log.meta["dropped"] == {"patched_duplicate": 2}
    assert log.meta["dropped_by_file"] == {"IMU_4.csv": {"patched_duplicate": 2}}
    lines = (fixture_dataset / "Horizontal" / "path_4" / "IMU_4.csv").read_text().splitlines()
    patched = [r for r in log.meta["repairs"] if r["kind"] == "patched_duplicate"]
    assert [r["line"] for r in patched] == [24, 51]
    assert [r["row"] for r in patched] == [lines[23], lines[50]]  # kept verbatim
    assert lines[23].endswith(",-4,-0.8,3,-1,-7,0.5")
    imu = log.imus[4]
    assert len(imu) == 72 - 2 and 22 not in imu.packet_counter and 49 not in imu.packet_counter
    # the real gap stays a gap: two sample periods between the rows around each patch
    steps = np.diff(imu.log_time_ns)
    assert steps.max() == 16_666_000 and np.count_nonzero(steps > 9_000_000) == 2
    assert [len(log.imus[k]) for k in (1, 2, 3)] == [72, 72, 72]
    check_against_csv(log, fixture_dataset / "Horizontal" / "path_4")


def test_nan_and_infinity_rows_are_dropped_and_counted(fixture_dataset: Path, tmp_path: Path) -> None:
    src = tmp_path / "src"
    shutil.copytree(fixture_dataset / "Horizontal", src / "Horizontal")
    path = src / "Horizontal" / "path_4" / "IMU_2.csv"
    lines = path.read_text().splitlines()
    # the way the DOT7 export of the same experiment carries it: NaN acc, Infinity gyro
    fields = lines[10].split(",")
    lines[10] = ",".join(fields[:4] + [" NaN"] * 3 + [" Infinity"] * 2 + ["-Infinity"])
    lines[30] = lines[30].rsplit(",", 1)[0] + ",nan"
    path.write_text("\n".join(lines) + "\n")
    (log_meta,) = import_dataset(src, tmp_path / "out")
    assert log_meta["dropped"] == {"non_finite": 2, "patched_duplicate": 2}
    log = read_flight(tmp_path / "out" / "horizontal" / "path_04.mcap")
    assert (
        len(log.imus[2]) == 70
        and 9 not in log.imus[2].packet_counter
        and 29 not in log.imus[2].packet_counter
    )
    kept = [r["row"] for r in log.meta["repairs"] if r["kind"] == "non_finite"]
    assert kept == [lines[10], lines[30]]
    assert np.isfinite(log.imus[2].acc).all() and np.isfinite(log.imus[2].gyr).all()


def test_gtextended_join(fixture_dataset: Path, fixture_logs: Path, tmp_path: Path) -> None:
    log = read_flight(fixture_logs / "straight" / "path_01.mcap")
    check_against_csv(log, fixture_dataset / "StraightLine" / "path_1")
    assert log.truth is not None and np.isfinite(log.truth.latitude_deg).all()
    assert log.truth.source_time_ms[0] == 56100 and log.meta["rows"]["GTExtended.csv"] == 21
    # a GTExtended row whose clock disagrees with GT.csv by more than 1 ms is not joined, and counted
    src = tmp_path / "src" / "StraightLine" / "path_1"
    shutil.copytree(fixture_dataset / "StraightLine" / "path_1", src)
    lines = (src / "GTExtended.csv").read_text().splitlines()
    fields = lines[6].split(",")
    lines[6] = ",".join([str(int(fields[0]) + 5), *fields[1:]])
    (src / "GTExtended.csv").write_text("\n".join(lines) + "\n")
    (meta,) = import_dataset(tmp_path / "src", tmp_path / "out")
    assert meta["dropped"] == {"gtextended_mismatch": 1}
    truth = read_flight(tmp_path / "out" / "straight" / "path_01.mcap").truth
    assert truth is not None and len(truth) == 21  # the GT.csv row itself stays
    assert np.isnan(truth.latitude_deg[5]) and np.isfinite(np.delete(truth.latitude_deg, 5)).all()


def test_import_is_deterministic(fixture_dataset: Path, fixture_logs: Path, tmp_path: Path) -> None:
    import_dataset(fixture_dataset, tmp_path)
    for first in sorted(fixture_logs.rglob("*.mcap")):
        second = tmp_path / first.relative_to(fixture_logs)
        assert hashlib.sha256(first.read_bytes()).digest() == hashlib.sha256(second.read_bytes()).digest()


def test_log_times_never_decrease_across_topics(fixture_logs: Path) -> None:
    from quadnet.runtime.flightlog import iter_messages

    previous, topics_at_10_7s = -1, []
    for m in iter_messages(fixture_logs / "horizontal" / "path_04.mcap"):
        assert m.log_time_ns >= previous
        previous = m.log_time_ns
        if m.log_time_ns == 10_700_000_000:
            topics_at_10_7s.append(m.topic)
    assert topics_at_10_7s == ["truth"]  # the truth row at 10.7 s; IMU rows sit at 10.699572 s etc.


# ------------------------------------------------------------------------------------ time offsets


def test_offset_estimate_follows_a_known_shift() -> None:
    log = read_flight(COMMITTED / "horizontal" / "path_01.mcap")
    assert log.truth is not None
    truth_t = log.truth.log_time_ns / 1e9
    truth_rp = np.stack([log.truth.roll_deg, log.truth.pitch_deg], axis=1)
    imu_t = [imu.log_time_ns / 1e9 for imu in log.imus.values()]
    imu_rp = [imu_attitude(imu.euler_deg) for imu in log.imus.values()]
    base = estimate_offset(truth_t, truth_rp, imu_t, imu_rp)
    assert abs(base.offset_s - 0.66) < 0.04 and base.correlation > 0.99 and not base.at_limit
    shifted = estimate_offset(truth_t, truth_rp, [t - 0.25 for t in imu_t], imu_rp)
    assert abs(shifted.offset_s - (base.offset_s - 0.25)) < 0.005
    # without the pitch sign flip the pitch channel fights the roll channel
    wrong = estimate_offset(truth_t, truth_rp, imu_t, [rp * [1.0, -1.0] for rp in imu_rp])
    assert wrong.correlation < base.correlation - 0.05


HORIZONTAL_SESSIONS = [
    (range(1, 2), 0.66),
    (range(2, 6), 0.06),
    (range(6, 8), 0.16),
    (range(8, 16), 0.40),
    (range(16, 22), -0.36),
    (range(22, 28), -0.65),
]  # DATA.md, IMU lags GT when positive


def test_committed_offsets_match_data_md() -> None:
    for path in sorted(COMMITTED.glob("*/*.mcap")):
        meta = read_flight_meta(path)
        offset, folder = meta["imu_to_truth_offset_s"], meta["folder"]
        if folder == "horizontal":
            (expected,) = [v for paths, v in HORIZONTAL_SESSIONS if meta["path"] in paths]
            assert abs(offset - expected) < 0.03, path
            assert meta["offset_correlation"] > 0.999, path
        elif folder == "vertical":
            assert abs(offset) < 0.085 and meta["offset_correlation"] > 0.99, path
        else:  # StraightLine: the sensors are offset from each other; IMU 1 alone is within 0.08 s
            assert abs(meta["imu_offsets_s"]["1"]) < 0.08 and meta["offset_correlation"] > 0.95, path


# ------------------------------------------------------------------------------ the committed logs


def test_every_flight_has_its_committed_log_with_all_rows(shared_dataset: Path) -> None:
    flights = find_flights(shared_dataset)
    assert len(flights) == 57
    for flight in flights:
        path = flight.out_path(COMMITTED)
        assert path.is_file(), (
            f"{path} missing: run `trainer import-dataset {shared_dataset} --out data/flights`"
        )
        meta = read_flight_meta(path)
        assert meta["source_dir"] == flight.directory.name
        counts = message_counts(path)
        for name, rows in meta["rows"].items():
            lines = (flight.directory / name).read_bytes().count(b"\n")
            assert rows == lines - 1, (path, name)
        dropped = {name: sum(d.values()) for name, d in meta["dropped_by_file"].items()}
        for imu_id in meta["imu_ids"]:
            name = f"IMU_{imu_id}.csv"
            assert counts[f"imu/{imu_id}"] == meta["rows"][name] - dropped.get(name, 0), (path, name)
        assert counts["truth"] == meta["rows"]["GT.csv"] - dropped.get("GT.csv", 0)
        contract = sorted(t for t in counts if not is_foxglove_topic(t))
        assert contract == sorted([f"imu/{k}" for k in meta["imu_ids"]] + ["truth"])
        assert counts["foxglove/truth_pose"] == counts["truth"], path
    assert {p.relative_to(COMMITTED) for p in COMMITTED.glob("*/*.mcap")} == {
        f.out_path(COMMITTED).relative_to(COMMITTED) for f in flights
    }


# ---------------------------------------------------------------------------------------- errors


def test_missing_or_empty_source(tmp_path: Path) -> None:
    with pytest.raises(QuadnetError, match="does not exist"):
        import_dataset(tmp_path / "missing", tmp_path / "out")
    (tmp_path / "empty" / "Horizontal" / "RAW").mkdir(parents=True)
    with pytest.raises(QuadnetError, match="no flights found"):
        import_dataset(tmp_path / "empty", tmp_path / "out")
    flight = tmp_path / "broken" / "Vertical" / "path_3"
    flight.mkdir(parents=True)
    (flight / "GT.csv").write_text("time,North\n0,0\n")
    with pytest.raises(QuadnetError, match=r"needs IMU_K\.csv files and GT\.csv"):
        import_dataset(tmp_path / "broken", tmp_path / "out")


def test_cli_error_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["import-dataset", "/nonexistent", "--out", "/tmp/never-written"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(
        "trainer: error: dataset folder /nonexistent does not exist"
    )
