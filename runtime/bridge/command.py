"""``runtime bridge``: four DOTs over BLE into Zenoh; ``runtime bridge --scan``: the DOTs in range.

    runtime bridge --drone ID --sensor 1=MAC --sensor 2=MAC --sensor 3=MAC --sensor 4=MAC
                   [--payload custom5|rate] [--rate 60] [--sync auto|on|off] [--filter general|dynamic]
                   [--heading-reset] [--record FILE.mcap] [zenoh options as every command]
    runtime bridge --scan [--seconds 10]

Needs the ``bridge`` extra (bleak, bleak-retry-connector); ``--emulate SPEC.json`` runs it against fake DOTs
on an emulated radio instead (``quadnet.runtime.bridge.emulation``, needs bumble: the ``dev`` extra).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from quadnet.runtime.bridge.protocol import FILTER_PROFILES, LIVE_RATES_HZ, PAYLOADS
from quadnet.runtime.bridge.settings import DEFAULTS, SYNC_MODES, BridgeSettings, parse_sensor
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.manifest import TRAJECTORIES
from quadnet.runtime.edge.arguments import zenoh_options, zenoh_settings


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bridge",
        help="stream Xsens/Movella DOT sensors over Bluetooth LE into Zenoh (needs the bridge extra)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--drone", default=DEFAULTS.drone_id, help="drone id in the keys (default %(default)s)"
    )
    parser.add_argument(
        "--sensor",
        action="append",
        default=[],
        metavar="K=MAC",
        help="IMU K is the DOT with this Bluetooth address (repeat for each sensor, K = 1..4 as placed)",
    )
    parser.add_argument(
        "--payload",
        choices=list(PAYLOADS),
        default=DEFAULTS.payload,
        help="custom5: quaternion, acc, gyr (default); rate: acc and gyr only",
    )
    parser.add_argument(
        "--rate",
        type=int,
        choices=LIVE_RATES_HZ,
        default=DEFAULTS.rate_hz,
        metavar="HZ",
        help="output rate (default %(default)s; the models are trained for 60)",
    )
    parser.add_argument(
        "--sync",
        choices=SYNC_MODES,
        default=DEFAULTS.sync,
        help="synchronise the sensors' "
        "clocks: auto (unless all are synced already), on (always), off (never)",
    )
    parser.add_argument(
        "--filter",
        choices=list(FILTER_PROFILES),
        default=DEFAULTS.filter_profile,
        help="the sensors' filter profile (default %(default)s)",
    )
    parser.add_argument(
        "--heading-reset",
        action="store_true",
        help="reset every sensor's heading after the start (the drone pointing its reference way)",
    )
    parser.add_argument(
        "--record", type=Path, metavar="FILE.mcap", help="what the bridge publishes, as a flight log"
    )
    parser.add_argument(
        "--trajectory",
        choices=TRAJECTORIES,
        default=DEFAULTS.trajectory,
        help="the flight's trajectory, kept in the recording (for `runtime --replay`)",
    )
    parser.add_argument(
        "--silence-s",
        type=float,
        default=DEFAULTS.silence_s,
        metavar="S",
        help="reconnect a sensor silent this long (default %(default)s)",
    )
    parser.add_argument(
        "--single-samples",
        action="store_true",
        help="publish each sample in its own ImuSample message (default: ImuBatch messages of up to "
        "--batch-ms of one sensor's samples, ended right after the samples that reach an epoch's end)",
    )
    parser.add_argument(
        "--batch-ms",
        type=float,
        default=DEFAULTS.batch_max_age_s * 1e3,
        metavar="MS",
        help="a batch waits at most MS milliseconds after its first sample's arrival (default %(default)g)",
    )
    parser.add_argument("--scan", action="store_true", help="list the DOTs in range: name, address, signal")
    parser.add_argument(
        "--seconds", type=float, default=10.0, metavar="S", help="--scan: how long (default 10)"
    )
    parser.add_argument(
        "--emulate",
        type=Path,
        metavar="SPEC.json",
        help="fake DOTs on an emulated radio instead of Bluetooth (tests, the benchmark, a try "
        "without sensors; needs bumble, the dev extra)",
    )
    zenoh_options(parser, suppress=True)
    parser.set_defaults(run=run)


def _need_bleak() -> None:
    try:
        import bleak  # noqa: F401
        import bleak_retry_connector  # noqa: F401
    except ImportError as exc:
        raise QuadnetError(
            f"runtime bridge needs the bridge extra ({exc.name} is not installed): pip install '.[bridge]'"
        ) from exc


def settings_of(args: argparse.Namespace) -> BridgeSettings:
    return BridgeSettings(
        drone_id=args.drone,
        sensors=tuple(parse_sensor(s) for s in args.sensor),
        payload=args.payload,
        rate_hz=args.rate,
        sync=args.sync,
        filter_profile=args.filter,
        heading_reset=args.heading_reset,
        record=args.record,
        trajectory=args.trajectory,
        zenoh=zenoh_settings(args),
        silence_s=args.silence_s,
        single_samples=args.single_samples,
        batch_max_age_s=args.batch_ms / 1e3,
    )


def run(args: argparse.Namespace) -> int:
    _need_bleak()
    settings = settings_of(args)
    if args.emulate is not None:
        _check_emulation(args.emulate)
    if args.scan:
        return asyncio.run(_scan(args.seconds, args.emulate))
    if not settings.sensors:
        raise QuadnetError(
            "give the sensors: --sensor 1=MAC ... --sensor 4=MAC (runtime bridge --scan lists them)"
        )
    from quadnet.runtime.edge.transport import open_session, plan_session
    from quadnet.runtime.flightlog import check_recording_path

    if settings.record is not None:  # before any sensor is touched, not at the end of the flight
        check_recording_path(settings.record)
    plan = plan_session(settings.zenoh)
    with open_session(plan) as session:
        if plan.listen:
            _log(f"bridge: listening on {', '.join(plan.listen)}")
        return asyncio.run(_serve(settings, session, args.emulate))


def _check_emulation(path: Path) -> None:
    if not path.is_file():
        raise QuadnetError(f"--emulate {path}: no such file")
    try:
        from quadnet.runtime.bridge.emulation.world import check_spec, load_spec
    except ImportError as exc:
        raise QuadnetError(f"--emulate needs bumble, the dev extra ({exc.name} is not installed)") from exc
    check_spec(load_spec(path))


def _log(text: str) -> None:
    """The bridge's lines ("bridge: imuK: warning: ...") as records of the logger "bridge"."""
    text = text.removeprefix("bridge: ")
    sensor, _, rest = text.partition(": warning: ")
    if rest:
        logging.getLogger("bridge").warning(f"{sensor}: {rest}")
    else:
        logging.getLogger("bridge").info(text)


@asynccontextmanager
async def _backend(emulate: Path | None) -> AsyncIterator[Any]:
    from quadnet.runtime.bridge.sensor import BleBackend

    if emulate is None:
        yield BleBackend()
        return
    try:
        from quadnet.runtime.bridge.emulation.world import emulated
    except ImportError as exc:
        raise QuadnetError(f"--emulate needs bumble, the dev extra ({exc.name} is not installed)") from exc
    async with emulated(emulate) as backend:
        yield backend


async def _preflight(backend: Any) -> None:
    """Bluetooth there at all? One clear line instead of every sensor failing to connect forever."""
    from bleak import BleakScanner

    try:
        async with BleakScanner(**backend.scanner_kwargs):
            pass
    except Exception as exc:  # BlueZ/D-Bus missing, adapter off: whatever the platform raises
        raise QuadnetError(
            f"Bluetooth is not available ({type(exc).__name__}: {exc}); is the adapter powered "
            "(bluetoothctl power on) and bluetoothd running?"
        ) from exc


async def _scan(seconds: float, emulate: Path | None) -> int:
    from bleak import BleakScanner

    from quadnet.runtime.bridge.protocol import is_dot

    async with _backend(emulate) as backend:
        await _preflight(backend)
        _log(f"bridge: scanning {seconds:g} s for Movella/Xsens DOTs")
        found = await BleakScanner.discover(seconds, return_adv=True, **backend.scanner_kwargs)
    rows = sorted(
        (
            (adv.local_name or device.name or "?", address, adv.rssi)
            for address, (device, adv) in found.items()
            if is_dot(adv.local_name or device.name, adv.manufacturer_data)
        ),
        key=lambda r: -r[2],
    )
    print(f"{'NAME':<16} {'ADDRESS':<20} {'RSSI':>8}")
    for name, address, rssi in rows:
        print(f"{name:<16} {address:<20} {rssi:>4} dBm")
    print(f"{len(rows)} DOT{'s' if len(rows) != 1 else ''} found")
    return 0


async def _serve(settings: BridgeSettings, session: Any, emulate: Path | None) -> int:
    from quadnet.runtime.bridge.bridge import Bridge
    from quadnet.runtime.bridge.output import BridgeRecorder, Publishers

    async with _backend(emulate) as backend:
        await _preflight(backend)
        publishers = Publishers(
            session, settings.drone_id, [s.imu_id for s in settings.sensors], not settings.single_samples
        )
        recorder = BridgeRecorder(settings.record) if settings.record else None
        bridge = Bridge(settings, backend, publishers, recorder, _log)
        caught: list[str] = []
        _on_signals(bridge.stop, caught)
        _log(f"bridge: drone {settings.drone_id}, {len(settings.sensors)} sensors over {backend.name}")
        try:
            await bridge.run()
        finally:
            publishers.close()
            if recorder is not None:
                recorder.close(bridge.recording_metadata())
                _log(f"bridge: recorded {recorder.message_count} messages to {recorder.path}")
    why = f"stopped by {caught[0]}" if caught else "stopped: the emulated sensors are done"
    _log(f"bridge: {why}")
    for k, st in bridge.stats.items():
        s = bridge.sessions[k]
        _log(
            f"bridge: imu{k} {s.address}: {st.samples} samples, {st.gaps} gaps, {st.reconnects} reconnects, "
            f"{bridge.timebase.breaks.get(k, 0)} clock breaks, {s.mode.name}, "
            f"{'synced' if s.synced else 'not synced'}"
        )
    return 0


def _on_signals(stop: asyncio.Event, caught: list[str]) -> None:
    """SIGINT/SIGTERM stop the bridge (measurements stopped, sensors disconnected) instead of raising."""
    if threading.current_thread() is not threading.main_thread():
        return
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):

        def handler(sig: signal.Signals = sig) -> None:
            caught.append(sig.name)
            stop.set()

        loop.add_signal_handler(sig, handler)
