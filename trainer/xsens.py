"""`trainer import-xsens DOT1.csv DOT2.csv ... --out FLIGHT.mcap`: a user's own Xsens DOT recording as a log.

One CSV per sensor, as the Xsens DOT app exports it: optional preamble lines, then a header with
``PacketCounter`` and/or ``SampleTimeFine`` (microseconds, uint32), ``Euler_X/Y/Z`` or ``Quat_W/X/Y/Z``,
``Acc_X/Y/Z``, ``Gyr_X/Y/Z``, optional ``Mag_X/Y/Z``, rows with a trailing comma. IMU ids follow the
argument order (1-based). The sensors share the DOT clock, so they are aligned by ``SampleTimeFine``
(unwrapped); log time = SampleTimeFine - the earliest first SampleTimeFine of all sensors, in ns, and
``sensor_time_us`` keeps the SampleTimeFine as recorded. Rows with NaN/Infinity, malformed rows and
times that do not increase are dropped and counted per reason, as in `trainer import-dataset`.
"""

from __future__ import annotations

import argparse
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.contract.messages_pb2 import ImuSample, Quaternion, Vector3
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.timebase import WRAP_US, unwrap_us
from quadnet.runtime.core.topics import imu_topic
from quadnet.runtime.flightlog import FLIGHT_METADATA, FlightLogWriter, encode_metadata
from quadnet.trainer.csvtable import Table, csv_cells, increasing, parse_table, read_text_lines

TIME_COLUMN = "SampleTimeFine"
COUNTER_COLUMN = "PacketCounter"
GROUPS = {  # proto field -> CSV columns, in component order
    "acc": ("Acc_X", "Acc_Y", "Acc_Z"),
    "gyr": ("Gyr_X", "Gyr_Y", "Gyr_Z"),
    "euler_deg": ("Euler_X", "Euler_Y", "Euler_Z"),
    "quat": ("Quat_W", "Quat_X", "Quat_Y", "Quat_Z"),
    "mag": ("Mag_X", "Mag_Y", "Mag_Z"),
}
REQUIRED = ("acc", "gyr")
# "Xsens DOT1_D422CD003EBC_20220707_111110.csv": device tag, Bluetooth address, recording start.
FILE_NAME = re.compile(r"(?P<tag>.+?)_(?P<address>[0-9A-Fa-f]{12})_(?P<recorded>\d{8}_\d{6})")


@dataclass
class DotSensor:
    imu_id: int
    path: Path
    preamble: list[str]
    table: Table  # numeric rows kept so far; columns as in the file
    groups: dict[str, list[int]]  # proto field -> column indexes
    ignored: list[str]  # columns the contract has no field for
    time_us: np.ndarray  # int64, unwrapped SampleTimeFine of each kept row
    counter: np.ndarray  # uint32 packet counter of each kept row

    def info(self) -> dict[str, Any]:
        match = FILE_NAME.match(self.path.stem)
        names = match.groupdict() if match else {}
        return {
            "imu_id": self.imu_id,
            "file": self.path.name,
            **{k: names[k] for k in ("tag", "address", "recorded") if k in names},
            "columns": self.table.header,
            "ignored_columns": self.ignored,
            "preamble": self.preamble,
            "first_sample_time_fine_us": int(self.time_us[0]) % WRAP_US if self.time_us.size else None,
        }


def read_dot_csv(path: Path, imu_id: int, reference_us: int | None) -> DotSensor:
    """Parse one export. ``reference_us``: another sensor's first unwrapped time, so that sensors whose
    counters lie on either side of a wrap are placed on the same branch."""
    lines = read_text_lines(path)
    header_at = next(
        (i for i, line in enumerate(lines) if {TIME_COLUMN, COUNTER_COLUMN} & set(csv_cells(line))), None
    )
    if header_at is None:
        raise QuadnetError(
            f"{path}: no header line with {TIME_COLUMN} or {COUNTER_COLUMN}: not a DOT export?"
        )
    table = parse_table(path.name, lines[header_at], lines[header_at + 1 :], first_line=header_at + 2)
    header = table.header
    if TIME_COLUMN not in header:
        raise QuadnetError(f"{path}: no {TIME_COLUMN} column; it is needed to align the sensors in time")
    groups: dict[str, list[int]] = {}
    for name, columns in GROUPS.items():
        present = [c in header for c in columns]
        if all(present):
            groups[name] = [header.index(c) for c in columns]
        elif any(present):
            raise QuadnetError(f"{path}: only some of the columns {list(columns)} are there")
    missing = [name for name in REQUIRED if name not in groups]
    if missing:
        raise QuadnetError(f"{path}: no {', '.join(GROUPS[m][0][:3] for m in missing)} columns")
    used = {TIME_COLUMN, COUNTER_COLUMN} | {c for name in groups for c in GROUPS[name]}
    ignored = [c for c in header if c not in used]

    stf = table.column(TIME_COLUMN)
    table.drop(
        (stf != np.floor(stf)) | (stf < 0) | (stf >= WRAP_US), "malformed", f"{TIME_COLUMN} not a uint32"
    )
    raw = table.column(TIME_COLUMN).astype(np.int64)
    time_us = unwrap_us(raw, reference_us=reference_us) if raw.size else raw
    for i in np.flatnonzero(np.diff(time_us) != np.diff(raw)) + 1:
        table.repairs.append(
            table.repair(
                "clock_wrap",
                int(table.index[i]),
                f"{TIME_COLUMN} wraps from {raw[i - 1]} to {raw[i]} us; unwrapped by +2^32 us",
                dropped=False,
            )
        )
    keep = increasing(time_us)
    table.drop(~keep, "non_monotonic", f"{TIME_COLUMN} does not increase")
    time_us = time_us[keep]
    if COUNTER_COLUMN in header:
        counter = np.mod(table.column(COUNTER_COLUMN).astype(np.int64), WRAP_US).astype(np.uint32)
    else:
        counter = table.index.astype(np.uint32)  # 0-based source row, so drops show as gaps
    return DotSensor(imu_id, path, lines[:header_at], table, groups, ignored, time_us, counter)


def session_name(paths: list[Path]) -> str:
    """The earliest recording start in the file names (``20220707_111109``), else the first file's stem."""
    starts = [m["recorded"] for m in (FILE_NAME.match(p.stem) for p in paths) if m]
    return min(starts) if starts else paths[0].stem


def sample_message(sensor: DotSensor, k: int, origin_us: int) -> ImuSample:
    row = sensor.table.values[k]
    t_us = int(sensor.time_us[k])
    msg = ImuSample(
        imu_id=sensor.imu_id,
        timestamp_ns=(t_us - origin_us) * 1000,
        sensor_time_us=t_us % WRAP_US,
        packet_counter=int(sensor.counter[k]),
    )
    for name, columns in sensor.groups.items():
        values = [float(row[c]) for c in columns]
        if name == "quat":
            msg.quat.CopyFrom(Quaternion(w=values[0], x=values[1], y=values[2], z=values[3]))
        else:
            getattr(msg, name).CopyFrom(Vector3(x=values[0], y=values[1], z=values[2]))
    return msg


def import_xsens(paths: list[Path], out: Path, extra_meta: dict[str, str]) -> dict[str, Any]:
    from tqdm import tqdm

    if not paths:
        raise QuadnetError("import-xsens needs at least one CSV file")
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise QuadnetError(f"input file(s) do not exist: {', '.join(missing)}")
    names = [p.name for p in paths]
    if len(set(names)) != len(names):
        raise QuadnetError(f"two inputs share a file name ({names}); rename one")
    sensors: list[DotSensor] = []
    for imu_id, path in enumerate(tqdm(paths, desc="import-xsens", unit="file"), start=1):
        reference = int(sensors[0].time_us[0]) if sensors and sensors[0].time_us.size else None
        sensors.append(read_dot_csv(path, imu_id, reference))
    if not any(s.time_us.size for s in sensors):
        raise QuadnetError(f"no valid sample in {names}")
    origin_us = min(int(s.time_us[0]) for s in sensors if s.time_us.size)
    dropped: Counter[str] = Counter()
    for s in sensors:
        dropped.update(s.table.dropped)
    first_zero = [
        s.imu_id
        for s in sensors
        if s.time_us.size and not np.any(s.table.values[0, s.groups["acc"] + s.groups["gyr"]])
    ]
    meta: dict[str, Any] = {
        "folder": "xsens",
        "session": session_name(paths),
        "imu_count": str(len(sensors)),
        "imu_ids": [s.imu_id for s in sensors],
        "source_files": names,
        "sensors": [s.info() for s in sensors],
        "source": "Xsens DOT app CSV export",
        "repairs": [r for s in sensors for r in s.table.repairs],
        "dropped": dict(sorted(dropped.items())),
        "dropped_by_file": {
            s.table.name: dict(sorted(s.table.dropped.items())) for s in sensors if s.table.dropped
        },
        "rows": {s.table.name: s.table.source_rows for s in sensors},
        "sensor_time_origin_us": origin_us,
        "time_base": (
            f"log time = unwrapped {TIME_COLUMN} - the earliest first {TIME_COLUMN} over the sensors "
            f"({origin_us} us), in ns; ImuSample.sensor_time_us = {TIME_COLUMN} as recorded"
        ),
        "notes": (
            [f"IMUs {first_zero}: the first sample's Acc and Gyr are all zero, as the DOT records it (kept)"]
            if first_zero
            else []
        ),
        "importer": "trainer import-xsens",
        **extra_meta,
    }
    times = np.concatenate([s.time_us for s in sensors])
    ids = np.concatenate([np.full(s.time_us.size, s.imu_id) for s in sensors])
    rows = np.concatenate([np.arange(s.time_us.size) for s in sensors])
    with FlightLogWriter(out) as writer:
        writer.add_metadata(FLIGHT_METADATA, encode_metadata(meta))
        for i in np.lexsort((rows, ids, times)):
            sensor = sensors[int(ids[i]) - 1]
            msg = sample_message(sensor, int(rows[i]), origin_us)
            writer.write(imu_topic(sensor.imu_id), msg.timestamp_ns, msg)
    return meta


def run(args: argparse.Namespace) -> int:
    extra = {
        k: v
        for k, v in (("source", args.source), ("license", args.license), ("citation", args.citation))
        if v
    }
    meta = import_xsens([Path(p) for p in args.csv], Path(args.out), extra)
    counts = ", ".join(f"imu/{s['imu_id']} {s['file']}" for s in meta["sensors"])
    print(f"wrote {args.out}: {counts}; rows dropped: {meta['dropped'] or 'none'}")
    return 0


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "import-xsens",
        help="import Xsens DOT CSV exports (one per sensor) as one MCAP flight log",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument(
        "csv", nargs="+", metavar="DOT.csv", help="one export per sensor; IMU ids follow this order"
    )
    parser.add_argument("--out", required=True, metavar="FLIGHT.mcap", help="the log to write")
    parser.add_argument(
        "--source", default="", help="where the recording comes from (stored in the metadata)"
    )
    parser.add_argument("--license", default="", help="its license (stored in the metadata)")
    parser.add_argument("--citation", default="", help="how to cite it (stored in the metadata)")
    parser.set_defaults(run=run)
