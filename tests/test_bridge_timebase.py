"""The bridge's common time base (quadnet.runtime.bridge.timebase): unwrap at 2^32, reboot re-base, packet
counter and gaps, one clock for synced and unsynced sensors, on simulated BLE arrivals (latency 7.5 ms + exp(5
ms), 5 % bursts to 30 ms, clock drift) with known sample times."""

from __future__ import annotations

import itertools
import random
from dataclasses import dataclass, field

import pytest

from quadnet.runtime.bridge.timebase import WRAP, Stamped, TimeBase

RATE = 60
PERIOD_US = 1e6 / RATE


@dataclass
class Sensor:
    start_us: int  # SampleTimeFine at t = 0
    ppm: float = 0.0
    synced: bool = False
    reboot_at_s: float | None = None
    down_s: float = 1.0
    lost: set[float] = field(default_factory=set)

    def raw(self, t: float) -> int | None:
        if self.reboot_at_s is not None and t >= self.reboot_at_s:
            if t < self.reboot_at_s + self.down_s:
                return None
            return int((t - self.reboot_at_s - self.down_s) * 1e6 * (1 + self.ppm * 1e-6)) % WRAP
        return int(self.start_us + t * 1e6 * (1 + self.ppm * 1e-6)) % WRAP


def simulate(
    sensors: dict[int, Sensor], seconds: float, seed: int = 3, loss: float = 0.02, outage: tuple | None = None
) -> tuple[TimeBase, dict[int, list[Stamped]], dict[int, int]]:
    """Every sensor samples at 60 Hz from t = 0.2 k s; returns the time base, what it emitted (with each
    sample's true time as item) and how many samples each sensor lost."""
    rng = random.Random(seed)
    out: dict[int, list[Stamped]] = {k: [] for k in sensors}
    tb = TimeBase(lambda s: out[s.imu_id].append(s))
    events = []
    for k in sensors:
        tb.set_rate(k, RATE)
        n = 0
        while (t := 0.2 * k + n / RATE) < seconds:
            events.append((t, k))
            n += 1
    events.sort()
    lost = dict.fromkeys(sensors, 0)
    for t, k in events:
        s = sensors[k]
        raw = s.raw(t)
        cut = outage is not None and outage[0] == k and outage[1] <= t < outage[2]
        if raw is None or cut or rng.random() < loss:
            lost[k] += 1
            continue
        latency = 7500 + rng.expovariate(1 / 5000) + (30000 * rng.random() if rng.random() < 0.05 else 0)
        tb.add(k, raw, int(t * 1e6 + latency), s.synced, t)
    return tb, out, lost


def errors_ms(samples: list[Stamped], after_s: float = 3.0) -> list[float]:
    return [(s.common_us - s.item * 1e6) / 1e3 for s in samples if s.item > after_s]  # type: ignore[operator]


def check_continuity(samples: list[Stamped]) -> None:
    common = [s.common_us for s in samples]
    assert all(b > a for a, b in itertools.pairwise(common)), "common time not increasing"
    counters = [s.packet_counter for s in samples]
    assert all(b > a for a, b in itertools.pairwise(counters)), "packet counter not increasing"
    for a, b in itertools.pairwise(samples):
        assert b.packet_counter - a.packet_counter == b.gap + 1
        assert b.sensor_time_us == b.common_us % WRAP


def test_unsynced_sensors_share_one_clock_through_wrap_reboot_outage_and_loss() -> None:
    sensors = {
        1: Sensor(467_000_000, ppm=30),
        2: Sensor(WRAP - 3_000_000, ppm=-40),  # wraps 3 s in
        3: Sensor(12_345_678, ppm=10, reboot_at_s=60.0),  # clock back to 0 at 61 s
        4: Sensor(2_000_000_000, ppm=-5),
    }
    tb, out, lost = simulate(sensors, 120.0, outage=(4, 40.0, 50.0))  # imu 4 silent for 10 s
    assert tb.breaks == {3: 1} and not tb.duplicates and not tb.backwards
    spans = {}
    for k, samples in out.items():
        check_continuity(samples)
        gaps = sum(s.gap for s in samples)
        # Every lost sample is a gap; across imu 3's reboot the count is from host time (within 1).
        assert abs(gaps - lost[k]) <= (1 if k == 3 else 0), (k, gaps, lost[k])
        e = errors_ms(samples)
        spans[k] = (min(e), max(e))
    raw2 = [s.raw_us for s in out[2]]
    assert any(b < a for a, b in itertools.pairwise(raw2))  # imu 2's SampleTimeFine did wrap
    low, high = min(a for a, _ in spans.values()), max(b for _, b in spans.values())
    # All four on one clock: each sample's common time is its true time plus about the minimum latency.
    assert high - low < 3.0, spans
    assert 6.0 < low and high < 10.0


def test_synced_sensors_keep_the_sync_exactly_and_an_unsynced_one_follows_their_clock() -> None:
    """Synced: SampleTimeFine + one constant (no warp, microsecond alignment kept) even though their clock
    runs 40 ppm fast against the host's; an unsynced sensor (its own clock, -20 ppm) lands on the synced
    clock, not the host's."""
    sensors = {k: Sensor(467_000_000, ppm=40, synced=True) for k in (1, 2, 3)}
    sensors[4] = Sensor(900_000_000, ppm=-20)
    tb, out, _ = simulate(sensors, 120.0)
    offsets = {k: {(s.common_us - s.raw_us) % WRAP for s in out[k]} for k in (1, 2, 3)}
    assert all(len(v) == 1 for v in offsets.values()) and len(set.union(*offsets.values())) == 1
    assert {tb.group_of(k) for k in (1, 2, 3)} == {"synced"} and tb.group_of(4) != "synced"
    for k in out:
        check_continuity(out[k])
    # The synced clock gains 40 ppm (4.8 ms over 120 s) on the true time; imu 4 follows it, within the
    # latency error, instead of the host's clock.
    offset = out[1][0].common_us - out[1][0].raw_us  # common = SampleTimeFine + this, for the synced
    late = [s for s in out[4] if s.item > 100]  # type: ignore[operator]
    assert late
    for s in late[::30]:
        synced_reading = 467_000_000 + s.item * 1e6 * (1 + 40e-6)  # type: ignore[operator]
        host_reading = 467_000_000 + s.item * 1e6  # type: ignore[operator]
        assert abs(s.common_us - (synced_reading + offset)) < 1_500, s
        assert abs(s.common_us - (host_reading + offset)) > 2_500, s


def test_a_sensor_claiming_sync_on_another_clock_gets_its_own_group() -> None:
    sensors = {1: Sensor(467_000_000, synced=True), 2: Sensor(467_000_000, synced=True)}
    sensors[3] = Sensor(3_000_000_000, synced=True)  # "synced", but with other sensors, some other day
    tb, out, _ = simulate(sensors, 30.0, loss=0.0)
    assert tb.regrouped == {3: 1} and tb.group_of(3) != "synced"
    spans = [errors_ms(out[k]) for k in out]
    assert max(max(e) for e in spans) - min(min(e) for e in spans) < 3.0
    for k in out:
        check_continuity(out[k])


def test_duplicates_are_dropped_and_a_reconnect_keeps_the_segment() -> None:
    out: list[Stamped] = []
    tb = TimeBase(out.append)
    tb.set_rate(1, RATE)
    for n in range(200):
        raw = 1_000_000 + round(n * PERIOD_US)
        arrival = 5_000_000 + round(n * PERIOD_US) + 8000
        tb.add(1, raw, arrival, False, n)
        if n == 100:
            tb.add(1, raw, arrival + 300, False, n)  # the same notification again
    # 5 s without a link while the DOT kept measuring, then a reconnect: same clock, same segment.
    for n in range(500, 600):
        tb.add(1, 1_000_000 + round(n * PERIOD_US), 5_000_000 + round(n * PERIOD_US) + 8000, False, n)
    assert tb.duplicates == {1: 1} and not tb.breaks
    assert [s.item for s in out] == [*range(200), *range(500, 600)]
    check_continuity(out)
    assert out[200].gap == 300 and out[200].packet_counter == 500  # samples 200..499 lost


def test_a_late_notification_is_no_clock_break() -> None:
    """Notification 150 is 2 s late (retransmissions, a busy host) and the next ones come in a burst behind
    it: the same clock, no gap."""
    out: list[Stamped] = []
    tb = TimeBase(out.append)
    tb.set_rate(1, RATE)
    held_until = 5_000_000 + round(150 * PERIOD_US) + 2_000_000
    for n in range(300):
        arrival = 5_000_000 + round(n * PERIOD_US) + 8000
        if n >= 150:
            arrival = max(arrival, held_until)
        tb.add(1, 1_000_000 + round(n * PERIOD_US), arrival, False, n)
    assert not tb.breaks and [s.item for s in out] == list(range(300))
    check_continuity(out)
    assert sum(s.gap for s in out) == 0


def test_reset_starts_a_new_segment_without_a_break() -> None:
    out: list[Stamped] = []
    tb = TimeBase(out.append)
    tb.set_rate(1, RATE)
    for n in range(120):
        tb.add(1, round(n * PERIOD_US), 10_000_000 + round(n * PERIOD_US) + 9000, True, n)
    assert tb.group_of(1) == "synced"
    tb.reset(1)  # e.g. the sensor came back unsynced
    for n in range(120, 240):
        tb.add(1, round(n * PERIOD_US), 10_000_000 + round(n * PERIOD_US) + 9000, False, n)
    assert tb.group_of(1) == "imu1/segment2" and not tb.breaks
    assert [s.item for s in out] == list(range(240))
    check_continuity(out)


def test_a_rate_is_needed_first() -> None:
    tb = TimeBase(lambda s: None)
    with pytest.raises(Exception, match="set_rate"):
        tb.add(1, 0, 0, False)


def test_c2_bug6_a_garbage_sensor_clock_keeps_the_time_base_bounded() -> None:
    """Campaign 2, bug 6: a sensor whose SampleTimeFine is garbage (a clock break at every sample) made a
    new group per sample and kept them all (one hour at 60 Hz: 215,971 groups, +136 MB). Now a segment's
    group goes with it: the time base holds one per sensor (and the synced one), and the output stays
    monotonic, every break counted."""
    rng = random.Random(7)
    out: list[Stamped] = []
    tb = TimeBase(out.append)
    tb.set_rate(1, RATE)
    tb.set_rate(2, RATE)
    n = 20_000
    for j in range(n):
        arrival = int(j * PERIOD_US)
        tb.add(1, rng.randrange(WRAP), arrival, synced=False)
        tb.add(2, int(5_000_000 + j * PERIOD_US) % WRAP, arrival + 300, synced=True)
    assert len(tb._groups) <= 2, len(tb._groups)
    assert tb.breaks[1] > n // 2
    common = [s.common_us for s in out if s.imu_id == 1]
    assert all(b > a for a, b in itertools.pairwise(common))
