"""`runtime` console script: streaming dead reckoning over Zenoh (and its subcommands).

    runtime --models models/ --mode rda [--replay data/flights/horizontal/path_04.mcap [--speed X | --max]
            [--gnss-window S] [--gnss-outage A:B ...]]
    runtime --models models/ --mode rda --drone '*'     (a fleet: every drone on the network)
    runtime --models models/ --mode rda --drone 'east-*' --zenoh-mode client --connect tcp/ROUTER:7447
    runtime replay LOG.mcap [--drone ID ...] [--speed X | --max] [--gnss-window S] [--gnss-outage A:B ...]
    runtime router [--listen ENDPOINT] [--zenoh-config FILE]    (a Zenoh router, for machines without zenohd)
    runtime bench [--quick] [--out reports/bench.json]
    runtime bridge --drone ID --sensor 1=MAC ... --sensor 4=MAC [--record FILE.mcap]   (Xsens DOTs over BLE)
    runtime recover FILE.mcap.partial [-o OUT.mcap]     (what a killed recording left, made complete)

Each subcommand lives in its own module that defines ``register(subparsers)`` and sets ``run``; heavy
imports (onnxruntime, zenoh sessions) happen only when a command runs, and torch never.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from quadnet.runtime import version_line
from quadnet.runtime.core import shipped
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.frames import GeodeticOrigin
from quadnet.runtime.core.manifest import TRAJECTORIES
from quadnet.runtime.core.windows import MODES
from quadnet.runtime.edge import logs
from quadnet.runtime.edge.arguments import show_defaults, zenoh_options, zenoh_settings
from quadnet.runtime.edge.process import EXIT_INTERRUPTED
from quadnet.runtime.edge.settings import DEFAULTS, HEADINGS, MODELS, RunSettings, ViewSettings

# subcommand module -> each defines register(subparsers) and sets args.run
COMMAND_MODULES = (
    "quadnet.runtime.edge.replay_command",
    "quadnet.runtime.edge.router_command",
    "quadnet.runtime.bench.command",
    "quadnet.runtime.bridge.command",
    "quadnet.runtime.edge.recover_command",
    "quadnet.runtime.mavlink.command",
)


def build_parser() -> argparse.ArgumentParser:
    from quadnet.runtime.edge.replay_command import add_gnss_options, add_replay_options

    parser = argparse.ArgumentParser(
        prog="runtime",
        usage="%(prog)s [OPTIONS]            serve: IMU samples in over Zenoh, a position per epoch out\n"
        "       %(prog)s COMMAND [OPTIONS]    {commands} (%(prog)s COMMAND --help)",
        description="QuadNet-MIMU edge runtime: IMU samples in over Zenoh, a 3D position per epoch out. "
        "Exit status: 0 done (or stopped by SIGINT/SIGTERM while serving), 1 a replay that delivered "
        "nothing, 2 a usage or input error (one line), 130 / 143 stopped by SIGINT / SIGTERM before a "
        "replay or benchmark finished.",
    )
    parser.add_argument(
        "--version",
        action="version",
        version=version_line("runtime", ("onnxruntime", "eclipse-zenoh", "numpy")),
    )
    parser.add_argument(
        "--models",
        type=Path,
        default=None,
        metavar="DIR",
        help="models directory with manifest.json (default: the models shipped with the package)",
    )
    parser.add_argument(
        "--mode",
        choices=MODES,
        default=DEFAULTS.tracker.mode,
        help="rda: model on the IMUs' mean window; ara: mean of the model over each IMU's window "
        "(default %(default)s)",
    )
    parser.add_argument(
        "--drone",
        default=DEFAULTS.tracker.drone_id,
        help="drone id (default %(default)s); '*' serves every drone on the network (quadnet/*/**), one "
        "tracker per drone id; a pattern ('east-*': '*' for any characters in the id) serves the drones it "
        "matches, so that runtimes behind one router share a fleet",
    )
    parser.add_argument(
        "--model",
        choices=MODELS,
        default=None,
        help="displacement: the displacement-vector model with its uncertainty; distance: the paper's scalar "
        "distance (and height) models of the trajectory (default: displacement when the manifest has one)",
    )
    parser.add_argument(
        "--trajectory",
        choices=TRAJECTORIES,
        default=None,
        help="the flight's trajectory (default: with --replay the log's, else unknown): the scalar models "
        "need it; the displacement path serves any, and on vertical flights takes the up axis from the "
        "height model, calibrated on the first seconds of truth",
    )
    parser.add_argument(
        "--heading",
        choices=HEADINGS,
        default=DEFAULTS.tracker.heading,
        help="sensor: the IMUs' own orientation; ahrs: imufusion on gyro+acc (default %(default)s)",
    )
    parser.add_argument(
        "--imu-to-truth-offset-s",
        type=float,
        default=DEFAULTS.tracker.imu_to_truth_offset_s,
        metavar="S",
        help="IMU clock lag behind the truth (GNSS) stream, for the alignment (with --replay: from the log)",
    )
    parser.add_argument(
        "--imus",
        type=int,
        default=DEFAULTS.tracker.max_imus,
        metavar="N",
        help="the drone's IMUs are imu/1..imu/N; samples of any other id are dropped (default %(default)s)",
    )
    parser.add_argument(
        "--max-drones",
        type=int,
        default=DEFAULTS.service.max_drones,
        metavar="N",
        help="with --drone '*': serve at most N drones, refuse new ids beyond (default %(default)s); memory: "
        "about 0.6 MB a drone served above the runtime's own 130 MB (measured: 128 drones flooding valid "
        "samples peaked at 200 MB), so 1000 drones need about 0.7 GB",
    )
    parser.add_argument(
        "--drone-idle-s",
        type=float,
        default=DEFAULTS.service.drone_idle_s,
        metavar="S",
        help="with --drone '*': forget a drone that sent nothing for S seconds (default %(default)s)",
    )
    parser.add_argument(
        "--max-payload-bytes",
        type=int,
        default=DEFAULTS.tracker.limits.max_payload_bytes,
        metavar="B",
        help="drop input messages larger than B bytes unparsed (default %(default)s); memory: Zenoh drops "
        "messages over B + 1 KiB (at least 16 KiB) before they are queued, the receive queue pins at most "
        "128 MiB of them and each drone's decoder up to 256 KiB + B (measured peak with 128 drones "
        "flooding: 200 MB at the default, 372 MB at 65536)",
    )
    parser.add_argument("--int8", action="store_true", help="run the int8 copies of the models")
    parser.add_argument(
        "--no-streaming",
        action="store_true",
        help="always run the whole models at an epoch's close, not their streaming pairs "
        "(which run most of the inference one sample ahead)",
    )
    parser.add_argument("--quiet", action="store_true", help="no line per epoch (e.g. a fleet's runtime)")
    parser.add_argument(
        "--record",
        type=Path,
        metavar="FILE.mcap",
        help="record every input sample and estimate into one MCAP log",
    )
    parser.add_argument(
        "--foxglove",
        nargs="?",
        const=f"{DEFAULTS.view.host}:{DEFAULTS.view.port}",
        metavar="HOST:PORT",
        help="serve the run live to Foxglove over its WebSocket protocol (default %(const)s; port 0: any "
        "free one); needs the view extra",
    )
    parser.add_argument(
        "--origin",
        metavar="LAT,LON[,ALT]",
        help="where the NED origin is on the earth (deg, deg, m): the recording and the live view get "
        "foxglove.LocationFix positions (default: the replayed log's geodetic_origin, if it has one)",
    )
    parser.add_argument(
        "--diagnostics",
        type=Path,
        metavar="FILE.json",
        help="write the run's diagnostics record (counters, drops by reason, latency stages) here at exit",
    )
    parser.add_argument(
        "--replay",
        type=Path,
        metavar="LOG.mcap",
        help="replay this flight log in the same process, then print the summary against truth",
    )
    add_replay_options(parser)
    add_gnss_options(parser)
    zenoh_options(parser)
    parser.set_defaults(run=run_main)
    # prog: the subcommands' usage starts "runtime NAME", not with the custom usage above.
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", title="commands (optional)", prog="runtime"
    )
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    names = list(sub.choices)  # every subcommand in the usage line, whoever adds one
    parser.usage = (parser.usage or "").replace("{commands}", f"{', '.join(names[:-1])} or {names[-1]}")
    return show_defaults(parser)


def run_main(args: argparse.Namespace) -> int:
    from quadnet.runtime.edge.replay_command import gnss_plan
    from quadnet.runtime.edge.service import run_service

    if gnss_plan(args) is not None and args.replay is None:
        raise QuadnetError(
            "--gnss-window and --gnss-outage choose a replay's fixes: give --replay LOG.mcap too"
        )

    run = RunSettings(
        models_dir=args.models or shipped.models_dir(),
        mode=args.mode,
        drone_id=args.drone,
        trajectory=args.trajectory,
        model=args.model,
        heading=args.heading,
        imu_to_truth_offset_s=args.imu_to_truth_offset_s,
        precision="int8" if args.int8 else "float32",
        streaming=not args.no_streaming,
        zenoh=zenoh_settings(args),
        record=args.record,
        replay=shipped.flight_log(args.replay) if args.replay else None,
        replay_settings=replace(
            DEFAULTS.replay,
            drone_id=DEFAULTS.replay.drone_id if "*" in args.drone else args.drone,
            speed=args.speed,
            max_speed=args.max_speed,
            gnss=gnss_plan(args),
            single_samples=args.single_samples,
            batch_max_age_s=args.batch_ms / 1e3,
        ),
        quiet=args.quiet,
        diagnostics=args.diagnostics,
        imus=args.imus,
        limits=replace(DEFAULTS.tracker.limits, max_payload_bytes=args.max_payload_bytes),
        service=replace(DEFAULTS.service, max_drones=args.max_drones, drone_idle_s=args.drone_idle_s),
        view=ViewSettings.parse(args.foxglove) if args.foxglove else None,
        origin=GeodeticOrigin.parse(args.origin) if args.origin else None,
    )
    return run_service(run)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logs.configure_from(args)
    try:
        return int(args.run(args) or 0)
    except QuadnetError as exc:
        if getattr(args, "log_format", None) == "json":  # a log collector's stream stays JSON
            logging.getLogger("runtime").error(f"error: {exc}")
        else:
            print(f"runtime: error: {exc}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:
        print("runtime: interrupted", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
