"""The services' log (quadnet.runtime.edge.logs): levels and UTC timestamps on stderr, --log-level,
--log-format json (one object per line), repeated lines rate-limited; the console's per-epoch lines and
summary unchanged."""

from __future__ import annotations

import io
import json
import logging
import re
import subprocess
import sys

import pytest
from _runtime_support import HORIZONTAL_04, ROOT, need_flight, need_models

from quadnet.runtime.edge import logs

TEXT_LINE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z (DEBUG|INFO|WARNING|ERROR) [\w.]+: \S")
EPOCH_LINE = re.compile(r"^epoch +\d+  (N +-?\d+\.\d\d  E +-?\d+\.\d\d  D +-?\d+\.\d\d m  dist|\w)")


def _replay(*options: str) -> subprocess.CompletedProcess[str]:
    need_models()
    need_flight()
    argv = [
        sys.executable,
        "-m",
        "quadnet.runtime.cli",
        "--mode",
        "rda",
        "--replay",
        str(HORIZONTAL_04),
        "--max",
    ]
    return subprocess.run([*argv, *options], cwd=ROOT, capture_output=True, text=True, timeout=180)


def test_text_log_has_levels_and_timestamps_and_the_console_stays_plain() -> None:
    result = _replay()
    assert result.returncode == 0, result.stderr
    err = result.stderr.splitlines()
    assert err and all(TEXT_LINE.match(line) for line in err), err
    assert any(" INFO runtime: ready: drone drone1, rda" in line for line in err)
    assert any(" INFO runtime: imu_samples=19202 " in line for line in err)
    out = result.stdout.splitlines()
    epochs = [line for line in out if line.startswith("epoch ")]
    assert len(epochs) >= 30 and all(EPOCH_LINE.match(line) for line in epochs), epochs[:3]
    assert any(line.startswith("summary") or "final position" in line for line in out)
    assert not any(TEXT_LINE.match(line) for line in out)  # nothing of the log on stdout


def test_json_log_is_one_object_per_line_and_the_level_filters() -> None:
    result = _replay("--quiet", "--log-format", "json", "--log-level", "info")
    assert result.returncode == 0, result.stderr
    records = [json.loads(line) for line in result.stderr.splitlines()]
    assert records and all({"time", "level", "logger", "message"} <= r.keys() for r in records)
    assert all(re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z", r["time"]) for r in records)
    assert any(r["logger"] == "runtime" and r["message"].startswith("ready: ") for r in records)
    quiet = _replay("--quiet", "--log-level", "warning")
    assert quiet.returncode == 0 and " INFO " not in quiet.stderr, quiet.stderr
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "quadnet.runtime.cli",
            "--log-format",
            "json",
            "--replay",
            "/nonexistent.mcap",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    (line,) = bad.stderr.splitlines()  # the error, as a JSON record too
    assert bad.returncode == 2 and json.loads(line)["level"] == "ERROR", bad.stderr


@pytest.mark.parametrize("command", ["replay", "router", "bridge", "mavlink"])
def test_every_service_command_takes_the_log_options(command: str) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "quadnet.runtime.cli", command, "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0 and "--log-level" in result.stdout and "--log-format" in result.stdout


def test_the_same_line_over_and_over_is_rate_limited_and_counted() -> None:
    out = io.StringIO()
    handler = logs.configure("info", "text", out)
    try:
        log = logging.getLogger("quadnet.test.repeats")
        for i in range(200):
            log.warning("viewer %s sent garbage", "10.0.0.1")  # one template: limited
            log.info(f"distinct line {i}")  # 200 different lines: all kept
        lines = out.getvalue().splitlines()
        repeated = [line for line in lines if "sent garbage" in line]
        assert len(repeated) == logs.REPEATS["burst"], len(repeated)
        assert sum("distinct line" in line for line in lines) == 200
        # Later, the next such line says how many were left out.
        limiter = next(f for f in handler.filters if isinstance(f, logs.RepeatKey)).limit
        limiter.clock = lambda: 1e12  # as if much later
        log.warning("viewer %s sent garbage", "10.0.0.1")
        assert (
            out.getvalue()
            .splitlines()[-1]
            .endswith(f"sent garbage ({200 - logs.REPEATS['burst']} more like it not shown)")
        )
    finally:
        logging.getLogger().removeHandler(handler)
