"""``runtime replay LOG.mcap``: the command line of ``quadnet.runtime.edge.replay``."""

from __future__ import annotations

import argparse
import logging
import threading
from dataclasses import replace
from pathlib import Path

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.protocols import DATASET_GNSS_WINDOW_S, GnssPlan, parse_outage
from quadnet.runtime.core.shipped import flight_log
from quadnet.runtime.edge.arguments import zenoh_options, zenoh_settings
from quadnet.runtime.edge.process import EXIT_UNDELIVERED, exit_status, stop_on_signals
from quadnet.runtime.edge.replay import ReplayStats, replay_log, replay_topics
from quadnet.runtime.edge.settings import DEFAULTS
from quadnet.runtime.edge.transport import open_session, plan_session


def add_replay_options(parser: argparse.ArgumentParser) -> None:
    """How a replay plays (--speed / --max) and how it sends the IMU samples (batches or single)."""
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument(
        "--speed",
        type=float,
        default=DEFAULTS.replay.speed,
        metavar="X",
        help="play X times faster than recorded (default 1: real time)",
    )
    speed.add_argument(
        "--max", action="store_true", dest="max_speed", help="as fast as the subscriber keeps up"
    )
    parser.add_argument(
        "--single-samples",
        action="store_true",
        help="publish each IMU sample in its own ImuSample message (default: ImuBatch messages of up to "
        "--batch-ms of one IMU's samples, ended right after the samples that reach an epoch's end, so that "
        "no epoch waits for a batch)",
    )
    parser.add_argument(
        "--batch-ms",
        type=float,
        default=DEFAULTS.replay.batch_max_age_s * 1e3,
        metavar="MS",
        help="a batch holds at most MS milliseconds of one IMU's samples (default %(default)g; at most 8)",
    )


def add_gnss_options(parser: argparse.ArgumentParser) -> None:
    """Which of the log's GNSS fixes (its truth) the replay publishes (``quadnet.runtime.core.protocols``)."""
    parser.add_argument(
        "--gnss-window",
        metavar="S",
        default=None,
        help="publish the log's fixes of its first S seconds only, 'all' for every one (default: a dataset "
        f"log's first {DATASET_GNSS_WINDOW_S:g} s, a recording's every fix)",
    )
    parser.add_argument(
        "--gnss-outage",
        action="append",
        metavar="A:B",
        default=[],
        help="drop the fixes from A to B seconds into the flight (repeatable; then the window defaults to "
        "every fix)",
    )


def gnss_plan(args: argparse.Namespace) -> GnssPlan | None:
    """The plan the options give; None where they give none (the log's default)."""
    if args.gnss_window is None and not args.gnss_outage:
        return None
    window = None
    if args.gnss_window is not None and args.gnss_window != "all":
        try:
            window = float(args.gnss_window)
        except ValueError:
            raise QuadnetError(
                f"--gnss-window {args.gnss_window!r}: give seconds (e.g. 20) or 'all'"
            ) from None
    return GnssPlan(window_s=window, outages=tuple(parse_outage(t) for t in args.gnss_outage))


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="publish a flight log on Zenoh with its recorded timing",
        description="Publish a flight log on quadnet/{drone}/imu/K and quadnet/{drone}/truth with "
        "its recorded timing, timestamp_ns stamped at publish, congestion control BLOCK. With several "
        "--drone ids, each drone gets its own copy of the flight on its own keys.",
    )
    parser.add_argument(
        "log", type=Path, metavar="LOG.mcap", help="flight log (data/flights/...) or a recording"
    )
    parser.add_argument(
        "--drone",
        action="append",
        metavar="ID",
        help=f"drone id in the key expressions (repeatable; default {DEFAULTS.replay.drone_id})",
    )
    add_replay_options(parser)
    add_gnss_options(parser)
    parser.add_argument(
        "--stagger-s",
        type=float,
        default=DEFAULTS.replay.stagger_s,
        metavar="S",
        help="several drones: the k-th starts k*S seconds after the first (default %(default)s)",
    )
    parser.add_argument(
        "--start-at",
        type=float,
        default=None,
        metavar="UNIX_S",
        help="wall-clock time (seconds since the epoch) at which the first drone's flight starts, "
        "so that several replay processes play in step",
    )
    parser.add_argument(
        "--duration-s",
        type=float,
        default=None,
        metavar="S",
        help="loop the flight (sensor clocks continued) until S seconds of flight per drone",
    )
    parser.add_argument(
        "--give-up-late-s",
        type=float,
        default=None,
        metavar="S",
        help="stop when publishing falls more than S seconds behind the recorded timing",
    )
    parser.add_argument(
        "--wait-s",
        type=float,
        default=DEFAULTS.replay.wait_subscriber_s,
        help="wait this long for a subscriber before publishing (default %(default)s)",
    )
    zenoh_options(parser, suppress=True)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    drones = list(dict.fromkeys(args.drone or [DEFAULTS.replay.drone_id]))
    settings = replace(
        DEFAULTS.replay,
        drone_id=drones[0],
        speed=args.speed,
        max_speed=args.max_speed,
        wait_subscriber_s=args.wait_s,
        stagger_s=args.stagger_s,
        start_at_unix_s=args.start_at,
        duration_s=args.duration_s,
        give_up_late_s=args.give_up_late_s,
        gnss=gnss_plan(args),
        single_samples=args.single_samples,
        batch_max_age_s=args.batch_ms / 1e3,
    )
    args.log = flight_log(args.log)  # a shipped flight by name (horizontal/path_04) after a pip install
    replay_topics(args.log)  # a bad log fails before the session opens
    plan = plan_session(zenoh_settings(args))
    stop = threading.Event()
    log = logging.getLogger("replay")
    with stop_on_signals(stop) as caught, open_session(plan, stop, log.info) as session:
        if plan.listen:
            print(f"replay: listening on {', '.join(plan.listen)}", flush=True)
        stats = replay_log(session, args.log, settings, stop, drones)
    late = settings.give_up_late_s is not None and stats.max_late_s > settings.give_up_late_s
    how = "stopped" if stop.is_set() else ("gave up, behind schedule" if late else "done")
    where = f"quadnet/{drones[0]}/" if len(drones) == 1 else f"{len(drones)} drones"
    log.log(
        logging.INFO if stats.delivered or not stats.published else logging.WARNING,
        f"{how}: {stats.published} messages{'' if settings.single_samples else ' (batched samples)'}"
        f" of {args.log} on {where} in {stats.wall_s:.2f} s"
        f" (at worst {stats.max_late_s * 1e3:.1f} ms behind schedule); {undelivered_text(stats)}",
    )
    if caught:
        return exit_status(caught)
    return EXIT_UNDELIVERED if stats.published and not stats.delivered else 0


def undelivered_text(stats: ReplayStats) -> str:
    """What the replay could not deliver, in the words of its last line."""
    if not stats.unmatched and not stats.refused:
        return "every one to a matching subscriber"
    parts = [f"{stats.unmatched} with no matching subscriber (none subscribed, or no router link)"]
    if stats.refused:
        parts.append(f"{stats.refused} refused by Zenoh")
    return f"not delivered: {', '.join(parts)}" + ("" if stats.delivered else ": nothing delivered")
