"""The bridge (quadnet.runtime.bridge.bridge) on an emulated radio, faults injected by the fake DOTs: four
fakes replay a recorded session (data/xsens, 60 Hz) five times faster than real time; the bridge publishes
over real Zenoh on 127.0.0.1 to this test's subscriber. Each fault gives its documented behaviour and
counters, and no sample is published twice or out of order."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from _bridge_support import check_stream, collector, endpoint

from quadnet.contract.messages_pb2 import BridgeSensorStatus
from quadnet.runtime.bridge.bridge import Bridge
from quadnet.runtime.bridge.emulation.fake_dot import Faults
from quadnet.runtime.bridge.emulation.world import MACS, FakeSpec, World, rows_from_log, synthetic_rows
from quadnet.runtime.bridge.output import Publishers
from quadnet.runtime.bridge.settings import BridgeSettings, SensorSpec
from quadnet.runtime.bridge.timebase import WRAP
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.transport import open_session, plan_session

ROOT = Path(__file__).resolve().parents[1]
SESSION = ROOT / "data" / "xsens" / "20220707_111437.mcap"
State = BridgeSensorStatus.State
DRONE = "faulty"
SPEED = 5.0


def sensors(n: int) -> tuple[SensorSpec, ...]:
    return tuple(SensorSpec(k + 1, MACS[k]) for k in range(n))


async def fly(world: World, settings: BridgeSettings, port: int, script) -> Bridge:
    """The bridge on its own Zenoh session (connected to the test's) while ``script(world, bridge)`` runs."""
    with open_session(plan_session(ZenohSettings(connect=(endpoint(port),), listen_when_alone=False))) as zs:
        publishers = Publishers(zs, settings.drone_id, [s.imu_id for s in settings.sensors])
        bridge = Bridge(settings, world.backend(), publishers, log=lambda _line: None)
        task = asyncio.create_task(bridge.run())
        try:
            await asyncio.wait_for(script(world, bridge), 60)
        finally:
            bridge.stop.set()
            await asyncio.wait_for(task, 20)
            publishers.close()
            world.close()
    return bridge


async def streaming(bridge: Bridge, timeout_s: float = 30.0) -> None:
    for _ in range(int(timeout_s / 0.02)):
        if all(st.state == State.STATE_STREAMING for st in bridge.stats.values()):
            return
        await asyncio.sleep(0.02)
    raise AssertionError(f"not every sensor streams: {bridge.stats}")


def events(bridge: Bridge, k: int) -> str:
    return "\n".join(text for imu, text, _ in bridge.events if imu == k)


def test_faults_dropped_link_loss_stall_wrap_reboot_refused_sync_battery_power_off() -> None:
    if not SESSION.is_file():
        pytest.skip(f"{SESSION} is missing")
    rows = rows_from_log(SESSION, every=2, seconds=16.0)
    specs = [
        FakeSpec(MACS[0], rows[1], start_us=300_000_000, faults=Faults(drop_every=40)),  # the sync's root
        FakeSpec(MACS[1], rows[2], start_us=WRAP - 4_000_000, faults=Faults(sync_result=0x07)),  # wraps
        FakeSpec(MACS[2], rows[3], start_us=5_000_000, drift_ppm=30.0),
        FakeSpec(MACS[3], rows[4], start_us=2_000_000_000, faults=Faults(pad_payload=True)),
    ]
    settings = BridgeSettings(drone_id=DRONE, sensors=sensors(4), sync="on")
    marks: dict[str, float] = {}

    async def script(world: World, bridge: Bridge) -> None:
        world.connect_faults[MACS[1]] = 2  # imu 2's first two connects fail (retried by the connector)
        await streaming(bridge)
        t0 = world.clock.now()
        f1, _f2, f3, f4 = world.fakes

        async def at(t: float, what: str, action) -> None:
            await world.clock.sleep_until(t0 + t)
            marks[what] = world.clock.now()
            await action()

        await at(2.0, "battery", lambda: f4.set_battery(5))
        await at(3.0, "link_loss", f1.link_loss)
        reboot = asyncio.create_task(at(5.0, "reboot", lambda: f3.reboot(1.0)))
        # The stall once imu 1 streams again after the link loss (on a busy machine its reconnect may take
        # longer than the schedule: a stall while it is down would not be one).
        while not (bridge.stats[1].state == State.STATE_STREAMING and bridge.stats[1].reconnects >= 1):
            await asyncio.sleep(0.02)
        await at(6.5, "stall", lambda: asyncio.sleep(0, setattr(f1.faults, "drop_next", 90)))  # 1.5 s silent
        await at(8.5, "power_off", f4.power_off)
        await reboot
        # The stall's reconnect (a busy machine can push the whole schedule late): waited for, within the
        # session's 16 s of rows, not assumed by a fixed end.
        while world.clock.now() < t0 + 14.0 and not (
            bridge.stats[1].reconnects >= 2 and bridge.stats[1].state == State.STATE_STREAMING
        ):
            await asyncio.sleep(0.02)
        await world.clock.sleep_until(max(t0 + 11.0, world.clock.now() + 0.5))
        await world.clock.sleep(0)

    with collector(DRONE) as sub:

        async def main() -> tuple[World, Bridge]:
            world = await World.create(specs, speed=SPEED)
            return world, await fly(world, settings, sub.port, script)

        world, bridge = asyncio.run(main())
        sub.wait_quiet(0.3)
    data = sub.data
    f1, _f2, f3, _f4 = world.fakes
    streams = {k: check_stream(data.imu[k], world.fakes[k - 1].rows) for k in range(1, 5)}
    for k, st in bridge.stats.items():
        assert st.samples == len(data.imu[k])  # every published sample came through Zenoh

    # imu 1: drops counted as gaps exactly; the link loss and the 1.5-s stall both reconnected it, its
    # clock segment kept (no break); the other sensors went on meanwhile.
    s1 = streams[1]
    assert s1.counter_gaps == s1.row_gaps > f1.dropped > 0, (
        s1.counter_gaps,
        s1.row_gaps,
        f1.dropped,
        events(bridge, 1),
    )
    assert bridge.stats[1].reconnects >= 2 and not bridge.timebase.breaks.get(1)
    assert "link lost: reconnecting" in events(bridge, 1)
    assert "no notification for 1." in events(bridge, 1)

    # imu 2: refused the sync (skew too large) and went on unsynced on its own clock, across the 2^32 wrap.
    assert "sync failed: skew too large" in events(bridge, 2) and not world.fakes[1].synced
    assert "synced" in events(bridge, 1) and f1.synced and f3.events.count("sync_done:0") == 1
    s2 = streams[2]
    assert s2.counter_gaps == s2.row_gaps and not bridge.timebase.breaks.get(2)
    assert world.connect_faults[MACS[1]] == 0  # its two failed connects were retried

    # imu 3: rebooted (clock back to 0, sync lost): one clock break, re-based, counter continued.
    s3 = streams[3]
    assert bridge.timebase.breaks.get(3) == 1 and bridge.stats[3].reconnects >= 1
    # Across a reboot the gap comes from host arrival times (the lower envelope), so it carries the
    # arrival jitter: at x5 on a loaded 2-core box up to about 20 ms of wall clock, 6 samples at 60 Hz.
    assert abs(s3.counter_gaps - s3.row_gaps) <= 8
    assert not bridge.sessions[3].synced and "rebooted" in f3.events

    # imu 4: battery low then the power-off report: both in the status and the log; not back afterwards.
    assert "battery low: 5 %" in events(bridge, 4) and "power-off report" in events(bridge, 4)
    seen4 = [next(s for s in m.sensors if s.imu_id == 4) for m in data.status]
    assert any(s.state == State.STATE_POWERED_OFF for s in seen4)
    assert any(s.low_battery and s.battery_percent == 5 for s in seen4)
    assert streams[4].counter_gaps == 0  # padded payloads (63 bytes) decode as the 44 they carry

    # One time base: each sample's common time minus the time its row was sampled (simulated) agrees
    # across the sensors; the synced sensors (1, 4, and 3 before its reboot) to the microsecond.
    truth = {}
    for k, s in streams.items():
        fake = world.fakes[k - 1]
        sampled_us = np.array([world.sim_time_s(int(fake.rows.time_us[j])) * 1e6 for j in s.rows])
        truth[k] = s.common_us - sampled_us
    synced_offsets = np.concatenate([truth[1], truth[4], truth[3][: 60 * 4]])
    assert np.ptp(synced_offsets) <= 2  # int rounding of the simulated times
    late = [v[len(v) // 2 :] for v in truth.values()]
    spread_ms = (max(v.max() for v in late) - min(v.min() for v in late)) / 1e3
    assert spread_ms < 15.0, spread_ms  # unsynced ones: the difference of minimum latencies (simulated)

    final = data.status[-1]
    assert final.state == "stopped" and all(s.state == State.STATE_STOPPED for s in final.sensors)
    rates = [
        s.rate_hz
        for m in data.status[2:-1]
        for s in m.sensors
        if s.imu_id == 2 and s.state == State.STATE_STREAMING
    ]
    assert rates and abs(float(np.median(rates)) - 60.0) < 6.0  # the output rate, in simulated time


def test_no_mtu_exchange_fails_the_sensor_and_a_small_mtu_falls_back_to_rate_quantities() -> None:
    specs = [
        FakeSpec(MACS[0], synthetic_rows(8.0), faults=Faults(mtu_cap=23)),  # 20-byte notifications
        FakeSpec(MACS[1], synthetic_rows(8.0), faults=Faults(mtu_cap=40, pad_payload=True)),
        FakeSpec(MACS[2], synthetic_rows(8.0)),
    ]
    settings = BridgeSettings(drone_id=DRONE, sensors=sensors(3), sync="off")

    async def script(world: World, bridge: Bridge) -> None:
        for _ in range(1500):
            if bridge.stats[1].state == State.STATE_FAILED and bridge.stats[3].samples > 120:
                break
            await asyncio.sleep(0.02)

    with collector(DRONE) as sub:

        async def main() -> tuple[World, Bridge]:
            world = await World.create(specs, speed=4.0)
            return world, await fly(world, settings, sub.port, script)

        world, bridge = asyncio.run(main())
        sub.wait_quiet(0.3)
    data = sub.data
    # imu 1: Custom mode 5 cut to 20 bytes, rate quantities would not fit either: left out, FAILED, said so.
    assert bridge.stats[1].state == State.STATE_FAILED and "20-byte notifications" in bridge.stats[1].detail
    assert 1 not in data.imu and bridge.sessions[1].truncated >= settings.truncated_limit
    assert world.fakes[0].events[-2:] == ["stop", "disconnect:19"]  # its measurement stopped
    # imu 2: ATT MTU 40 carries rate quantities (28 bytes): acc and gyr, no orientation, and it says so.
    assert bridge.sessions[2].mode.name == "rate" and "streams rate" in "\n".join(
        t for i, t, _ in bridge.events if i == 2
    )
    s2 = check_stream(data.imu[2], world.fakes[1].rows)
    assert s2.counter_gaps == s2.row_gaps == 0
    assert not any(m.HasField("quat") or m.HasField("euler_deg") for m in data.imu[2])
    last = {s.imu_id: s for s in data.status[-2].sensors}
    assert (last[2].payload, last[2].mtu, last[3].payload) == ("rate", 40, "custom5")
    # imu 3, untouched: Custom mode 5 with the orientation.
    assert all(m.HasField("quat") and m.HasField("euler_deg") for m in data.imu[3])


def test_c2_bug5_a_link_lost_during_a_reconnect_is_retried_not_the_end_of_the_sensor() -> None:
    """Campaign 2, bug 5: a link lost during a reconnect (bleak cancels the pending start_notify: a
    CancelledError) ended that sensor's supervision without a log line: in 3 of 3 runs of eight link
    losses IMU 1 never came back. Now each is a failed attempt, said and retried, and IMU 1 streams again."""
    specs = [FakeSpec(MACS[0], synthetic_rows(60.0)), FakeSpec(MACS[1], synthetic_rows(60.0))]
    settings = BridgeSettings(drone_id=DRONE, sensors=sensors(2), sync="off")

    async def script(world: World, bridge: Bridge) -> None:
        await streaming(bridge)
        f1 = world.fakes[0]
        for _ in range(8):
            world.notify_faults[MACS[0]] = 2  # the next two reconnects lose their link in start_notify
            await f1.link_loss()
            await asyncio.sleep(0.1)
            await streaming(bridge, timeout_s=20)

    with collector(DRONE) as sub:

        async def main() -> tuple[World, Bridge]:
            world = await World.create(specs, speed=SPEED)
            return world, await fly(world, settings, sub.port, script)

        world, bridge = asyncio.run(main())
    assert bridge.stats[1].reconnects >= 8 and world.notify_faults[MACS[0]] == 0
    assert "connect failed: the link went down during the exchange" in events(bridge, 1)
    assert bridge.stats[1].state == State.STATE_STOPPED and bridge.stats[1].samples > 0
    s1 = check_stream(sub.data.imu[1], world.fakes[0].rows)
    assert s1.rows[-1] > s1.rows[0]


def test_c2_a_sensor_refusing_every_connect_holds_no_other_back_and_is_said() -> None:
    """Campaign 2: a sensor refusing every connect held the one-at-a-time connect lock through all its
    attempts (the others started at 15.3 s instead of 4.5 s; a healthy reconnect took 11 s instead of 2-3 s),
    and a sensor that never connected was no log line. Now the lock is taken per attempt and the sensors
    come up side by side; the refusing one is said (rate-limited) and retried in the background."""
    specs = [FakeSpec(MACS[k], synthetic_rows(60.0)) for k in range(3)]
    settings = BridgeSettings(drone_id=DRONE, sensors=sensors(3), sync="off")
    took: dict[str, float] = {}

    async def script(world: World, bridge: Bridge) -> None:
        t0 = world.clock.now()
        while not all(bridge.stats[k].state == State.STATE_STREAMING for k in (2, 3)):
            assert world.clock.now() - t0 < 30, bridge.stats
            await asyncio.sleep(0.02)
        took["start"] = world.clock.now() - t0
        await world.clock.sleep(1.0)
        t1 = world.clock.now()
        await world.fakes[1].link_loss()
        await asyncio.sleep(0.05)
        while bridge.stats[2].state != State.STATE_STREAMING:
            assert world.clock.now() - t1 < 30, bridge.stats
            await asyncio.sleep(0.02)
        took["reconnect"] = world.clock.now() - t1
        while not any(imu == 1 and "connect failed" in text for imu, text, _ in bridge.events):
            assert world.clock.now() - t0 < 60, bridge.stats
            await asyncio.sleep(0.05)

    with collector(DRONE) as sub:

        async def main() -> tuple[World, Bridge]:
            world = await World.create(specs, speed=SPEED)
            world.connect_faults[MACS[0]] = 10**6  # imu 1 refuses every connect
            return world, await fly(world, settings, sub.port, script)

        _, bridge = asyncio.run(main())
    assert took["start"] < 6.0 and took["reconnect"] < 4.0, took
    assert bridge.stats[1].state != State.STATE_STREAMING and 1 not in sub.data.imu
    said = [text for imu, text, warning in bridge.events if imu == 1 and warning]
    assert said and all("connect failed" in t for t in said) and len(said) < 20, said
