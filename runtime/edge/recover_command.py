"""``runtime recover FILE.partial [-o OUT.mcap]``: an unfinished recording (or log) made complete.

What a run killed outright (SIGKILL, power) leaves is ``NAME.mcap.partial``: its chunks up to the last
flush (about a second of run time each, ``quadnet.runtime.edge.recorder``) and no summary. This writes every
whole record of it into ``NAME.mcap`` (``quadnet.runtime.flightlog.recover``) and prints what was salvaged and
what was lost; the partial file is kept.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from quadnet.runtime.flightlog import RECORDING_FLUSH_EVERY_NS as FLUSH_EVERY_NS


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "recover",
        help="turn an unfinished recording (NAME.mcap.partial of a killed run) into a complete log",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument("partial", type=Path, metavar="FILE.partial", help="the unfinished log")
    parser.add_argument(
        "-o",
        "--out",
        type=Path,
        metavar="OUT.mcap",
        help="where the complete log goes (default: FILE without .partial)",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from quadnet.runtime.flightlog.recover import default_output, salvage, write_salvage

    found = salvage(args.partial)
    out = args.out or default_output(args.partial)
    write_salvage(found, out)
    span_s = (found.messages[-1].log_time - found.messages[0].log_time) / 1e9
    topics = ", ".join(f"{t} {n}" for t, n in found.by_topic.items())
    print(
        f"recovered {len(found.messages)} messages ({topics}) in {found.chunks} chunks, {span_s:.2f} s of "
        f"log time, metadata {', '.join(m.name for m in found.metadata) or 'none'} -> {out}"
    )
    if found.skipped:
        skipped = ", ".join(f"{n} of {why}" for why, n in found.skipped.items())
        print(f"skipped: {sum(found.skipped.values())} messages ({skipped}): not recoverable")
    if found.complete:
        print("lost: nothing (the file was complete, with its summary and footer)")
    else:
        on_disk = (
            f"the {found.lost_bytes} bytes after offset {found.good_bytes}"
            if found.lost_bytes
            else "nothing on disk"
        )
        print(
            f"lost: {on_disk} ({found.stopped_by}), and what the run had not flushed yet (a recording "
            f"flushes every {FLUSH_EVERY_NS / 1e9:g} s of run time); {found.path} is kept"
        )
    return 0
