"""The IMUs' clocks on the tracker's common time base, distrusted.

Each IMU's samples carry its own counter (``sensor_time_us``, uint32 microseconds, wraps at 2^32); a sample's
time is its IMU's previous time plus the shortest signed step of the counter, so wraps need nothing special.
What a hostile network or a real sensor can do to that clock, and what happens:

- a step back or a repeat: the sample is dropped (``out_of_order``, ``duplicate``);
- a jump (further than ``clock_jump_s`` from the other IMUs' clocks, or alone from its own previous sample,
  either way): the sample is held until ``clock_confirm_samples`` more samples of that IMU continue from it.
  A sample that continues the old clock instead proves the jump a stray: the held ones are dropped
  (``clock_jump``). Confirmed, the jump is kept as it is when the other IMUs' clocks went the same way (every
  sensor silent for a while), and otherwise the IMU is re-based onto the others' clock (a reboot, a sensor
  whose clock was set elsewhere; ``clock_rebased``): its held samples and what follows continue there.

The others' clock is the majority's: the time that at least half of the IMUs that delivered lately (within
the last ``_FRESH_ROUNDS`` samples per IMU) have reached, so one IMU running ahead neither drags the others
along nor makes them look silent.
"""

from __future__ import annotations

from quadnet.runtime.core.timebase import HALF_WRAP_US, WRAP_US, nearest_branch_us
from quadnet.runtime.edge.diagnostics import Counters

# An IMU counts for the others' clock while it delivered within this many samples per known IMU.
_FRESH_ROUNDS = 16


def counter_step_us(raw_us: int, previous_raw_us: int) -> int:
    """The shortest signed step from one counter reading to the next (a wrap is a small step)."""
    return (raw_us - previous_raw_us + HALF_WRAP_US) % WRAP_US - HALF_WRAP_US


class ImuClock:
    """One IMU's clock: its last accepted counter reading and time, the samples held for a jump."""

    __slots__ = ("held", "held_raw", "held_t_us", "raw_us", "seen_at", "t_us")

    def __init__(self) -> None:
        self.raw_us: int | None = None  # None: no sample accepted yet
        self.t_us = 0
        self.seen_at = 0  # the tracker's accepted-sample count at this IMU's last one
        self.held: list[tuple] = []  # samples waiting for a jump's confirmation, in order
        self.held_raw = 0
        self.held_t_us = 0  # the held samples' newest time on the jumped clock

    def hold(self, raw_us: int, t_us: int, sample: tuple) -> None:
        self.held.append((raw_us, t_us, sample))
        self.held_raw = raw_us
        self.held_t_us = t_us

    def accept(self, raw_us: int, t_us: int, seen_at: int) -> None:
        self.raw_us = raw_us
        self.t_us = t_us
        self.seen_at = seen_at


def majority_us(clocks: dict[int, ImuClock], received: int, exclude: int | None, held: bool) -> int | None:
    """The time that at least half of the lately delivering IMUs (but ``exclude``) have reached; with
    ``held``, an IMU's held jump counts as where its clock is. None when no other IMU delivered lately."""
    fresh = _FRESH_ROUNDS * max(len(clocks), 1)
    times = []
    for imu_id, c in clocks.items():
        if imu_id == exclude or (c.raw_us is None and not c.held):
            continue
        if held and c.held:
            times.append(c.held_t_us)
        elif c.raw_us is not None and received - c.seen_at <= fresh:
            times.append(c.t_us)
    if not times:
        return None
    times.sort(reverse=True)
    return times[(len(times) - 1) // 2]


# An IMU's next sample within this of its last is simply used (normal steps are 8-17 ms); a longer step is a
# gap, checked against the other IMUs' clocks.
NEXT_STEP_US = 100_000
# What ``Clocks.place`` returns besides a time: the sample is held or dropped; or, with it, a held jump is
# confirmed (``take_confirmed`` gives the samples to use).
NOT_NOW = -(1 << 62)
CONFIRMED = NOT_NOW + 1
Placed = tuple[int, int, int, tuple]  # (counter reading, time on the common base in us, stamp, values)


class Clocks:
    """Every IMU's clock of one drone, and the decision for each new sample: used now (with its time),
    held for a jump's confirmation, or dropped (counted). The common case (the next sample of an IMU, a
    step of a few milliseconds) costs a few integer operations and allocates nothing."""

    def __init__(self, jump_s: float, confirm_samples: int, counters: Counters) -> None:
        self.jump_us = round(jump_s * 1e6)
        self.confirm = confirm_samples
        self.counters = counters
        self.clocks: dict[int, ImuClock] = {}
        self.received = 0  # samples used, of every IMU
        self.origin_us: int | None = None  # the first sample's time: the common base's zero
        self.leader_us = 0  # the latest time of any IMU
        self._confirmed: list[Placed] = []

    @property
    def held(self) -> int:
        return sum(len(c.held) for c in self.clocks.values())

    def majority_us(self, exclude: int | None = None, held: bool = False) -> int | None:
        return majority_us(self.clocks, self.received, exclude, held)

    def _use(self, clock: ImuClock, raw_us: int, t_us: int) -> int:
        self.received += 1
        clock.raw_us = raw_us
        clock.t_us = t_us
        clock.seen_at = self.received
        if t_us > self.leader_us:
            self.leader_us = t_us
        return t_us

    def clock(self, imu_id: int) -> ImuClock:
        """The IMU's clock, made on its first sample."""
        clock = self.clocks.get(imu_id)
        if clock is None:
            clock = self.clocks[imu_id] = ImuClock()
        return clock

    def place(self, imu_id: int, raw_us: int, stamp_ns: int, values: tuple) -> int:
        """This sample's time on the common base (it is used, and booked here); ``NOT_NOW`` (held or
        dropped); or ``CONFIRMED``: it confirmed a held jump, ``take_confirmed`` gives what to use.

        The IMU's next sample, a step of up to ``NEXT_STEP_US`` with no jump held, is simply used: the
        tracker does that one itself, written out on its hot path; every other case comes here."""
        clock = self.clock(imu_id)
        sample = (stamp_ns, values)
        if clock.held:
            step = counter_step_us(raw_us, clock.held_raw)
            if 0 < step <= self.jump_us:  # the jump goes on
                clock.hold(raw_us, clock.held_t_us + step, sample)
                return self._confirm(imu_id, clock) if len(clock.held) > self.confirm else NOT_NOW
            self.counters.clock_jump += len(clock.held)  # it was a stray
            clock.held.clear()
        if clock.raw_us is None:  # the IMU's first sample
            if self.origin_us is None:
                self.origin_us = raw_us
                return self._use(clock, raw_us, raw_us)
            ref = self.majority_us(imu_id)
            t_us = nearest_branch_us(raw_us, ref if ref is not None else self.leader_us)
            if ref is not None and abs(t_us - ref) > self.jump_us:
                clock.hold(raw_us, t_us, sample)
                return NOT_NOW
            return self._use(clock, raw_us, t_us)
        step = counter_step_us(raw_us, clock.raw_us)
        if 0 < step <= NEXT_STEP_US:
            return self._use(clock, raw_us, clock.t_us + step)
        if step <= 0:
            if step == 0:
                self.counters.duplicate += 1
            elif step >= -self.jump_us:
                self.counters.out_of_order += 1
            else:
                clock.hold(raw_us, clock.t_us + step, sample)
            return NOT_NOW
        t_us = clock.t_us + step
        if step > NEXT_STEP_US:  # a gap: is the IMU still on the others' clock?
            ref = self.majority_us(imu_id)
            if abs(t_us - ref) > self.jump_us if ref is not None else step > self.jump_us:
                clock.hold(raw_us, t_us, sample)
                return NOT_NOW
        return self._use(clock, raw_us, t_us)

    def _confirm(self, imu_id: int, clock: ImuClock) -> int:
        """A held jump confirmed: kept where the other IMUs went too, else re-based onto their clock."""
        held, clock.held = clock.held, []
        ref = self.majority_us(imu_id, held=True)
        shift = 0
        if ref is not None and abs(clock.held_t_us - ref) > self.jump_us:
            shift = ref - clock.held_t_us
            self.counters.clock_rebased += 1
        self._confirmed = []
        for raw, t_us, (stamp_ns, values) in held:
            t = t_us + shift
            if clock.raw_us is not None and t <= clock.t_us:
                self.counters.out_of_order += 1
                continue
            self._confirmed.append((raw, self._use(clock, raw, t), stamp_ns, values))
        return CONFIRMED

    def take_confirmed(self) -> list[Placed]:
        out, self._confirmed = self._confirmed, []
        return out
