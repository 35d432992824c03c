"""CSV tables of the dataset importers: numeric rows, every dropped or repaired row accounted for.

A ``Table`` keeps the raw text of every source row, so that each row it drops (counted per reason) or
repairs is kept verbatim in the log's ``repairs`` metadata. ``clean_times_us`` handles the dataset's time
traps (a wrapped uint32 microsecond clock, patched rows, times that do not increase); ``increasing`` is the
one rule for which rows keep a time column strictly increasing (both importers use it).
"""

from __future__ import annotations

import csv
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.timebase import WRAP_US, unwrap_us

MAX_LOGGED_ROWS = 100  # dropped rows kept verbatim in `repairs`, per file and reason


@dataclass
class Table:
    """Numeric rows of one CSV file. ``rows[i]`` is source row ``index[i]`` (0-based, header excluded)."""

    name: str
    header: list[str]
    index: np.ndarray  # int64 [n]
    values: np.ndarray  # float64 [n, len(header)]
    lines: list[str]  # the raw text of every source row
    first_line: int = 2  # file line number (1-based) of source row 0
    dropped: Counter[str] = field(default_factory=Counter)
    repairs: list[dict[str, Any]] = field(default_factory=list)

    @property
    def source_rows(self) -> int:
        return len(self.lines)

    def column(self, name: str) -> np.ndarray:
        return self.values[:, self.header.index(name)]

    def drop(self, mask: np.ndarray, reason: str, detail: str | dict[int, str] = "") -> None:
        """Drop the rows where mask is True: counted, and the first ones kept verbatim in repairs.
        ``detail``: one text for all, or a text per position in the current arrays."""
        for i in np.flatnonzero(mask):
            self.dropped[reason] += 1
            if self.dropped[reason] <= MAX_LOGGED_ROWS:
                text = detail if isinstance(detail, str) else detail[int(i)]
                self.repairs.append(self.repair(reason, int(self.index[i]), text, dropped=True))
        self.index, self.values = self.index[~mask], self.values[~mask]

    def repair(self, kind: str, row: int, detail: str, dropped: bool) -> dict[str, Any]:
        entry = {"kind": kind, "file": self.name, "line": row + self.first_line, "detail": detail}
        if dropped:
            entry["row"] = self.lines[row]
        return entry


def read_text_lines(path: Path) -> list[str]:
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except FileNotFoundError as exc:
        raise QuadnetError(f"{path} does not exist") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise QuadnetError(f"cannot read {path} as a text CSV file: {exc}") from exc
    if not lines:
        raise QuadnetError(f"{path} is empty (expected a CSV header)")
    return lines


def csv_cells(line: str) -> list[str]:
    """The stripped cells of one CSV line, without the empty ones a trailing comma leaves."""
    cells = [c.strip() for c in next(csv.reader([line]), [])]
    while cells and cells[-1] == "":
        cells.pop()
    return cells


def parse_table(name: str, header_line: str, data_lines: list[str], first_line: int) -> Table:
    """Numeric rows under a header; rows that do not parse are dropped as ``malformed``, rows holding
    NaN or an infinity as ``non_finite`` (both counted, and kept verbatim in the repairs)."""
    header = csv_cells(header_line)
    width = len(header)
    values = np.full((len(data_lines), width), np.nan)
    malformed = np.zeros(len(data_lines), dtype=bool)
    for i, line in enumerate(data_lines):
        try:
            cells = csv_cells(line)
            if len(cells) != width:
                raise ValueError
            values[i] = [float(x) for x in cells]
        except ValueError:
            malformed[i] = True
    table = Table(name, header, np.arange(len(data_lines), dtype=np.int64), values, data_lines, first_line)
    table.drop(malformed, "malformed", f"not {width} numeric fields")
    table.drop(~np.all(np.isfinite(table.values), axis=1), "non_finite", "NaN or infinite value")
    return table


def read_table(path: Path, columns: tuple[str, ...]) -> Table:
    """A dataset CSV file whose header holds exactly ``columns`` (in any order, spaces ignored)."""
    lines = read_text_lines(path)
    table = parse_table(path.name, lines[0], lines[1:], first_line=2)
    if sorted(table.header) != sorted(columns):
        raise QuadnetError(f"{path}: columns {table.header} are not the expected {list(columns)} (any order)")
    order = [table.header.index(c) for c in columns]
    table.header, table.values = list(columns), table.values[:, order]
    return table


def clean_times_us(table: Table, time_s: np.ndarray, name: str) -> np.ndarray:
    """Flight time of each kept row in whole microseconds (int64), after the time traps are handled.

    - a uint32 microsecond clock wrap left in the times (a jump of about -2^32 us): unwrapped;
    - a patched row (a doubled time step, then a row repeating that timestamp with made-up values):
      the made-up row is dropped as ``patched_duplicate``, and the real gap stays a gap;
    - any other time that does not increase: dropped as ``non_monotonic``.
    The largest rounding to whole microseconds goes into the repairs (``time_rounding``).
    """
    raw_us = np.rint(time_s * 1e6)
    rounding = float(np.max(np.abs(time_s * 1e6 - raw_us))) if raw_us.size else 0.0
    table.repairs.append({"kind": "time_rounding", "file": table.name, "max_us": float(f"{rounding:.3g}")})
    raw_us = raw_us.astype(np.int64)
    if raw_us.size == 0:
        return raw_us
    unwrapped = unwrap_us(np.mod(raw_us, WRAP_US), reference_us=int(raw_us[0]))
    for i in np.flatnonzero(unwrapped != raw_us):
        if i == 0 or unwrapped[i - 1] == raw_us[i - 1]:
            table.repairs.append(
                table.repair(
                    "clock_wrap",
                    int(table.index[i]),
                    f"{name} jumps from {float(time_s[i - 1])!r} s to {float(time_s[i])!r} s: the sensor's "
                    "uint32 microsecond clock wrapped; unwrapped by +2^32 us from this row on",
                    dropped=False,
                )
            )
    steps = np.diff(unwrapped)
    nominal = float(np.median(steps)) if steps.size else 0.0
    keep = increasing(unwrapped)
    kept = np.flatnonzero(keep)
    patched = np.zeros(unwrapped.size, dtype=bool)
    for i in np.flatnonzero(~keep):
        j = int(np.searchsorted(kept, i)) - 1  # the last kept row before i (row 0 is always kept)
        last = int(unwrapped[kept[j]])
        last_step = last - int(unwrapped[kept[j - 1]]) if j > 0 else 0
        patched[i] = unwrapped[i] == last and nominal > 0 and 1.5 * nominal <= last_step <= 2.5 * nominal
    details = {int(i): _patch_evidence(table, int(i)) for i in np.flatnonzero(patched)}
    table.drop(patched, "patched_duplicate", details)
    unwrapped, keep = unwrapped[~patched], keep[~patched]
    table.drop(~keep, "non_monotonic", f"{name} does not increase")
    return unwrapped[keep]


def increasing(t: np.ndarray) -> np.ndarray:
    """Which rows keep ``t`` strictly increasing: a row is kept iff it is later than the last kept one."""
    keep = np.ones(t.size, dtype=bool)
    last = None
    for i, value in enumerate(t.tolist()):
        if last is not None and value <= last:
            keep[i] = False
        else:
            last = value
    return keep


def _patch_evidence(table: Table, i: int) -> str:
    """Why a repeated-timestamp row is taken for made up: its Acc/Gyr values are round numbers, or
    carry the trailing digits of a neighbouring row's value in the same column (edited copies)."""
    fields_now = csv_cells(table.lines[int(table.index[i])])
    near = [j for j in (i - 2, i - 1, i + 1, i + 2) if 0 <= j < table.index.size]
    neighbours = [csv_cells(table.lines[int(table.index[j])]) for j in near]
    columns = [c for c in range(len(table.header)) if table.header[c][:3] in ("Acc", "Gyr")]
    rounded = sum(1 for c in columns if re.fullmatch(r"-?\d+(\.\d)?0*", fields_now[c]))
    copied = sum(
        1
        for c in columns
        if len(_digits(fields_now[c])) >= 6
        and any(
            _digits(n[c])[-6:] == _digits(fields_now[c])[-6:] for n in neighbours if len(_digits(n[c])) >= 6
        )
    )
    return (
        f"repeats the previous timestamp right after a doubled time step; of its {len(columns)} Acc/Gyr "
        f"values {rounded} are round numbers and {copied} carry a neighbouring row's trailing digits"
    )


def _digits(text: str) -> str:
    return re.sub(r"\D", "", text)
