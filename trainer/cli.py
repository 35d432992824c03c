"""`trainer` console script. Each subcommand lives in its own module, which registers its parser and
imports its heavy dependencies (torch, onnx) only when it runs, so `trainer --help` and the dataset import
stay light."""

from __future__ import annotations

import argparse
import importlib
import shlex
import sys
from collections.abc import Sequence

from quadnet.runtime import version_line
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.edge.arguments import show_defaults
from quadnet.runtime.edge.process import EXIT_INTERRUPTED

DESCRIPTION = (
    "QuadNet-MIMU trainer: import flights, train QuadNet on the paper's splits, export ONNX models with "
    "models/manifest.json, reproduce the paper's tables, cross-validate. Exit status: 0 done, 2 a usage or "
    "input error or a missing train extra (one line), 130 interrupted (SIGINT)."
)
# What the `train` extra installs (pyproject.toml); the edge install has none of them.
TRAIN_EXTRA = ("torch", "onnx", "matplotlib")
INSTALL_TRAIN = "pip install 'quadnet-mimu[train]' (in a checkout: pip install -e '.[train]')"
# subcommand module -> each defines register(subparsers) and sets args.run
COMMAND_MODULES = (
    "quadnet.trainer.importer",
    "quadnet.trainer.xsens",
    "quadnet.trainer.experiments",
    "quadnet.trainer.export",
    "quadnet.trainer.reproduce",
    "quadnet.trainer.crossval",
    "quadnet.trainer.contract",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trainer", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=version_line("trainer", TRAIN_EXTRA))
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return show_defaults(parser)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    # What the run folders and the manifest record as the command that made them.
    args.command_line = shlex.join(["trainer", *argv])
    try:
        return int(args.run(args) or 0)
    except QuadnetError as exc:
        print(f"trainer: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing not in TRAIN_EXTRA:
            raise
        print(
            f"trainer: error: `trainer {args.command}` needs {missing}, which this install lacks (the edge "
            f"install has no training): {INSTALL_TRAIN}",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print("trainer: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
