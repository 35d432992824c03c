"""The services' log: Python ``logging`` to stderr, with levels and UTC timestamps, as text or as one JSON
object per line (``--log-format json``, for a fleet's log collector), repeated lines rate-limited.

What a person reads on the console stays apart: the per-epoch lines and the replay summary go to stdout as
plain lines (``quadnet.runtime.edge.console``), a usage or input error is one plain ``runtime: error:`` line.
Every long-running command (the runtime, ``replay``, ``router``, ``bridge``, ``mavlink``, the recorder and the
live view inside the runtime) logs through the loggers named after it, so that one option sets them all.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from typing import TextIO

from quadnet.runtime.core.ratelimit import RateLimit, RateLimitFilter

LEVELS = ("debug", "info", "warning", "error")
FORMATS = ("text", "json")
DEFAULT_LEVEL = "info"
DEFAULT_FORMAT = "text"
# The same line over and over (a peer misbehaving in a loop): 10 at once, then one every 2 s, per line.
REPEATS = {"per_s": 0.5, "burst": 10}
_HANDLER_FLAG = "_quadnet_handler"
# LogRecord's own attributes: anything else on a record came in through ``extra=`` and goes in the JSON.
_RECORD_FIELDS = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime"}


def _utc(record: logging.LogRecord) -> str:
    seconds = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
    return f"{seconds}.{int(record.msecs):03d}Z"


class TextFormatter(logging.Formatter):
    """``2026-12-21T18:20:01.123Z INFO runtime: ready: ...``"""

    def format(self, record: logging.LogRecord) -> str:
        line = f"{_utc(record)} {record.levelname} {record.name}: {record.getMessage()}"
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


class JsonFormatter(logging.Formatter):
    """``{"time": "2026-...Z", "level": "INFO", "logger": "runtime", "message": "ready: ...", ...}``: one
    object per line (newlines in a message are escaped), with the record's ``extra`` fields."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, object] = {
            "time": _utc(record),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        for key, value in vars(record).items():
            if key not in _RECORD_FIELDS and not key.startswith("_"):
                out[key] = value if isinstance(value, str | int | float | bool | None) else repr(value)
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, ensure_ascii=False)


class RepeatKey(RateLimitFilter):
    """The rate limit keyed by the line's template (its text where it has no ``%`` arguments): the same
    message over and over is limited, different ones are not."""

    def filter(self, record: logging.LogRecord) -> bool:
        template = record.msg if isinstance(record.msg, str) else repr(record.msg)
        key = (record.name, record.levelno, template)
        if not self.limit.allow(key):
            return False
        suppressed = self.limit.take_suppressed(key)
        if suppressed:
            record.msg = f"{record.getMessage()} ({suppressed} more like it not shown)"
            record.args = ()
        return True


_format = DEFAULT_FORMAT


class _Stderr(logging.StreamHandler):
    """To whatever ``sys.stderr`` is when a record is written (a ``main()`` run under a test's captured
    stderr leaves no handler on a closed stream behind)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property  # type: ignore[override]
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, value: TextIO) -> None:
        pass


def formatter() -> logging.Formatter:
    """The formatter of the configured format (text before ``configure``)."""
    return JsonFormatter() if _format == "json" else TextFormatter()


def configure(
    level: str = DEFAULT_LEVEL, log_format: str = DEFAULT_FORMAT, stream: TextIO | None = None
) -> logging.Handler:
    """The root logger's one handler to ``stream`` (stderr); again: replaces the one set before (a
    ``main()`` called twice in one process)."""
    global _format
    if level not in LEVELS or log_format not in FORMATS:
        raise ValueError(f"log level {level!r} / format {log_format!r}")
    _format = log_format
    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, _HANDLER_FLAG, False)]:
        root.removeHandler(old)
    handler = logging.StreamHandler(stream) if stream is not None else _Stderr()
    setattr(handler, _HANDLER_FLAG, True)
    handler.setFormatter(formatter())
    handler.addFilter(RepeatKey(RateLimit(**REPEATS)))
    root.addHandler(handler)
    root.setLevel(level.upper())
    return handler


def log_options(parser: argparse.ArgumentParser, suppress: bool = False) -> None:
    """``--log-level`` and ``--log-format`` (``suppress``: as for the Zenoh options, so that they may
    stand before or after a subcommand's name)."""

    def default(value: object) -> object:
        return argparse.SUPPRESS if suppress else value

    group = parser.add_argument_group("log")
    group.add_argument(
        "--log-level",
        choices=LEVELS,
        default=default(DEFAULT_LEVEL),
        help=f"the service log's least level, on stderr (default {DEFAULT_LEVEL})",
    )
    group.add_argument(
        "--log-format",
        choices=FORMATS,
        default=default(DEFAULT_FORMAT),
        help="text: 'UTC-time LEVEL logger: message' lines; json: one JSON object per line (time, level, "
        f"logger, message) for a log collector (default {DEFAULT_FORMAT})",
    )


def configure_from(args: argparse.Namespace) -> logging.Handler:
    return configure(getattr(args, "log_level", DEFAULT_LEVEL), getattr(args, "log_format", DEFAULT_FORMAT))
