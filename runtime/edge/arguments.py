"""Command-line options shared by ``runtime`` and its subcommands (Zenoh session options)."""

from __future__ import annotations

import argparse
from pathlib import Path

from quadnet.runtime.edge.logs import log_options
from quadnet.runtime.edge.settings import ZENOH_MODES, ZenohSettings


def zenoh_options(parser: argparse.ArgumentParser, suppress: bool = False) -> None:
    """``--zenoh-config``, ``--mode-zenoh``, ``--connect``, ``--listen``. Subcommands pass ``suppress`` so
    that the options may stand before or after the subcommand name."""

    def default(value: object) -> object:
        return argparse.SUPPRESS if suppress else value

    group = parser.add_argument_group("zenoh session")
    group.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        default=default(None),
        help="a zenoh json5 config (TLS, access control, routers): what it sets wins over the safe defaults "
        "(loopback, no scouting, bounded messages), the options below win over it",
    )
    group.add_argument(
        "--zenoh-mode",
        choices=ZENOH_MODES,
        default=default(None),
        help="peer or client of a zenoh router (default: the config file's, else peer)",
    )
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        default=default([]),
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        default=default([]),
        help="endpoint to listen on (repeatable; default: a free tcp/127.0.0.1 port, printed)",
    )
    log_options(parser, suppress)  # every command with a Zenoh session is a service: it logs


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    return ZenohSettings(
        mode=getattr(args, "zenoh_mode", None),
        listen=tuple(getattr(args, "listen", None) or ()),
        connect=tuple(getattr(args, "connect", None) or ()),
        config_file=getattr(args, "zenoh_config", None),
    )


def _says_nothing(default: object) -> bool:
    return default in (None, False, "", argparse.SUPPRESS) or default == []


def show_defaults(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Every option of ``parser`` and of its subcommands says its default in its help: appended where the
    help does not say it already (what users expect of --help, whoever adds an option)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                show_defaults(sub)
        elif action.help not in (None, argparse.SUPPRESS) and not _says_nothing(action.default):
            if "default" not in action.help:
                action.help += " (default %(default)s)"
    return parser
