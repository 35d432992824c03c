"""The paper's four splits (D1-D4) and the rules that divide a folder's flights into train, validation, test.

D1 horizontal, IMU 1 only, test flight 4;  D2 vertical, IMU 1 only, test flight 9;
D3 horizontal, all IMUs, test flight 4;    D4 vertical, all IMUs, test flight 9.
Training uses every other flight of the folder; validation flights (for early stopping and every choice
of settings) are taken out of those by a fixed rule, never the test flight.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from quadnet.runtime.core.errors import QuadnetError

FLIGHTS_DIR = Path("data/flights")


@dataclass(frozen=True)
class Experiment:
    name: str
    folder: str
    test: int  # test flight path number
    imu_ids: tuple[int, ...] | None  # None: all IMUs
    tasks: tuple[str, ...]


EXPERIMENTS = {
    "D1": Experiment("D1", "horizontal", 4, (1,), ("distance",)),
    "D2": Experiment("D2", "vertical", 9, (1,), ("distance", "height")),
    "D3": Experiment("D3", "horizontal", 4, None, ("distance",)),
    "D4": Experiment("D4", "vertical", 9, None, ("distance", "height")),
}
# Validation: every VAL_EVERY-th of the non-test flights sorted by path number, starting at VAL_FIRST;
# that spreads them over the recording sessions (whose IMU-to-truth offsets differ).
VAL_FIRST = 2
VAL_EVERY = 5


@dataclass(frozen=True)
class Split:
    train: tuple[int, ...]
    validation: tuple[int, ...]
    test: int


def get_experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise QuadnetError(f"unknown experiment {name!r}; choose one of {sorted(EXPERIMENTS)}")
    return EXPERIMENTS[name]


def split_flights(
    paths: list[int], test: int, val_first: int = VAL_FIRST, val_every: int = VAL_EVERY
) -> Split:
    if test not in paths:
        raise QuadnetError(f"test flight path_{test:02d} is not among the flight logs {sorted(paths)}")
    rest = sorted(p for p in paths if p != test)
    val = tuple(rest[val_first::val_every])
    if not val:
        raise QuadnetError(f"too few flights ({len(rest)} besides the test) for a validation split")
    return Split(tuple(p for p in rest if p not in val), val, test)


def member_folds(split: Split, members: int) -> list[Split]:
    """One member: the split as given. Several: k folds by flight over train + validation flights, member i
    validating on fold i (every flight is validated exactly once, by a member that never trained on it)."""
    if members <= 1:
        return [split]
    flights = sorted((*split.train, *split.validation))
    if len(flights) < 2 * members:
        raise QuadnetError(f"{len(flights)} flights are too few for {members} validation folds")
    folds = [tuple(flights[i::members]) for i in range(members)]
    return [Split(tuple(p for p in flights if p not in f), f, split.test) for f in folds]


def flight_file(flights_dir: Path, folder: str, path: int) -> Path:
    return Path(flights_dir) / folder / f"path_{path:02d}.mcap"
