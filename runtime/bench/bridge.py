"""``runtime bench``'s bridge figures: four emulated DOTs (``quadnet.runtime.bridge.emulation``) streaming a
flight at 60 Hz in real time, measured twice in this process:

1. the emulation alone: the fakes, the emulated link and bleak clients that only decode each notification
   (CPU per notification; link latency = a notification's callback minus its sample's due time);
2. the bridge: the same fakes into ``quadnet.runtime.bridge.bridge.Bridge`` publishing on Zenoh to a
subscriber in
   a child process: CPU per notification, CPU per sensor at 60 Hz, and the latency from a notification's
   arrival (its callback) to the return of its Zenoh put, p50/p99.

The bridge's own cost is (2) minus (1): on a drone the emulation is replaced by the radio and BlueZ.
``quick``: seconds instead of half a minute (tests). Needs the bridge extra and bumble (the dev extra).
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from quadnet.runtime.core.shipped import flights_dir

FLIGHT = flights_dir() / "horizontal" / "path_04.mcap"
DRONE = "bench-bridge"
SUBSCRIBER = """
import sys, time, zenoh
from quadnet.contract.messages_pb2 import ImuBatch
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.transport import encoding_of, open_session, plan_session
count = [0]
BATCH = encoding_of(ImuBatch)
def got(sample):  # samples: a batch's, or one a message
    n = len(ImuBatch.FromString(sample.payload.to_bytes()).sensor_time_us) if sample.encoding == BATCH else 1
    count[0] += n
with open_session(plan_session(ZenohSettings(listen=(sys.argv[1],)))) as s:
    sub = s.declare_subscriber(sys.argv[2], got)
    print("ready", flush=True)
    sys.stdin.readline()
    print(count[0], flush=True)
"""


def bridge_figures(quick: bool = False, flight: Path = FLIGHT) -> dict[str, Any]:
    """The figures (``{"skipped": why}`` without the bridge extra or bumble)."""
    try:
        import bleak  # noqa: F401
        import bumble  # noqa: F401
    except ImportError as exc:
        return {"skipped": f"{exc.name} is not installed (the bridge and dev extras)"}
    print("bench: bridge: four emulated DOTs at 60 Hz, real time", file=sys.stderr, flush=True)
    return asyncio.run(_measure(flight, 2.0 if quick else 30.0))


async def _world(flight: Path, seconds: float):
    from quadnet.runtime.bridge.emulation.world import MACS, FakeSpec, World, rows_from_log

    rows = rows_from_log(flight, every=2, seconds=seconds + 3.0)
    return await World.create([FakeSpec(MACS[k - 1], rows[k], synced=True) for k in sorted(rows)], speed=1.0)


async def _emulation_alone(flight: Path, seconds: float) -> dict[str, Any]:
    from bleak import BleakClient

    from quadnet.runtime.bridge import protocol as P

    world = await _world(flight, seconds)
    kwargs = world.backend().client_kwargs
    counts = [0]
    delays: list[int] = []
    clients = []
    try:
        for fake in world.fakes:
            client = BleakClient(fake.mac, **kwargs)
            await client.connect()

            def on(_c: object, data: bytearray, fake=fake) -> None:
                t = P.decode_custom5(data)[0]
                counts[0] += 1
                sent = fake.sample_times.get(t)
                if sent is not None:
                    delays.append(world.clock.now_us() - int(sent[1] * 1e6))

            await client.start_notify(P.uuid(P.LONG_PAYLOAD), on)
            await client.write_gatt_char(P.uuid(P.MEASUREMENT_CONTROL), P.measurement_control(True, 26), True)
            clients.append(client)
        await world.clock.sleep(1.0)
        n0, cpu0, wall0 = counts[0], time.process_time(), time.perf_counter()
        await world.clock.sleep(seconds)
        n, cpu, wall = counts[0] - n0, time.process_time() - cpu0, time.perf_counter() - wall0
    finally:
        for client in clients:
            await client.disconnect()
        world.close()
    return {
        "notifications": n,
        **_cpu(n, cpu, wall),
        "link_latency_us": _percentiles(np.array(delays[len(delays) // 10 :], np.float64)),
    }


async def _bridge(flight: Path, seconds: float, endpoint: str) -> dict[str, Any]:
    from quadnet.runtime.bridge.bridge import Bridge
    from quadnet.runtime.bridge.emulation.world import MACS
    from quadnet.runtime.bridge.output import Publishers
    from quadnet.runtime.bridge.settings import BridgeSettings, SensorSpec
    from quadnet.runtime.edge.settings import ZenohSettings
    from quadnet.runtime.edge.transport import open_session, plan_session

    world = await _world(flight, seconds)
    settings = BridgeSettings(drone_id=DRONE, sensors=tuple(SensorSpec(k, MACS[k - 1]) for k in range(1, 5)))
    with open_session(plan_session(ZenohSettings(connect=(endpoint,), listen_when_alone=False))) as session:
        publishers = Publishers(session, DRONE, [1, 2, 3, 4])
        bridge = Bridge(settings, world.backend(), publishers, log=lambda _line: None)
        task = asyncio.create_task(bridge.run())
        try:
            while not all(st.samples > 0 for st in bridge.stats.values()):
                await asyncio.sleep(0.05)
            await world.clock.sleep(1.5)  # past every sensor's warm-up
            n0 = sum(st.samples for st in bridge.stats.values())
            lat0 = bridge.latency_count
            cpu0, wall0 = time.process_time(), time.perf_counter()
            await world.clock.sleep(seconds)
            n = sum(st.samples for st in bridge.stats.values()) - n0
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
            count = bridge.latency_count - lat0
            latency = np.sort(bridge.latency_ns[lat0 % len(bridge.latency_ns) :][:count]) / 1e3
        finally:
            bridge.stop.set()
            await task
            publishers.close()
            world.close()
    return {
        "published": n,
        **_cpu(n, cpu, wall),
        "arrival_to_publish_us": {**_percentiles(latency), "count": int(latency.size)},
        "gaps": sum(st.gaps for st in bridge.stats.values()),
    }


def _cpu(n: int, cpu_s: float, wall_s: float) -> dict[str, float]:
    return {
        "wall_s": round(wall_s, 2),
        "cpu_us_per_notification": round(cpu_s / max(1, n) * 1e6, 1),
        "cpu_pct_of_core": round(cpu_s / wall_s * 100, 1),
    }


def _percentiles(values_us: np.ndarray) -> dict[str, float]:
    return {q: round(float(np.percentile(values_us, int(q[1:]))), 1) for q in ("p50", "p99")}


async def _measure(flight: Path, seconds: float) -> dict[str, Any]:
    from quadnet.runtime.edge.transport import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    child = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, endpoint, f"quadnet/{DRONE}/**"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None and child.stdin is not None
        child.stdout.readline()  # "ready"
        alone = await _emulation_alone(flight, seconds)
        full = await _bridge(flight, seconds, endpoint)
        child.stdin.write("\n")
        child.stdin.flush()
        received = int(child.stdout.readline() or 0)
    finally:
        child.kill()
        child.wait(5)
    own = full["cpu_us_per_notification"] - alone["cpu_us_per_notification"]
    return {
        "flight": str(flight),
        "sensors": 4,
        "rate_hz": 60,
        "seconds": seconds,
        "emulation_alone": alone,
        "bridge_with_emulation": full,
        "subscriber_received": received,
        "bridge_cpu_us_per_notification": round(own, 1),
        # What the bridge itself costs per sensor streaming 60 Hz, % of one core (emulation subtracted).
        "bridge_cpu_pct_per_sensor_at_60hz": round(own * 60 / 1e4, 2),
        "arrival_to_publish_p50_us": full["arrival_to_publish_us"]["p50"],
        "arrival_to_publish_p99_us": full["arrival_to_publish_us"]["p99"],
    }


def format_line(figures: dict[str, Any]) -> str:
    """The bench table's line."""
    if "skipped" in figures:
        return f"bridge: skipped ({figures['skipped']})"
    alone, full = figures["emulation_alone"], figures["bridge_with_emulation"]
    return (
        f"bridge: 4 emulated DOTs at 60 Hz: {figures['bridge_cpu_pct_per_sensor_at_60hz']:.2f}% of a core "
        f"per sensor ({figures['bridge_cpu_us_per_notification']:.0f} us per notification; the emulation "
        f"itself {alone['cpu_us_per_notification']:.0f} us), arrival -> Zenoh publish p50 "
        f"{figures['arrival_to_publish_p50_us']:.0f} / p99 {figures['arrival_to_publish_p99_us']:.0f} us "
        f"(emulated link p50 {alone['link_latency_us']['p50'] / 1e3:.1f} ms), {full['published']} published"
    )
