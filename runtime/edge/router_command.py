"""``runtime router``: a Zenoh router for a fleet, on a machine that has no ``zenohd``.

zenoh-python runs a real router (``mode: "router"``), the same as ``zenohd`` without its plugins: runtimes,
replays, bridges and monitors connect to it as clients (``--zenoh-mode client --connect ENDPOINT``, or the
client configs in ``runtime/deploy/zenoh/``) and it routes between them, with TLS and access control
from its json5 config. Where ``zenohd`` exists, ``zenohd -c runtime/deploy/zenoh/router.json5`` runs the
same configuration. It serves until SIGINT/SIGTERM and closes its session on every exit path, within
``CLOSE_BUDGET_S``: under load a link blocked toward a stalled client (congestion control BLOCK) holds
Zenoh's close up for seconds (measured: 6.9 s with a slow subscriber beside three replays), so a close that
has not finished by then is cut short by ending the process (the clients see the router go, as on any
restart, and reconnect).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

from quadnet.runtime.edge.logs import log_options
from quadnet.runtime.edge.process import signal_name, stop_on_signals
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.transport import open_session, plan_session

log = logging.getLogger("router")

# Zenoh's own default port, on loopback unless the config file or --listen says otherwise (the project's
# safe default: a router for other machines is a deliberate choice, made in its config).
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
# From the signal to the end of the process: the README promises 2 s.
CLOSE_BUDGET_S = 1.5


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "router",
        help="run a Zenoh router for a fleet (for machines without zenohd)",
        description="Run a Zenoh router in this process (what zenohd does, without its plugins): runtimes, "
        "replays, bridges and monitors connect to it as clients. TLS and access control come from its "
        "json5 config (runtime/deploy/zenoh/router-tls.json5); it prints where it listens and serves until "
        "SIGINT or SIGTERM (exit 0).",
    )
    # SUPPRESS: the options may also stand before the subcommand name (they share the runtime's names).
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        default=argparse.SUPPRESS,
        help=f"endpoint to listen on, e.g. tcp/0.0.0.0:7447 or tls/0.0.0.0:7447 (repeatable; default: the "
        f"config file's, else {DEFAULT_LISTEN})",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        default=argparse.SUPPRESS,
        help="another router to connect to (repeatable; default: the config file's, else none)",
    )
    p.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        default=argparse.SUPPRESS,
        help="a zenoh json5 router config (TLS, access control); the options above win over it "
        "(default: none, the safe defaults: no scouting, bounded messages)",
    )
    log_options(p, suppress=True)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    settings = ZenohSettings(
        mode="router",
        listen=tuple(getattr(args, "listen", None) or ()),
        connect=tuple(getattr(args, "connect", None) or ()),
        config_file=getattr(args, "zenoh_config", None),
        listen_when_alone=False,
    )
    plan = plan_session(settings)
    if not plan.listen:
        plan = plan_session(replace(settings, listen=(DEFAULT_LISTEN,)))
    stop = threading.Event()
    with stop_on_signals(stop) as caught, open_session(plan) as session:
        links = f"; connecting to {', '.join(plan.connect)}" if plan.connect else ""
        log.info(f"listening on {', '.join(plan.listen)}{links} (zid {session.info.zid()})")
        while not stop.wait(0.1):
            pass
        stopped_at = time.monotonic()
        how = f"stopped by {signal_name(caught[0])}" if caught else "stopped"
        closer = threading.Thread(target=session.close, name="quadnet-router-close", daemon=True)
        closer.start()
        closer.join(max(0.1, CLOSE_BUDGET_S - (time.monotonic() - stopped_at)))
        if closer.is_alive():  # a blocked link holds the close up: cut it, as a restart would
            log.warning(f"{how} (links still blocked after {CLOSE_BUDGET_S:g} s were cut)")
            logging.shutdown()
            sys.stdout.flush()
            os._exit(0)
    log.info(how)
    return 0
