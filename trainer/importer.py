"""`trainer import-dataset SRC --out data/flights`: every flight of the MIMU quadrotor dataset as an MCAP log.

Source layout (see the dataset's DATA.md): ``{Horizontal,Vertical,StraightLine}/path_N/`` with
``IMU_1..4.csv`` (120 Hz), ``GT.csv`` (10 Hz) and, for StraightLine, ``GTExtended.csv``. Output:
``OUT/{horizontal,vertical,straight}/path_NN.mcap`` with topics ``imu/K`` and ``truth`` and a ``flight``
metadata record (see quadnet.runtime.flightlog).

Lossless and honest: every numeric value of every row is written (float64), or the row is dropped,
counted per reason and kept verbatim in the ``repairs`` metadata. Times are rounded to whole
microseconds: the CSV times are microsecond counts printed as float seconds (e.g. 5.633107999999993).
"""

from __future__ import annotations

import argparse
import re
import unicodedata
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.contract.messages_pb2 import GroundTruth, ImuSample, Vector3
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.frames import GeodeticOrigin
from quadnet.runtime.core.timebase import WRAP_US
from quadnet.runtime.core.topics import TRUTH_TOPIC, imu_topic
from quadnet.runtime.flightlog import FLIGHT_METADATA, FlightLogWriter, encode_metadata
from quadnet.runtime.flightlog.foxglove import FoxgloveTopics
from quadnet.trainer.csvtable import Table, clean_times_us, read_table
from quadnet.trainer.offsets import DEFAULT_SEARCH, estimate_offset, imu_attitude

SOURCE = "ansfl/Quadrotor-Dead-Reckoning-with-Multiple-Inertial-Sensors"
LICENSE = "CC BY 4.0"
CITATION = (
    'D. Hurwitz and I. Klein, "Quadrotor Dead Reckoning with Multiple Inertial Sensors", '
    "arXiv preprint arXiv:2310.13452, 2023, https://arxiv.org/abs/2310.13452"
)
# Source folder (normalised, see clean_name) -> output folder.
FOLDERS = {"horizontal": "horizontal", "vertical": "vertical", "straightline": "straight"}
IMU_COLUMNS = ("time", "Euler_X", "Euler_Y", "Euler_Z", "Acc_X", "Acc_Y", "Acc_Z", "Gyr_X", "Gyr_Y", "Gyr_Z")
GT_COLUMNS = {  # CSV header -> GroundTruth field
    "time": "time",
    "distance(meters)": "home_distance_m",
    "speed(m/s)": "speed_mps",
    "compass_heading(degrees)": "heading_deg",
    "pitch(degrees)": "pitch_deg",
    "roll(degrees)": "roll_deg",
    "height_above_takeoff(meters)": "height_m",
    "North": "north_m",
    "East": "east_m",
    "Down": "down_m",
}
# GTExtended.csv header -> GroundTruth field. xSpeed/ySpeed/zSpeed are the north/east/down velocity: on the
# StraightLine flights xSpeed, ySpeed match d(North)/dt, d(East)/dt within 0.05-0.17 m/s RMS, and over the
# whole DJI Airdata log zSpeed correlates -0.97 with d(height)/dt (positive down).
GTX_FIELDS = {
    "time(millisecond)": "source_time_ms",
    "latitude": "latitude_deg",
    "longitude": "longitude_deg",
    "altitude_above_seaLevel(meters)": "altitude_msl_m",
    "xSpeed(m/s)": "velocity_north",
    "ySpeed(m/s)": "velocity_east",
    "zSpeed(m/s)": "velocity_down",
}
GTX_SAME_AS_GT = {  # columns GTExtended repeats from GT.csv: checked equal, stored once
    "North": "North",
    "East": "East",
    "Down": "Down",
    "roll(degrees)": "roll(degrees)",
    "pitch(degrees)": "pitch(degrees)",
    "compass_heading(degrees)": "compass_heading(degrees)",
}
GTX_TIME_TOLERANCE_MS = 1.0
TRUTH_RANK = 1 << 20  # tie-break at equal log times: imu/1..imu/K, then truth


def clean_name(name: str) -> str:
    """A file or folder name without invisible format characters (U+200F ...) or spaces, casefolded."""
    return "".join(c for c in name if unicodedata.category(c)[0] not in "CZ").casefold()


def path_number(name: str) -> int | None:
    match = re.fullmatch(r"path_?(\d+)", clean_name(name))
    return int(match.group(1)) if match else None


@dataclass(frozen=True)
class SourceFlight:
    folder: str  # output folder: horizontal | vertical | straight
    number: int
    directory: Path

    @property
    def relative(self) -> str:
        return f"{self.directory.parent.name}/{self.directory.name}"

    def out_path(self, out: Path) -> Path:
        return out / self.folder / f"path_{self.number:02d}.mcap"


def find_flights(src: Path) -> list[SourceFlight]:
    if not src.is_dir():
        raise QuadnetError(
            f"dataset folder {src} does not exist (expected the MIMU dataset: Horizontal/, Vertical/ ...)"
        )
    flights: list[SourceFlight] = []
    for top in sorted(src.iterdir()):
        folder = FOLDERS.get(clean_name(top.name))
        if folder is None or not top.is_dir():
            continue
        seen: dict[int, Path] = {}
        for sub in sorted(top.iterdir()):
            number = path_number(sub.name)
            if number is None or not sub.is_dir():
                continue  # RAW/, guide files
            if number in seen:
                raise QuadnetError(
                    f"{top}: folders {seen[number].name!r} and {sub.name!r} are both path {number}"
                )
            seen[number] = sub
            flights.append(SourceFlight(folder, number, sub))
    if not flights:
        raise QuadnetError(
            f"no flights found in {src}: expected Horizontal/, Vertical/ or StraightLine/ folders "
            "holding path_N/"
        )
    order = list(FOLDERS.values())
    return sorted(flights, key=lambda f: (order.index(f.folder), f.number))


# ------------------------------------------------------------------------------------------ one flight


@dataclass
class ImuData:
    imu_id: int
    table: Table
    t_us: np.ndarray  # int64, unwrapped flight time


@dataclass
class TruthData:
    table: Table
    t_us: np.ndarray
    extended: dict[str, np.ndarray] | None  # GroundTruth field -> float64 [n] (NaN: no GTExtended row)
    gtx_table: Table | None


def load_imu(path: Path, imu_id: int) -> ImuData:
    table = read_table(path, IMU_COLUMNS)
    return ImuData(imu_id, table, clean_times_us(table, table.column("time"), "time"))


def load_truth(directory: Path) -> TruthData:
    table = read_table(directory / "GT.csv", tuple(GT_COLUMNS))
    t_us = clean_times_us(table, table.column("time"), "time")
    gtx_path = directory / "GTExtended.csv"
    if not gtx_path.exists():
        return TruthData(table, t_us, None, None)
    gtx = read_table(gtx_path, tuple(GTX_FIELDS) + tuple(GTX_SAME_AS_GT))
    return TruthData(table, t_us, join_extended(table, gtx), gtx)


def join_extended(gt: Table, gtx: Table) -> dict[str, np.ndarray]:
    """GTExtended row r belongs to GT row r (same row count): checked by time (its ms clock minus the first
    row's equals the GT time) and by the columns both files carry, which must be equal."""
    first_ms = float(gtx.values[0, gtx.header.index("time(millisecond)")]) if gtx.index.size else 0.0
    if gtx.index.size and gtx.index[0] != 0:
        first_ms = float("nan")  # the first row was dropped: no trustworthy time origin
    by_row = {int(r): k for k, r in enumerate(gt.index)}
    match = np.zeros(gtx.index.size, dtype=bool)
    target = np.full(gtx.index.size, -1, dtype=np.int64)
    for k, row in enumerate(gtx.index):
        g = by_row.get(int(row))
        if g is None:
            continue
        ms = gtx.values[k, gtx.header.index("time(millisecond)")]
        ok = abs((ms - first_ms) - gt.values[g, 0] * 1000.0) <= GTX_TIME_TOLERANCE_MS and ms == round(ms)
        ok = ok and all(
            gtx.values[k, gtx.header.index(a)] == gt.values[g, gt.header.index(b)]
            for a, b in GTX_SAME_AS_GT.items()
        )
        match[k], target[k] = ok, g
    gtx.drop(
        ~match, "gtextended_mismatch", "no GT.csv row with the same row number, time and N/E/D, attitude"
    )
    target = target[match]
    out = {name: np.full(gt.index.size, np.nan) for name in GTX_FIELDS.values()}
    for column, name in GTX_FIELDS.items():
        out[name][target] = gtx.column(column)
    return out


def estimate_flight_offset(imus: list[ImuData], truth: TruthData) -> tuple[dict[str, Any], dict[str, float]]:
    """Flight offset from the mean attitude of all IMUs, and each IMU's own (they can differ by
    ~0.1 s: in StraightLine the sensors are offset from each other)."""
    t_truth = truth.t_us / 1e6
    truth_rp = np.stack([truth.table.column("roll(degrees)"), truth.table.column("pitch(degrees)")], axis=1)
    imu_t = [imu.t_us / 1e6 for imu in imus]
    imu_rp = [imu_attitude(imu.table.values[:, 1:4]) for imu in imus]
    try:
        flight = estimate_offset(t_truth, truth_rp, imu_t, imu_rp, DEFAULT_SEARCH)
    except QuadnetError as exc:  # e.g. a few-second cut of a flight: log it without an offset
        return {"imu_to_truth_offset_s": "0.0", "offset_correlation": "null", "offset_note": str(exc)}, {}
    per_imu = {
        str(imu.imu_id): round(estimate_offset(t_truth, truth_rp, [t], [rp], DEFAULT_SEARCH).offset_s, 4)
        for imu, t, rp in zip(imus, imu_t, imu_rp, strict=True)
    }
    info = {
        "imu_to_truth_offset_s": f"{flight.offset_s:.4f}",
        "offset_correlation": f"{flight.correlation:.5f}",
        "offset_at_search_limit": flight.at_limit,
    }
    return info, per_imu


def imu_message(imu_id: int, t_us: int, values: np.ndarray, row: int) -> ImuSample:
    """values: Euler_X/Y/Z, Acc_X/Y/Z, Gyr_X/Y/Z of one row."""
    e0, e1, e2, a0, a1, a2, g0, g1, g2 = (float(v) for v in values)
    return ImuSample(
        imu_id=imu_id,
        timestamp_ns=t_us * 1000,
        sensor_time_us=t_us % WRAP_US,
        packet_counter=row,
        acc=Vector3(x=a0, y=a1, z=a2),
        gyr=Vector3(x=g0, y=g1, z=g2),
        euler_deg=Vector3(x=e0, y=e1, z=e2),
    )


def truth_message(truth: TruthData, k: int) -> GroundTruth:
    v = truth.table.values[k]
    col = truth.table.header.index
    msg = GroundTruth(
        timestamp_ns=int(truth.t_us[k]) * 1000,
        **{name: float(v[col(csv_name)]) for csv_name, name in GT_COLUMNS.items() if name != "time"},
    )
    ext = truth.extended
    if ext is not None and np.isfinite(ext["source_time_ms"][k]):
        msg.source_time_ms = int(ext["source_time_ms"][k])
        msg.latitude_deg = float(ext["latitude_deg"][k])
        msg.longitude_deg = float(ext["longitude_deg"][k])
        msg.altitude_msl_m = float(ext["altitude_msl_m"][k])
        msg.velocity_ned_mps.CopyFrom(
            Vector3(
                x=float(ext["velocity_north"][k]),
                y=float(ext["velocity_east"][k]),
                z=float(ext["velocity_down"][k]),
            )
        )
    return msg


def geodetic_origin(truth: TruthData) -> GeodeticOrigin | None:
    """Where the truth's NED origin is on the earth: from the first fix with latitude/longitude (the
    StraightLine flights), its NED position taken back out."""
    ext = truth.extended
    if ext is None:
        return None
    ok = np.flatnonzero(np.isfinite(ext["latitude_deg"]) & np.isfinite(ext["longitude_deg"]))
    if not ok.size:
        return None
    k = int(ok[0])
    col = truth.table.header.index
    n, e, d = (float(truth.table.values[k, col(c)]) for c in ("North", "East", "Down"))
    alt = float(ext["altitude_msl_m"][k]) if np.isfinite(ext["altitude_msl_m"][k]) else 0.0
    return GeodeticOrigin.from_fix(
        float(ext["latitude_deg"][k]), float(ext["longitude_deg"][k]), alt, n, e, d
    )


def import_flight(flight: SourceFlight, out: Path) -> dict[str, Any]:
    """Write one flight's log; returns its metadata (decoded) for the summary."""
    imu_files = {}
    for path in sorted(flight.directory.iterdir()):
        match = re.fullmatch(r"imu_(\d+)\.csv", clean_name(path.name))
        if match:
            imu_files[int(match.group(1))] = path
    if not imu_files or not (flight.directory / "GT.csv").exists():
        raise QuadnetError(f"{flight.directory}: a flight folder needs IMU_K.csv files and GT.csv")
    imus = [load_imu(path, imu_id) for imu_id, path in sorted(imu_files.items())]
    truth = load_truth(flight.directory)
    offset, per_imu = estimate_flight_offset(imus, truth)
    tables = [imu.table for imu in imus] + [truth.table] + ([truth.gtx_table] if truth.gtx_table else [])
    dropped: Counter[str] = Counter()
    for table in tables:
        dropped.update(table.dropped)
    meta = {
        "folder": flight.folder,
        "path": str(flight.number),
        "source_dir": flight.directory.name,
        "imu_count": str(len(imus)),
        "imu_ids": [imu.imu_id for imu in imus],
        "source": f"{SOURCE}: {flight.relative}",
        "license": LICENSE,
        "citation": CITATION,
        **offset,
        "imu_offsets_s": per_imu,
        "offset_method": (
            "cross-correlation of IMU roll/pitch (Euler_X, -Euler_Y; mean over IMUs) with GT roll/pitch "
            f"on the 10 Hz truth grid, lags +-{DEFAULT_SEARCH.max_lag_s} s, parabolic sub-sample refinement; "
            "positive = IMU lags GT"
        ),
        "repairs": [r for table in tables for r in table.repairs],
        "dropped": dict(sorted(dropped.items())),
        "dropped_by_file": {t.name: dict(sorted(t.dropped.items())) for t in tables if t.dropped},
        "rows": {t.name: t.source_rows for t in tables},
        "time_base": (
            "log time = flight time from the CSV time column, rounded to whole microseconds (the CSV "
            "times are microsecond counts printed as float seconds); "
            "ImuSample.sensor_time_us = log time in us mod 2^32"
        ),
        "importer": "trainer import-dataset",
    }
    origin = geodetic_origin(truth)
    if origin is not None:
        meta["geodetic_origin"] = origin.as_meta()
    times = np.concatenate([imu.t_us for imu in imus] + [truth.t_us])
    ranks = np.concatenate(
        [np.full(imu.t_us.size, imu.imu_id) for imu in imus] + [np.full(truth.t_us.size, TRUTH_RANK)]
    )
    rows = np.concatenate([np.arange(imu.t_us.size) for imu in imus] + [np.arange(truth.t_us.size)])
    by_id = {imu.imu_id: imu for imu in imus}
    viewer = FoxgloveTopics(origin)  # the true trajectory for Foxglove, on foxglove/... topics
    with FlightLogWriter(flight.out_path(out)) as writer:
        writer.add_metadata(FLIGHT_METADATA, encode_metadata(meta))
        for i in np.lexsort((rows, ranks, times)):
            rank, k = int(ranks[i]), int(rows[i])
            if rank == TRUTH_RANK:
                t_ns = int(truth.t_us[k]) * 1000
                fix = truth_message(truth, k)
                writer.write(TRUTH_TOPIC, t_ns, fix)
                for topic, extra in viewer.derive(TRUTH_TOPIC, fix, t_ns):
                    writer.write(topic, t_ns, extra)
            else:
                imu = by_id[rank]
                msg = imu_message(rank, int(imu.t_us[k]), imu.table.values[k, 1:], int(imu.table.index[k]))
                writer.write(imu_topic(rank), msg.timestamp_ns, msg)
    return meta


def import_dataset(src: Path, out: Path) -> list[dict[str, Any]]:
    from tqdm import tqdm

    flights = find_flights(src)
    metas = []
    for flight in tqdm(flights, desc="import-dataset", unit="flight"):
        metas.append(import_flight(flight, out))
    return metas


def run(args: argparse.Namespace) -> int:
    metas = import_dataset(Path(args.src), Path(args.out))
    dropped: Counter[str] = Counter()
    for meta in metas:
        dropped.update(meta["dropped"])
    per_folder = Counter(meta["folder"] for meta in metas)
    folders = ", ".join(f"{n} {f}" for f, n in per_folder.items())
    print(
        f"imported {len(metas)} flights ({folders}) into {args.out}; "
        f"rows dropped: {dict(sorted(dropped.items())) or 'none'}"
    )
    return 0


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "import-dataset",
        help="import the MIMU quadrotor dataset (CSV) as one MCAP flight log per flight",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument(
        "src", metavar="SRC", help="the dataset folder (holding Horizontal/, Vertical/, StraightLine/)"
    )
    parser.add_argument("--out", default="data/flights", help="output folder (default: data/flights)")
    parser.set_defaults(run=run)
