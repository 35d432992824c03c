"""What users expect of both commands: --version, help and a default on every option, a usage line that does
not make a subcommand look required, one line naming the train extra on the edge install, and the exit
status (0 done, 2 usage or input, 130 SIGINT before the end) through the real entry points."""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from _runtime_support import HORIZONTAL_04, ROOT, Proc, need_flight, need_models

import quadnet.runtime.cli
import quadnet.trainer.cli

PARSERS = {"runtime": quadnet.runtime.cli.build_parser, "trainer": quadnet.trainer.cli.build_parser}


def options(parser: argparse.ArgumentParser, name: str) -> Iterator[tuple[str, argparse.Action]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, p in action.choices.items():
                yield from options(p, f"{name} {sub}")
        elif not isinstance(action, argparse._HelpAction | argparse._VersionAction):
            yield name, action


def python(*args: str, code: str | None = None, timeout_s: float = 60) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-c", code, *args] if code else [sys.executable, *args]
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)


def test_every_option_has_help_and_says_its_default() -> None:
    """Every option, the subcommands' included (a default the help does not mention is appended by
    ``show_defaults``; a missing help is not)."""
    missing = []
    for tool, build in PARSERS.items():
        for command, action in options(build(), tool):
            shown = action.help or ""
            default = action.default
            meaningful = default not in (None, False, "", argparse.SUPPRESS) and default != []
            if not shown or (meaningful and "default" not in shown):
                missing.append(f"{command} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, f"options without help, or without their default in it: {missing}"


@pytest.mark.parametrize("tool", ["runtime", "trainer"])
def test_version(tool: str) -> None:
    result = python("-m", f"{tool}.cli", "--version")
    assert result.returncode == 0
    assert re.fullmatch(rf"{tool} \d+\.\d+\.\d+ \((\S+ [^,]+, )*\S+ [^,]+\)\n", result.stdout), result.stdout


def test_runtime_usage_shows_the_subcommand_as_optional() -> None:
    usage = quadnet.runtime.cli.build_parser().format_usage()
    first, second = usage.splitlines()[:2]
    assert first.startswith("usage: runtime [OPTIONS] ") and "COMMAND" not in first
    assert second.split()[:3] == ["runtime", "COMMAND", "[OPTIONS]"]
    bench = python("-m", "quadnet.runtime.cli", "bench", "--help").stdout
    assert "``" not in bench and "runtime bench:" in bench  # no reStructuredText marks


def test_runtime_usage_line_names_every_subcommand() -> None:
    result = python("-m", "quadnet.runtime.cli", "--help")
    usage = result.stdout.split("\n\n")[0]  # the usage block, before the description
    (sub,) = (
        a for a in quadnet.runtime.cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction)
    )
    assert result.returncode == 0 and len(sub.choices) >= 6
    for name in sub.choices:
        assert re.search(rf"\b{name}\b", usage), (name, usage)


def hidden(*modules: str) -> str:
    """Python code that makes ``modules`` unimportable (as on the edge install), then runs trainer's main."""
    return (
        "import sys\n"
        f"for name in {list(modules)!r}:\n"
        "    sys.modules[name] = None\n"
        "from quadnet.trainer.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )


@pytest.mark.parametrize(
    ("args", "missing"),
    [
        (["train", "D1", "distance", "--config", "tiny", "--epochs", "1"], "torch"),
        (["export", "--runs", "runs", "--names", "D3-distance"], "torch"),
        (["stamp", "--models", "models"], "onnx"),
    ],
)
def test_a_trainer_command_on_the_edge_install_names_the_train_extra(args: list[str], missing: str) -> None:
    result = python(*args, code=hidden("torch", "onnx", "matplotlib"))
    assert result.returncode == 2, result.stderr
    assert result.stderr.splitlines() == [
        f"trainer: error: `trainer {args[0]}` needs {missing}, which this install lacks (the edge install "
        "has no training): pip install 'quadnet-mimu[train]' (in a checkout: pip install -e '.[train]')"
    ]
    helped = python("--help", code=hidden("torch", "onnx", "matplotlib"))
    assert helped.returncode == 0 and "stamp" in helped.stdout


@pytest.mark.parametrize(
    "argv",
    [
        ["-m", "quadnet.runtime.cli", "--mode", "nope"],
        ["-m", "quadnet.runtime.cli", "replay"],
        ["-m", "quadnet.runtime.cli", "--models", "no-such-dir"],
        ["-m", "quadnet.trainer.cli"],
        ["-m", "quadnet.trainer.cli", "train", "D9", "distance"],
    ],
)
def test_usage_and_input_errors_exit_2(argv: list[str]) -> None:
    result = python(*argv)
    assert result.returncode == 2, result
    assert "Traceback" not in result.stderr and re.search(
        r"^(runtime|trainer)( [a-z-]+)?: error: ", result.stderr, re.M
    )


def test_sigint_before_the_end_exits_130() -> None:
    """A replay (in the runtime or on its own) that SIGINT stops before the end: 130; a serving runtime and
    the router: 0 (their test_runtime_zenoh and test_runtime_router tests)."""
    need_models()
    demo = Proc(["--models", str(need_models()), "--replay", str(need_flight(HORIZONTAL_04))])
    replay = Proc(["replay", str(HORIZONTAL_04), "--wait-s", "30"])  # nobody subscribes: it waits
    try:
        demo.wait_for(r"^epoch +1 ", stream="stdout")
        replay.wait_for(r"replay: listening on ", stream="stdout")
        for proc in (demo, replay):
            proc.signal(signal.SIGINT)
        assert demo.wait(10) == 130, demo.output()
        assert replay.wait(10) == 130, replay.output()
    finally:
        demo.kill()
        replay.kill()
    assert any(" runtime: stopped by SIGINT" in line for line in demo.stderr)
    assert "summary" not in "\n".join(demo.stdout)


def test_sigint_interrupts_a_trainer_command_with_130(tmp_path: Path) -> None:
    flights = tmp_path / "flights" / "horizontal"
    flights.mkdir(parents=True)
    for p in (1, 2, 3, 4, 5):  # a few real flights: test 4, validation 3, training 1, 2, 5
        (flights / f"path_{p:02d}.mcap").symlink_to(need_flight(HORIZONTAL_04.parent / f"path_{p:02d}.mcap"))
    args = ["train", "D1", "distance", "--config", "tiny", "--epochs", "500", "--runs", str(tmp_path)]
    args += ["--flights", str(flights.parent)]
    # SIGINT as a terminal delivers it: a suite started in the background by a non-interactive shell runs
    # with SIGINT ignored, which a child inherits (and Python then installs no KeyboardInterrupt for it).
    proc = subprocess.Popen(
        [sys.executable, "-m", "quadnet.trainer.cli", *args],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    err: list[bytes] = []
    # Whole chunks, not a character a call: in a full suite the reader competes for the GIL with other tests'
    # threads, and a reader that falls behind sees the progress bar after the tiny training's early stop.
    fd = proc.stderr.fileno()
    reader = threading.Thread(target=lambda: err.extend(iter(lambda: os.read(fd, 65536), b"")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60
        while b"train distance" not in b"".join(err):  # its progress bar: training has started
            assert time.monotonic() < deadline and proc.poll() is None, "".join(err)
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(5)
    text = b"".join(err).decode(errors="replace")
    assert text.rstrip().endswith("trainer: interrupted") and "Traceback" not in text, text
