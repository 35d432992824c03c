"""Helpers for the runtime tests: the real models and flights, runtime processes, a Zenoh subscriber."""

from __future__ import annotations

import atexit
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

from quadnet.runtime.edge.diagnostics import read_record

ROOT = Path(__file__).resolve().parents[1]
# Whether an epoch is finished by the streaming close graph or by the whole graph depends on the arrival
# timing (quadnet.runtime.edge.tracker.LookAhead); the two agree to float32 rounding (measured <= 1e-6 m per
# epoch), so runs are compared to these tolerances, not bit for bit.
EPOCH_TOL_M = 1e-5
POSITION_TOL_M = 1e-4
# On the displacement path the heading is psi + angle(g), g fitted to the alignment epochs' predicted
# vectors (quadnet.runtime.edge.navigation): 1e-5 m on a ~1 m epoch turns it by ~1e-5 rad (6e-4 deg).
HEADING_TOL_DEG = 1e-3
MODELS = ROOT / "models"
FLIGHTS = ROOT / "data" / "flights"
HORIZONTAL_04 = FLIGHTS / "horizontal" / "path_04.mcap"
SUBCOMMANDS = ("replay", "bench", "bridge", "router", "recover", "mavlink")


def need_models() -> Path:
    if not (MODELS / "manifest.json").is_file():
        pytest.skip("models/manifest.json is missing: run `trainer export` first")
    return MODELS


def need_flight(path: Path = HORIZONTAL_04) -> Path:
    if not path.is_file():
        pytest.skip(f"{path} is missing: run `trainer import-dataset` first")
    return path


def manifest(models_dir: Path) -> dict:
    return json.loads((models_dir / "manifest.json").read_text())


class Proc:
    """A child process (``python -m quadnet.runtime.cli ...``) whose output lines are collected as they come.
    A runtime (no subcommand) writes its diagnostics record to ``diagnostics_path``."""

    def __init__(self, args: Sequence[str], env: dict[str, str] | None = None, cwd: Path = ROOT) -> None:
        self.args = list(args)
        self.diagnostics_path: Path | None = None
        if not (self.args and self.args[0] in SUBCOMMANDS) and "--diagnostics" not in self.args:
            fd, name = tempfile.mkstemp(prefix="runtime-diagnostics-", suffix=".json")
            os.close(fd)
            os.unlink(name)
            self.diagnostics_path = Path(name)
            # Removed when the test session ends, so that runs leave nothing in the temp folder.
            atexit.register(self.diagnostics_path.unlink, missing_ok=True)
            self.args += ["--diagnostics", name]
        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-m", "quadnet.runtime.cli", *self.args],
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, **(env or {})},
        )
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._threads = [
            threading.Thread(target=self._read, args=(self.proc.stdout, self.stdout), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stderr, self.stderr), daemon=True),
        ]
        for t in self._threads:
            t.start()

    @staticmethod
    def _read(stream, sink: list[str]) -> None:
        for line in stream:
            sink.append(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout_s: float = 20.0, stream: str = "stderr") -> re.Match:
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        lines = self.stderr if stream == "stderr" else self.stdout
        while time.monotonic() < deadline:
            for line in list(lines):
                m = regex.search(line)
                if m:
                    return m
            if self.proc.poll() is not None and not any(t.is_alive() for t in self._threads):
                break
            time.sleep(0.02)
        raise AssertionError(f"{pattern!r} not seen in {stream} of {self.args}:\n" + "\n".join(self.output()))

    def signal(self, sig: int = signal.SIGINT) -> None:
        self.proc.send_signal(sig)

    def wait(self, timeout_s: float = 20.0) -> int:
        rc = self.proc.wait(timeout_s)
        for t in self._threads:
            t.join(5)
        return rc

    def output(self) -> list[str]:
        return [*self.stdout, *self.stderr]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


def diagnostics(proc: Proc) -> dict:
    """The runtime's diagnostics record (written at its exit)."""
    assert proc.diagnostics_path is not None, "not a runtime process"
    return read_record(proc.diagnostics_path)


def counters_of(proc: Proc) -> dict[str, int]:
    """The runtime's counters, with the totals of its diagnostics record (drones, received, ...)."""
    rec = diagnostics(proc)
    return {**rec["counters"], **{k: rec[k] for k in ("drones", "received", "behind_batches", "unprocessed")}}
