"""``runtime mavlink``: the autopilot's GNSS in as fixes, the runtime's estimates out to the autopilot.

    runtime mavlink [CONNECTION] [--drone ID] [--output odometry|vision] [--system-id N] [--component-id N]
                    [--target-system N] [--gps-rate-hz HZ] [--home LAT,LON[,ALT]] [--source-switch]
                    [zenoh options as every command]

CONNECTION as pymavlink spells it: udpin:0.0.0.0:14540 (default: the port PX4 sends its onboard link
to), udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, /dev/ttyACM0,921600. One process per drone, beside
the runtime. Needs the mavlink extra (pymavlink, pymap3d, pyserial): pip install '.[mavlink]'. Serves until
SIGINT/SIGTERM (exit 0).
"""

from __future__ import annotations

import argparse
import logging
import threading
from dataclasses import replace
from typing import TYPE_CHECKING

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.frames import GeodeticOrigin
from quadnet.runtime.edge.arguments import zenoh_options, zenoh_settings
from quadnet.runtime.edge.process import stop_on_signals

if TYPE_CHECKING:
    from quadnet.runtime.mavlink.settings import MavlinkSettings


def register(subparsers: argparse._SubParsersAction) -> None:
    from quadnet.runtime.mavlink.settings import DEFAULTS, ESTIMATOR_TYPES, OUTPUTS

    parser = subparsers.add_parser(
        "mavlink",
        help="the flight controller's GNSS in as fixes, the estimates out to it as MAVLink ODOMETRY "
        "(needs the mavlink extra)",
        description=(__doc__ or "").replace("``", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "connection",
        nargs="?",
        default=DEFAULTS.connection,
        metavar="CONNECTION",
        help="the autopilot link: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or "
        "DEVICE[,BAUD] (default %(default)s)",
    )
    parser.add_argument(
        "--drone", default=DEFAULTS.drone_id, help="drone id in the keys (default %(default)s)"
    )
    parser.add_argument(
        "--baud",
        type=int,
        default=DEFAULTS.baud,
        help="serial rate when CONNECTION has none (default %(default)s)",
    )
    parser.add_argument(
        "--output",
        choices=OUTPUTS,
        default=DEFAULTS.output,
        help="odometry: ODOMETRY (PX4, ArduPilot 4.1+); vision: VISION_POSITION_ESTIMATE, for older "
        "ArduPilot (default %(default)s)",
    )
    parser.add_argument(
        "--rate-hz",
        type=float,
        default=DEFAULTS.rate_hz,
        metavar="HZ",
        help="poses per second to the autopilot: each epoch's, and between them the last one moved on by "
        "its velocity (PX4 fuses no external vision slower than 5 Hz, ArduPilot asks for 4 Hz); 0: one "
        "per epoch (default %(default)s)",
    )
    parser.add_argument(
        "--estimator-type",
        choices=list(ESTIMATOR_TYPES),
        default=DEFAULTS.estimator_type,
        help="ODOMETRY.estimator_type: PX4 fuses vio, vision and unknown as external vision (default "
        "%(default)s)",
    )
    parser.add_argument(
        "--system-id",
        type=int,
        default=DEFAULTS.system_id,
        help="this process's MAVLink system id (default %(default)s: the drone's)",
    )
    parser.add_argument(
        "--component-id",
        type=int,
        default=DEFAULTS.component_id,
        help="this process's MAVLink component id (default %(default)s: "
        "MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)",
    )
    parser.add_argument(
        "--target-system",
        type=int,
        default=DEFAULTS.target_system,
        help="the autopilot's system id (default %(default)s: the first flight controller heard)",
    )
    parser.add_argument(
        "--target-component",
        type=int,
        default=DEFAULTS.target_component,
        help="the autopilot's component id (default %(default)s)",
    )
    parser.add_argument(
        "--gps-rate-hz",
        type=float,
        default=DEFAULTS.gps_rate_hz,
        metavar="HZ",
        help="ask the autopilot for GPS_RAW_INT at this rate (MAV_CMD_SET_MESSAGE_INTERVAL; 0: leave its "
        "streams alone; default %(default)s)",
    )
    parser.add_argument(
        "--home",
        metavar="LAT,LON[,ALT]",
        help="the NED origin of the fixes (deg, deg, m MSL; default: the first 3D fix)",
    )
    parser.add_argument(
        "--source-switch",
        action="store_true",
        help="ArduPilot: switch the EKF source set to 2 (external navigation) when the estimates turn to "
        "dead reckoning, back to 1 on GNSS (MAV_CMD_SET_EKF_SOURCE_SET)",
    )
    parser.add_argument(
        "--link-timeout-s",
        type=float,
        default=DEFAULTS.link_timeout_s,
        metavar="S",
        help="the autopilot silent this long: link lost, re-established (default %(default)s)",
    )
    parser.add_argument(
        "--heartbeat-s",
        type=float,
        default=DEFAULTS.heartbeat_period_s,
        metavar="S",
        help="this process's heartbeat period (default %(default)s)",
    )
    zenoh_options(parser, suppress=True)
    parser.set_defaults(run=run)


def _need_extra() -> None:
    for name in ("pymavlink", "pymap3d", "serial"):
        try:
            __import__(name)
        except ImportError as exc:
            raise QuadnetError(
                f"runtime mavlink needs the mavlink extra ({exc.name} is not installed): "
                "pip install '.[mavlink]'"
            ) from exc


def settings_of(args: argparse.Namespace) -> MavlinkSettings:
    from quadnet.runtime.mavlink.settings import DEFAULTS

    return replace(
        DEFAULTS,
        drone_id=args.drone,
        connection=args.connection,
        baud=args.baud,
        output=args.output,
        estimator_type=args.estimator_type,
        system_id=args.system_id,
        component_id=args.component_id,
        target_system=args.target_system,
        target_component=args.target_component,
        gps_rate_hz=args.gps_rate_hz,
        home=GeodeticOrigin.parse(args.home) if args.home else None,
        source_switch=args.source_switch,
        link_timeout_s=args.link_timeout_s,
        heartbeat_period_s=args.heartbeat_s,
        rate_hz=args.rate_hz,
        zenoh=zenoh_settings(args),
    )


def _say(line: str) -> None:
    logging.getLogger("quadnet.runtime.mavlink").info(line)


def run(args: argparse.Namespace) -> int:
    _need_extra()
    from quadnet.runtime.mavlink.transport import parse_connection

    settings = settings_of(args)
    parse_connection(settings.connection, settings.baud)  # a bad string fails before the session opens
    from quadnet.runtime.edge.transport import open_session, plan_session
    from quadnet.runtime.mavlink.service import MavlinkService, summary_line

    plan = plan_session(settings.zenoh)
    stop = threading.Event()
    with stop_on_signals(stop) as caught, open_session(plan, stop, _say) as session:
        service = MavlinkService(settings, session)
        where = f"; listening on {', '.join(plan.listen)}" if plan.listen else ""
        drone = settings.drone_id
        _say(
            f"ready: drone {drone}, autopilot on {settings.connection}: GNSS -> quadnet/{drone}/truth, "
            f"quadnet/{drone}/position -> {settings.output}{where}"
        )
        final = service.run(stop)
    from quadnet.runtime.edge.process import signal_name

    why = f"stopped by {signal_name(caught[0])}" if caught else "stopped"
    _say(f"{why}: {summary_line(final)}")
    return 0
