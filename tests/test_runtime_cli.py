"""The `runtime` command: the README's demo, --help, and no torch anywhere in the runtime."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest
from _runtime_support import HORIZONTAL_04, ROOT, Proc, need_flight, need_models
from _torch_free import run_without_torch

from quadnet.runtime.edge.runner import run_log_detailed, summarize


def test_import_runtime_and_help_never_import_torch() -> None:
    """Every module of the runtime package (listed from the package itself, the benchmark's included), the
    edge libraries and `runtime --help`: not one of them pulls torch in."""
    code = (
        "import importlib, pkgutil, contextlib, io\n"
        "import quadnet.runtime\n"
        "names = [m.name for m in pkgutil.walk_packages(quadnet.runtime.__path__, 'quadnet.runtime.')]\n"
        "assert {'quadnet.runtime.cli', 'quadnet.runtime.core.windows', 'quadnet.runtime.edge.service',\n"
        "        'quadnet.runtime.bench.command'} <= set(names), names\n"
        "for name in names: importlib.import_module(name)\n"
        "import onnxruntime, zenoh, imufusion\n"
        "from quadnet.runtime.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
        "    try:\n"
        "        main(['--help'])\n"
        "    except SystemExit:\n"
        "        pass\n"
        "assert '--replay' in out.getvalue() and 'replay' in out.getvalue(), out.getvalue()\n"
    )
    run_without_torch(code)


def test_help_lists_the_options_and_the_replay_subcommand() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "quadnet.runtime.cli", "replay", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0
    for option in ("--drone", "--speed", "--max", "--connect", "--listen", "--zenoh-config"):
        assert option in result.stdout


def test_the_demo_prints_one_line_per_epoch_and_the_summary() -> None:
    """README command one: replay and runtime in one process over loopback Zenoh."""
    log = need_flight(HORIZONTAL_04)
    demo = Proc(["--models", str(need_models()), "--mode", "rda", "--replay", str(log), "--max"])
    assert demo.wait(60) == 0, demo.output()
    result = run_log_detailed(log, need_models(), "rda")
    epochs = [line for line in demo.stdout if line.startswith("epoch")]
    assert len(epochs) == len(result.estimates)
    first = re.match(r"epoch +0 +N +(-?[\d.]+) +E +(-?[\d.]+) +D +(-?[\d.]+) m +dist +([\d.]+) m", epochs[0])
    e0 = result.estimates[0]
    assert first and [float(x) for x in first.groups()] == pytest.approx(
        [e0.north_m, e0.east_m, e0.down_m, e0.delta_distance_m], abs=0.006
    )
    text = "\n".join(demo.stdout)
    offline = summarize(log, result)
    rmse = float(re.search(r"per-epoch distance RMSE +([\d.]+) m", text).group(1))
    final = float(re.search(r"final position error +([\d.]+) m +\(([\d.]+)% of", text).group(1))
    assert rmse == pytest.approx(offline.distance_rmse_m, abs=6e-4)
    assert final == pytest.approx(offline.final_error_m, abs=6e-3)
    for needle in ("RMS position error", "epoch latency", "dropped by reason: oversize=0 malformed=0"):
        assert needle in text


def test_a_bad_option_is_one_clear_line(tmp_path) -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "quadnet.runtime.cli",
            "--models",
            str(need_models()),
            "--replay",
            str(tmp_path / "nope.mcap"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"runtime: error: flight log {tmp_path / 'nope.mcap'} does not exist"
    ]
