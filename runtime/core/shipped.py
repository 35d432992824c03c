"""Where the files that travel with the package lie: the shipped models and the example flights.

In a checkout they are ``models/`` and ``data/flights/``; in a wheel they are package data of the two
packages named below (``setup.py`` maps each package onto its folder), found by the import system (each is
a namespace package: no ``__init__.py`` among the models), so that an installed runtime finds them from any
directory. These names are the one place that says
where they live in the import namespace.
"""

from __future__ import annotations

from importlib import util
from pathlib import Path

from quadnet.runtime.core.errors import QuadnetError

MODELS_PACKAGE = "quadnet.runtime.models"  # the folder models/
FLIGHTS_PACKAGE = "quadnet.runtime.flights"  # the folder data/flights/
# The flights a wheel carries (3.3 MB of data/'s 78 MB): the paper's test flight of each trajectory, what
# the README's first command replays and what `runtime bench` plays.
SHIPPED_FLIGHTS = ("horizontal/path_04.mcap", "vertical/path_09.mcap")
# The top-level import names the distribution installs (tests/test_wheel.py checks the built wheel).
TOP_LEVEL_PACKAGES = ("quadnet",)
_CHECKOUT = Path(__file__).resolve().parents[2]  # the repository root when running from a checkout


def _package_folder(package: str, checkout_folder: str) -> Path:
    try:
        spec = util.find_spec(package)
    except ModuleNotFoundError:
        spec = None
    for location in (spec.submodule_search_locations or []) if spec else []:
        if Path(location).is_dir():
            return Path(location)
    return _CHECKOUT / checkout_folder  # a checkout, or an editable install (which maps no namespace package)


def models_dir() -> Path:
    """The shipped models' folder (with manifest.json)."""
    return _package_folder(MODELS_PACKAGE, "models")


def flights_dir() -> Path:
    """The shipped flights' folder (``horizontal/path_04.mcap``, ...)."""
    return _package_folder(FLIGHTS_PACKAGE, "data/flights")


def flight_log(path: Path) -> Path:
    """``path`` itself where it exists, else the shipped flight it names (``horizontal/path_04``, with or
    without ``.mcap`` or ``data/flights/``: what a checkout's commands say works after a pip install)."""
    if path.exists() or path.is_absolute():
        return path  # an absolute path is no shipped name: its reader says it does not exist
    name = path.as_posix().removeprefix("data/flights/")
    shipped = flights_dir() / (name if name.endswith(".mcap") else f"{name}.mcap")
    if shipped.is_file():
        return shipped
    names = ", ".join(n.removesuffix(".mcap") for n in SHIPPED_FLIGHTS)
    raise QuadnetError(f"flight log {path} does not exist (the package ships {names})")
