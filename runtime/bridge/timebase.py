"""One common time base for the bridge's sensors: what ``ImuSample.sensor_time_us`` and ``packet_counter``
mean on a live stream.

The runtime's tracker treats every IMU's ``sensor_time_us`` as one clock (``quadnet.runtime.edge.tracker``). A
DOT stamps each sample with its SampleTimeFine (us since power-on, uint32, wraps every 71.6 min, back to 0 at
a reboot); after a successful sync all synced DOTs share the root's clock. So, per sample of a sensor (``raw``
SampleTimeFine, ``arrival`` the bridge's monotonic clock at the notification, both us):

1. Unwrap: ``d = (raw - last_raw) mod 2^32`` plus the multiple of 2^32 that brings ``d`` nearest the host
   time elapsed between the two notifications (so a wrap, or a long outage while the DOT kept measuring,
   stays continuous).
2. Clock break: a sensor clock that ran ahead of the host's (``d - host elapsed`` over 0.5 s + 200 ppm) or
   far behind it (over 5 s) restarted (a reboot): a new *segment*, re-based so that the output goes on.
   Behind by less is a late notification (a retransmission, a busy host): the same clock.
3. ``packet_counter`` += ``round(d / period)`` within a segment (rounded per step: SampleTimeFine steps by
   exactly 16667 us at 60 Hz), += ``round(host elapsed / period)`` across a break, mod 2^32; a step over 1
   is a gap of lost samples. ``d <= period / 2`` is the same sample again: dropped, counted.
4. Offset (common = unwrapped + offset), from the lower envelope of ``arrival - unwrapped`` (the minimum
   per 1-s bucket over the last 20 buckets: arrival = sensor time + offset + latency, and latency never
   goes below its floor). The synced sensors share one *group* whose offset is fixed once, at the end of
   its first second: their ``sensor_time_us`` is SampleTimeFine plus one constant, microsecond-aligned as
   the sync made them. Each other segment is its own group, whose offset follows its envelope (corrected
   by the synced group's drift against the host clock, so that it stays on the synced clock) by at most
   500 ppm of the elapsed sensor time, so the output stays monotonic and its spacing changes by at most
   8 us per 60 Hz sample. Error between unsynced sensors: the difference of their minimum BLE latencies
   (up to about one connection interval).
5. Warm-up: a new group's first second is held back, then released at once (in arrival order), so the
   offset starts at the envelope rather than at one sample's latency.

Pure: no clock, no I/O; the bridge gives the arrival times. Everything here runs once per notification.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from quadnet.runtime.core.errors import QuadnetError

WRAP = 1 << 32
SYNCED_GROUP = "synced"


@dataclass(frozen=True)
class TimeBaseSettings:
    warmup_s: float = 1.0
    bucket_s: float = 1.0
    buckets: int = 20
    max_slew_ppm: float = 500.0
    break_tolerance_s: float = 0.5  # the sensor's clock ahead of the host's by more: it restarted
    late_tolerance_s: float = 5.0  # behind by more (a late notification is behind by less): restarted
    break_tolerance_ppm: float = 200.0
    # A sensor that reports "synced" but whose envelope lies this far from the synced group's is not on
    # the group's clock (synced with other sensors, some other time): it gets a group of its own.
    synced_tolerance_s: float = 0.1

    def __post_init__(self) -> None:
        if not (self.warmup_s >= 0 and self.bucket_s > 0 and self.buckets >= 1 and self.max_slew_ppm > 0):
            raise QuadnetError("time base: warm-up >= 0, bucket > 0, buckets >= 1 and slew > 0 needed")


@dataclass(slots=True)
class Stamped:
    """One sample on the common time base, ready to publish."""

    imu_id: int
    sensor_time_us: int  # the common time base mod 2^32: ImuSample.sensor_time_us
    common_us: int  # the same, unwrapped
    packet_counter: int  # mod 2^32
    gap: int  # samples lost just before this one
    raw_us: int  # the sensor's own SampleTimeFine
    arrival_us: int
    item: object  # whatever the caller passed with the sample


class _Envelope:
    """Minimum of (arrival - unwrapped) per bucket of sensor time, over the latest ``buckets`` buckets."""

    __slots__ = ("bucket_us", "buckets", "mins")

    def __init__(self, bucket_us: int, buckets: int) -> None:
        self.bucket_us = bucket_us
        self.buckets = buckets
        self.mins: dict[int, int] = {}

    def add(self, u: int, d: int) -> None:
        self._put(u // self.bucket_us, d)

    def merge(self, other: _Envelope) -> None:
        for b, d in other.mins.items():
            self._put(b, d)

    def _put(self, b: int, d: int) -> None:
        old = self.mins.get(b)
        if old is None:
            self.mins[b] = d
            if len(self.mins) > self.buckets:
                del self.mins[min(self.mins)]
        elif d < old:
            self.mins[b] = d

    def value(self) -> int:
        return min(self.mins.values())


@dataclass
class _Group:
    name: str
    envelope: _Envelope
    fixed: bool  # the synced group: its offset is set once
    offset: int | None = None
    at_fix_envelope: int = 0  # the synced group's envelope when its offset was fixed
    last_u: int | None = None  # the group's latest unwrapped time (2^32 branch reference, slew base)


@dataclass
class _Sensor:
    period_us: float
    segments: int = 0
    last_raw: int | None = None
    last_arrival: int = 0
    u: int = 0
    counter: int = -1
    group: _Group | None = None  # None: the next sample starts a segment
    own: _Envelope | None = None  # the current segment's own envelope
    first_arrival: int = 0
    held: list[tuple] | None = None  # the segment's samples during its warm-up, else None
    claims_sync: bool = False
    last_common: int | None = None


class TimeBase:
    """``add`` one notification's sample; ``emit`` gets each ``Stamped`` once it is on the common time base
    (at once, or at the end of its segment's warm-up)."""

    def __init__(self, emit: Callable[[Stamped], None], settings: TimeBaseSettings | None = None) -> None:
        self.settings = settings or TimeBaseSettings()
        s = self.settings
        self.emit = emit
        self._bucket_us = int(s.bucket_s * 1e6)
        self._warmup_us = int(s.warmup_s * 1e6)
        self._slew = s.max_slew_ppm * 1e-6
        self._sensors: dict[int, _Sensor] = {}
        self._groups: dict[str, _Group] = {}
        # Per sensor: clock breaks (reboots), repeated samples dropped, samples dropped because they would
        # have gone back in time after a break, and claimed syncs found not to be the synced group's clock.
        self.breaks: dict[int, int] = {}
        self.duplicates: dict[int, int] = {}
        self.backwards: dict[int, int] = {}
        self.regrouped: dict[int, int] = {}

    def set_rate(self, imu_id: int, rate_hz: float) -> None:
        """The sensor's output rate as read back from it (the packet counter's period)."""
        if not rate_hz > 0:
            raise QuadnetError(f"imu {imu_id}: output rate must be positive, got {rate_hz}")
        sensor = self._sensors.get(imu_id)
        if sensor is None:
            self._sensors[imu_id] = _Sensor(1e6 / rate_hz)
        else:
            sensor.period_us = 1e6 / rate_hz

    def reset(self, imu_id: int) -> None:
        """The sensor's next sample starts a new segment (e.g. its sync state changed at a reconnect)."""
        sensor = self._sensors.get(imu_id)
        if sensor is not None:
            self._end_warmup(imu_id, sensor)
            sensor.group = None

    def group_of(self, imu_id: int) -> str | None:
        sensor = self._sensors.get(imu_id)
        return sensor.group.name if sensor is not None and sensor.group is not None else None

    def add(self, imu_id: int, raw_us: int, arrival_us: int, synced: bool, item: object = None) -> None:
        s = self._sensors.get(imu_id)
        if s is None:
            raise QuadnetError(f"imu {imu_id}: set_rate before its first sample")
        if s.last_raw is None:  # the sensor's very first sample
            steps, new_segment = 0, True
        else:
            host = arrival_us - s.last_arrival
            d = (raw_us - s.last_raw) % WRAP
            d += max(0, round((host - d) / WRAP)) * WRAP
            cfg = self.settings
            drift = cfg.break_tolerance_ppm * 1e-6 * abs(host)
            ahead = d - host
            broken = (
                ahead > cfg.break_tolerance_s * 1e6 + drift or -ahead > cfg.late_tolerance_s * 1e6 + drift
            )
            new_segment = s.group is None or broken
            if not new_segment:
                if d <= s.period_us / 2:
                    self.duplicates[imu_id] = self.duplicates.get(imu_id, 0) + 1
                    return
                steps = max(1, round(d / s.period_us))
                s.u += d
            else:
                if broken:
                    self.breaks[imu_id] = self.breaks.get(imu_id, 0) + 1
                steps = max(1, round(host / s.period_us))
        s.last_raw, s.last_arrival = raw_us, arrival_us
        s.counter = (s.counter + steps) % WRAP if s.counter >= 0 else 0
        if new_segment:
            self._start_segment(imu_id, s, raw_us, arrival_us, synced)
        group = s.group
        assert group is not None and s.own is not None
        s.own.add(s.u, arrival_us - s.u)
        sample = (raw_us, s.u, arrival_us, max(0, steps - 1), s.counter, item)
        if s.held is not None:
            s.held.append(sample)
            if arrival_us - s.first_arrival >= self._warmup_us:
                self._end_warmup(imu_id, s)
            return
        self._follow(group, s.u, arrival_us)
        self._emit(imu_id, s, *sample)

    # --------------------------------------------------------------------------------------- internals

    def _start_segment(self, imu_id: int, s: _Sensor, raw_us: int, arrival_us: int, synced: bool) -> None:
        self._end_warmup(imu_id, s)  # a segment cut short before its warm-up ended (rare): what it has
        old = s.group
        if old is not None and not old.fixed and self._groups.get(old.name) is old:
            # A segment's own group ends with it (a garbage clock breaking at every sample made one group
            # per sample: 215,971 in an hour at 60 Hz, +136 MB); the synced group is everyone's and stays.
            del self._groups[old.name]
        s.segments += 1
        s.claims_sync = synced
        group = self._groups.get(SYNCED_GROUP) if synced else None
        if group is not None and group.last_u is not None:
            # One unwrapped clock for the synced group: a member starts on the group's branch of 2^32.
            s.u = group.last_u + ((raw_us - group.last_u + (WRAP >> 1)) % WRAP - (WRAP >> 1))
        else:
            s.u = raw_us
        if group is None:
            group = self._new_group(SYNCED_GROUP if synced else f"imu{imu_id}/segment{s.segments}", synced)
        s.group = group
        s.own = _Envelope(self._bucket_us, self.settings.buckets)
        s.first_arrival = arrival_us
        s.held = []

    def _new_group(self, name: str, fixed: bool) -> _Group:
        group = _Group(name, _Envelope(self._bucket_us, self.settings.buckets), fixed)
        self._groups[name] = group
        return group

    def _end_warmup(self, imu_id: int, s: _Sensor) -> None:
        """The segment has its own envelope: join its group (found it, or check a claimed sync against
        it), then release what it held."""
        group, own = s.group, s.own
        if s.held is None or group is None or own is None or not own.mins:
            s.held = None
            return
        if group.fixed and group.offset is not None:
            if abs(own.value() - group.envelope.value()) > self.settings.synced_tolerance_s * 1e6:
                self.regrouped[imu_id] = self.regrouped.get(imu_id, 0) + 1
                group = s.group = self._new_group(f"imu{imu_id}/segment{s.segments}", False)
        group.envelope.merge(own)
        if group.offset is None:
            group.offset = self._target(group)
            group.at_fix_envelope = group.envelope.value()
        self._release(imu_id, s)

    def _release(self, imu_id: int, s: _Sensor) -> None:
        held, s.held = s.held, None
        if not held or s.group is None or s.group.offset is None:
            return
        for sample in held:
            self._follow(s.group, sample[1], sample[2])
            self._emit(imu_id, s, *sample)

    def _follow(self, group: _Group, u: int, arrival_us: int) -> None:
        """An accepted sample: into its group's envelope, and the group's offset slews toward it."""
        group.envelope.add(u, arrival_us - u)
        if group.last_u is None or u > group.last_u:
            if not group.fixed and group.offset is not None and group.last_u is not None:
                limit = int(self._slew * (u - group.last_u))
                group.offset += max(-limit, min(limit, self._target(group) - group.offset))
            group.last_u = u

    def _target(self, group: _Group) -> int:
        target = group.envelope.value()
        synced = self._groups.get(SYNCED_GROUP)
        if synced is not None and synced is not group and synced.offset is not None:
            # Stay on the synced clock: follow its drift against the host clock since it was fixed.
            target -= synced.envelope.value() - synced.at_fix_envelope
        return target

    def _emit(
        self,
        imu_id: int,
        s: _Sensor,
        raw_us: int,
        u: int,
        arrival_us: int,
        gap: int,
        counter: int,
        item: object,
    ) -> None:
        assert s.group is not None and s.group.offset is not None
        common = u + s.group.offset
        if s.last_common is not None and common <= s.last_common:
            # Only possible just after a clock break, within the latency error: never publish back in time.
            self.backwards[imu_id] = self.backwards.get(imu_id, 0) + 1
            return
        s.last_common = common
        self.emit(Stamped(imu_id, common % WRAP, common, counter, gap, raw_us, arrival_us, item))
