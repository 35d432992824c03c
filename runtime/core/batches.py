"""``ImuBatch``: consecutive samples of one IMU in one message. Samples to a batch and back, and where a
publisher ends a batch (``BatchPolicy``: runtime replay and runtime bridge use it, and the tests).

A batch is a latency trade: its samples wait for its last one. So a batch ends

- at ``max_samples`` samples, or once its samples' ImuSample sizes add up to ``max_bytes`` less 128 (a
  batch is smaller than its samples were: every batch fits the runtime's default ``--max-payload-bytes``);
- ``max_age_s`` after its first sample on the publisher's own clock (a replay's schedule, a bridge's
  arrival clock; before its next sample would make it older): an IMU that goes quiet never holds its last
  samples back longer than that;
- right after the sample that reaches an epoch's second-to-last grid time, and after the one that reaches
  its last: the runtime builds an epoch's window ahead on the first of them and closes the epoch on the second
  (``quadnet.runtime.edge.tracker``), so neither waits for a batch to fill. The grid is the runtime's: epoch
  k's window starts k * window_s after the drone's first sample (the stream's first sample goes out alone, so
  that it is the runtime's first sample too), on the models' grid (``quadnet.runtime.core.windows``'
  ``DEFAULT_WINDOW``, the shipped models' 120 Hz, 120 samples).

Where a batch ends changes no estimate (the runtime's tracker gives the same epochs for any split of a
stream into batches, tests/test_batches.py); it changes only how long samples wait.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from quadnet.contract.messages_pb2 import ImuBatch, ImuSample
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.timebase import nearest_branch_us
from quadnet.runtime.core.windows import DEFAULT_WINDOW, WindowSpec


@dataclass(frozen=True)
class BatchSettings:
    max_samples: int = 8
    # The runtime drops a payload past 1024 bytes by default (``InputLimits.max_payload_bytes``).
    max_bytes: int = 960
    max_age_s: float = 0.05
    window: WindowSpec = field(default_factory=lambda: DEFAULT_WINDOW)

    def __post_init__(self) -> None:
        if not 1 <= self.max_samples <= 4096 or self.max_bytes < 128:
            raise QuadnetError("batch settings: max_samples within 1..4096 and max_bytes >= 128")
        if not (math.isfinite(self.max_age_s) and 0 < self.max_age_s <= 1):
            raise QuadnetError(f"batch max age must be within 0..1 s, got {self.max_age_s}")


DEFAULT_BATCH = BatchSettings()


class BatchPolicy:
    """Where one drone's batches end (the module's rules). The publisher tells it each sample as it takes
    it (``add``: True, the batch ends with this sample) and asks on its own clock which batches are due
    (``expired``); ``ended`` when it published a batch for another reason (say, before an untimed truth
    fix)."""

    def __init__(self, settings: BatchSettings = DEFAULT_BATCH) -> None:
        self.settings = settings
        spec = settings.window
        self._window_s = spec.window_s
        self._spec = spec
        self._max_age_ns = round(settings.max_age_s * 1e9)
        self._origin_us: int | None = None
        self._last_us = 0  # the latest unwrapped sample time (any IMU): the branch of the next reading
        self._grids: dict[int, tuple[float, float]] = {}  # epoch -> its last two grid times (s)
        # Per IMU: the pending batch's samples, bytes and first sample's publisher time; the next grid
        # mark (epoch, 0 or 1: its second-to-last or last grid time) that a sample of it ends a batch at.
        self._count: dict[int | str, int] = {}
        self._bytes: dict[int | str, int] = {}
        self._since_ns: dict[int | str, int] = {}
        self._mark: dict[int | str, tuple[int, int]] = {}

    def _marks(self, epoch: int) -> tuple[float, float]:
        got = self._grids.get(epoch)
        if got is None:
            if len(self._grids) > 64:
                self._grids.clear()
            grid = self._spec.grid_s(epoch * self._window_s)
            got = self._grids[epoch] = (float(grid[-2]), float(grid[-1]))
        return got

    def add(self, imu_id: int | str, sensor_time_us: int, now_ns: int, size_bytes: int = 0) -> bool:
        """A sample of ``imu_id`` taken into its pending batch (``size_bytes``: its ImuSample's size);
        True when the batch ends with it."""
        if self._origin_us is None:
            self._origin_us = self._last_us = sensor_time_us
            self._mark[imu_id] = (0, 0)
            self._advance(imu_id, 0.0)
            return True  # the stream's first sample alone: the runtime's origin is this sample
        t_us = nearest_branch_us(sensor_time_us, self._last_us)
        self._last_us = max(self._last_us, t_us)
        t_s = (t_us - self._origin_us) / 1e6
        n = self._count.get(imu_id, 0) + 1
        size = self._bytes.get(imu_id, 0) + size_bytes
        if n == 1:
            self._since_ns[imu_id] = now_ns
        self._count[imu_id], self._bytes[imu_id] = n, size
        end = self._advance(imu_id, t_s)
        s = self.settings
        if end or n >= s.max_samples or size >= s.max_bytes - 128:
            self.ended(imu_id)
            return True
        return False

    def _advance(self, imu_id: int | str, t_s: float) -> bool:
        """Past the IMU's next grid mark: the marks move on past ``t_s``; True when it reached one."""
        epoch, which = self._mark.get(imu_id, (max(0, int(t_s // self._window_s) - 1), 0))
        if t_s - epoch * self._window_s > 3 * self._window_s:  # a gap: straight to the epoch before
            epoch, which = max(0, int(t_s // self._window_s) - 1), 0
        reached = False
        while t_s >= self._marks(epoch)[which]:
            reached = True
            epoch, which = (epoch, 1) if which == 0 else (epoch + 1, 0)
        self._mark[imu_id] = (epoch, which)
        return reached

    def ended(self, imu_id: int | str) -> None:
        self._count[imu_id] = 0
        self._bytes[imu_id] = 0

    def pending(self, imu_id: int | str) -> int:
        return self._count.get(imu_id, 0)

    def expired(self, now_ns: int) -> list[int | str]:
        """The IMUs whose pending batch is ``max_age_s`` old at ``now_ns``, oldest first (publish them
        and call ``ended``)."""
        limit = now_ns - self._max_age_ns
        due = [(since, i) for i, since in self._since_ns.items() if self._count.get(i) and since <= limit]
        return [i for _, i in sorted(due)]

    def next_due_ns(self) -> int | None:
        """When the oldest pending batch is due (None: nothing pending)."""
        times = [since for i, since in self._since_ns.items() if self._count.get(i)]
        return min(times) + self._max_age_ns if times else None


def batch_of(samples: Sequence[ImuSample], drone_id: str | None = None) -> ImuBatch:
    """The batch of consecutive samples of one IMU (their drone and IMU id: the first one's). Euler, quat
    and mag are columns only where every sample has them (a batch's columns are all or nothing)."""
    if not samples:
        raise QuadnetError("an ImuBatch needs at least one sample")
    first = samples[0]
    batch = ImuBatch(drone_id=first.drone_id if drone_id is None else drone_id, imu_id=first.imu_id)
    batch.timestamp_ns.extend([s.timestamp_ns for s in samples])
    batch.sensor_time_us.extend([s.sensor_time_us for s in samples])
    if any(s.packet_counter for s in samples):
        batch.packet_counter.extend([s.packet_counter for s in samples])
    batch.acc.extend(_column(samples, "acc", "xyz"))
    batch.gyr.extend(_column(samples, "gyr", "xyz"))
    for name, parts in (("euler_deg", "xyz"), ("quat", "wxyz"), ("mag", "xyz")):
        if all(s.HasField(name) for s in samples):
            getattr(batch, name).extend(_column(samples, name, parts))
    return batch


def _column(samples: Iterable[ImuSample], name: str, parts: str) -> list[float]:
    out: list[float] = []
    for s in samples:
        v = getattr(s, name)
        out.extend(getattr(v, p) for p in parts)
    return out


def samples_of(batch: ImuBatch) -> list[ImuSample]:
    """The batch's samples as ImuSamples (a well-formed batch: every column of the right length)."""
    n = len(batch.sensor_time_us)
    counters = list(batch.packet_counter) or [0] * n
    acc, gyr = list(batch.acc), list(batch.gyr)
    euler, quat, mag = list(batch.euler_deg), list(batch.quat), list(batch.mag)
    out = []
    for i, (stamp, t_us) in enumerate(zip(batch.timestamp_ns, batch.sensor_time_us, strict=True)):
        s = ImuSample(
            drone_id=batch.drone_id,
            imu_id=batch.imu_id,
            timestamp_ns=stamp,
            sensor_time_us=t_us,
            packet_counter=counters[i],
        )
        s.acc.x, s.acc.y, s.acc.z = acc[3 * i : 3 * i + 3]
        s.gyr.x, s.gyr.y, s.gyr.z = gyr[3 * i : 3 * i + 3]
        if euler:
            s.euler_deg.x, s.euler_deg.y, s.euler_deg.z = euler[3 * i : 3 * i + 3]
        if quat:
            s.quat.w, s.quat.x, s.quat.y, s.quat.z = quat[4 * i : 4 * i + 4]
        if mag:
            s.mag.x, s.mag.y, s.mag.z = mag[3 * i : 3 * i + 3]
        out.append(s)
    return out


def well_formed(batch: ImuBatch) -> bool:
    """Every column holds one value (vector) per sample, the optional ones that or nothing; one sample at
    least."""
    n = len(batch.sensor_time_us)
    return (
        n > 0
        and len(batch.timestamp_ns) == n
        and len(batch.acc) == 3 * n
        and len(batch.gyr) == 3 * n
        and len(batch.packet_counter) in (0, n)
        and len(batch.euler_deg) in (0, 3 * n)
        and len(batch.quat) in (0, 4 * n)
        and len(batch.mag) in (0, 3 * n)
    )


def batched(
    stream: Iterable[tuple[str, ImuSample | object, int]],
    settings: BatchSettings = DEFAULT_BATCH,
    flush_before: Callable[[str, object], bool] | None = None,
) -> list[tuple[str, ImuBatch | object]]:
    """A publisher's batching of one drone's stream of (topic, message, publisher clock ns), in publish
    order: each topic's ImuSamples gathered into ImuBatches, every other message passed on as it is (after
    the batches due by then; after every pending one where ``flush_before`` says so: a truth fix the
    runtime places on arrival). Samples that cannot share a batch (another drone or IMU id, other optional
    fields than the pending ones) end the pending batch first."""
    policy = BatchPolicy(settings)
    pending: dict[str, list[ImuSample]] = {}
    out: list[tuple[str, ImuBatch | object]] = []

    def flush(topic: str) -> None:
        samples = pending.pop(topic, None)
        if samples:
            out.append((topic, batch_of(samples)))
        policy.ended(topic)

    items = list(stream)
    for j, (topic, msg, now_ns) in enumerate(items):
        for key in policy.expired(now_ns):
            flush(str(key))
        if not isinstance(msg, ImuSample):
            if flush_before is not None and flush_before(topic, msg):
                for key in sorted(pending, key=lambda k: policy._since_ns.get(k, 0)):
                    flush(key)
            out.append((topic, msg))
            continue
        held = pending.get(topic)
        if held and _shape(held[0]) != _shape(msg):
            flush(topic)
        pending.setdefault(topic, []).append(msg)
        if policy.add(topic, msg.sensor_time_us, now_ns, msg.ByteSize()):
            flush(topic)
        next_ns = items[j + 1][2] if j + 1 < len(items) else None
        if next_ns is not None and next_ns != now_ns:  # as a publisher's clock: due before the next tick
            for key in policy.expired(next_ns):
                flush(str(key))
    for key in sorted(pending, key=lambda k: policy._since_ns.get(k, 0)):
        flush(key)
    return out


def _shape(s: ImuSample) -> tuple:
    return (s.drone_id, s.imu_id, s.HasField("euler_deg"), s.HasField("quat"), s.HasField("mag"))
