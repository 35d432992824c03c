"""The built wheel, installed in a clean venv, runs the runtime from another directory on what it ships.

Offline: the wheel is built with this environment's setuptools (no build isolation) from a copy of the
checkout's files (no stale build/ of the checkout can slip in), installed with ``--no-index --no-deps``
from the folder it was built in (``/opt/wheels`` also searched, the machine's local wheel cache); its
dependencies are this test environment's, seen through one ``.pth`` line (a path line: the editable
install's finder there is never run, so ``runtime`` can only come from the wheel).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from quadnet.runtime.core import shipped

ROOT = Path(__file__).resolve().parents[1]
# The import names already taken on PyPI (proto: proto-plus; runtime; trainer: Coqui's).
TAKEN = {"proto", "runtime", "trainer"}
LOCAL_WHEELS = Path("/opt/wheels")


def _run(args: list[str], cwd: Path, timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    result = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout_s, env=env)
    assert result.returncode == 0, f"{args} -> {result.returncode}\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The wheel, built and installed into a fresh venv: {'wheel', 'venv', 'site', 'elsewhere'}."""
    if not shutil.which("git") or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout (the files to build from are the tracked ones)")
    for shipped_file in ("models/manifest.json", *(f"data/flights/{f}" for f in shipped.SHIPPED_FLIGHTS)):
        if not (ROOT / shipped_file).is_file():
            pytest.skip(f"{shipped_file} is not in this checkout")
    top = tmp_path_factory.mktemp("wheel")
    source = top / "source"
    files = _run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], ROOT).stdout
    for name in filter(None, files.split("\0")):
        if (ROOT / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    wheels = top / "wheels"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    _run([*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(wheels), "."], source)
    (wheel,) = wheels.glob("quadnet_mimu-*.whl")
    venv = top / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], top)
    python = venv / "bin" / "python"
    links = ["--find-links", str(wheels)] + (
        ["--find-links", str(LOCAL_WHEELS)] if LOCAL_WHEELS.is_dir() else []
    )
    _run([*pip, "--python", str(python), "install", "--no-index", "--no-deps", *links, "quadnet-mimu"], top)
    site = Path(
        _run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], top
        ).stdout.strip()
    )
    (site / "_quadnet_test_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    elsewhere = top / "elsewhere"
    elsewhere.mkdir()
    return {"wheel": wheel, "venv": venv, "site": site, "elsewhere": elsewhere}


def _installed_top_level(site: Path) -> set[str]:
    names = {p.name.removesuffix(".py") for p in site.iterdir()}
    return {n for n in names if not n.endswith((".dist-info", ".pth")) and n not in ("__pycache__",)}


def test_wheel_carries_models_flights_and_licenses(installed: dict[str, Path]) -> None:
    with zipfile.ZipFile(installed["wheel"]) as wheel:
        names = set(wheel.namelist())
        metadata = wheel.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    manifest = json.loads((ROOT / "models" / "manifest.json").read_text())
    models = f"{shipped.MODELS_PACKAGE.replace('.', '/')}/"
    flights = f"{shipped.FLIGHTS_PACKAGE.replace('.', '/')}/"
    assert f"{models}manifest.json" in names
    assert {f"{models}{m['file']}" for m in manifest["models"]} <= names
    assert {f"{flights}{f}" for f in shipped.SHIPPED_FLIGHTS} <= names
    assert not any(
        n.startswith(flights) and n.endswith(".mcap") and n[len(flights) :] not in shipped.SHIPPED_FLIGHTS
        for n in names
    ), "only the shipped flights travel"
    licenses = {n.rsplit("/", 1)[-1] for n in names if "/licenses/" in n}
    assert licenses == {"LICENSE", "LICENSE-DATA.md"}
    assert "License-Expression: MIT AND CC-BY-4.0" in metadata
    assert "Hurwitz" in (ROOT / "LICENSE-DATA.md").read_text()


def test_wheel_installs_its_top_level_packages(installed: dict[str, Path]) -> None:
    assert _installed_top_level(installed["site"]) == set(shipped.TOP_LEVEL_PACKAGES)


def test_wheel_installs_no_name_taken_on_pypi(installed: dict[str, Path]) -> None:
    assert not _installed_top_level(installed["site"]) & TAKEN


def test_installed_runtime_replays_a_shipped_flight_from_elsewhere(installed: dict[str, Path]) -> None:
    bin_dir, elsewhere = installed["venv"] / "bin", installed["elsewhere"]
    where = _run(
        [
            str(bin_dir / "python"),
            "-c",
            "import quadnet.runtime.core.shipped as s; print(s.__file__, s.models_dir())",
        ],
        elsewhere,
    ).stdout.split()
    assert all(Path(p).is_relative_to(installed["site"]) for p in where), where
    result = _run(
        [str(bin_dir / "runtime"), "--mode", "rda", "--replay", "horizontal/path_04", "--max"], elsewhere
    )
    lines = result.stdout.splitlines()
    assert sum(line.startswith("epoch ") for line in lines) >= 30, result.stdout
    assert "final position 1-sigma" in result.stdout + result.stderr
    # --models still overrides: a folder without a manifest is refused, by its name.
    bad = subprocess.run(
        [str(bin_dir / "runtime"), "--models", "nowhere", "--replay", "horizontal/path_04"],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "nowhere" in bad.stderr, bad.stderr
    # A flight that is neither a file nor shipped: one line that names the shipped ones.
    missing = subprocess.run(
        [str(bin_dir / "runtime"), "replay", "horizontal/path_99"],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert missing.returncode == 2 and "horizontal/path_04" in missing.stderr, missing.stderr
