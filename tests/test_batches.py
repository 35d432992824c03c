"""ImuBatch, the batched input: a batch is its samples (to and from ImuSamples), the publishers' batching
rule, the boundary checks of every sample of a batch counted as one by one, and the tracker's bulk path
giving exactly the epochs of add_imu one sample at a time, for any split of a stream into batches, on real
flights and under faults (a hypothesis fuzz); then both input kinds end to end through the runner."""

from __future__ import annotations

import itertools
import math
from functools import cache

import numpy as np
import pytest
from _runtime_support import FLIGHTS, HORIZONTAL_04, need_flight, need_models
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quadnet.contract.messages_pb2 import ImuBatch, ImuSample, Quaternion, Vector3
from quadnet.runtime.core.batches import (
    DEFAULT_BATCH,
    BatchPolicy,
    BatchSettings,
    batch_of,
    batched,
    samples_of,
)
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.scoring import evaluate, format_summary
from quadnet.runtime.core.topics import imu_id_from_topic
from quadnet.runtime.core.windows import DEFAULT_WINDOW
from quadnet.runtime.edge.codec import Decoder
from quadnet.runtime.edge.diagnostics import DROP_REASONS, Counters
from quadnet.runtime.edge.inference import ModelSet, load_models
from quadnet.runtime.edge.navigation.navigator import track_of
from quadnet.runtime.edge.runner import log_inputs, run_log_detailed, settings_for_log
from quadnet.runtime.edge.settings import DEFAULTS
from quadnet.runtime.edge.tracker import ClosedEpoch, EpochHead, LookAhead, Tracker
from quadnet.runtime.flightlog import (
    FLIGHT_METADATA,
    FlightLogWriter,
    encode_metadata,
    iter_messages,
    read_flight,
    read_flight_meta,
    topic_summary,
)

DRONE = "drone1"


@cache
def models() -> ModelSet:
    return load_models(need_models(), "horizontal")


def sample(imu: int, t_us: int, **fields: object) -> ImuSample:
    msg = ImuSample(drone_id=DRONE, imu_id=imu, timestamp_ns=t_us * 1000, sensor_time_us=t_us % (1 << 32))
    msg.acc.z, msg.gyr.x = 9.8, 1.0
    for name, value in fields.items():
        getattr(msg, name).CopyFrom(value)
    return msg


def test_a_batch_is_its_samples() -> None:
    """Samples -> batch -> samples is the identity (the optional columns all or nothing), and a batch's
    columns concatenated from several packed segments parse as one (what runtime replay sends)."""
    full = [
        sample(2, 1000 + 8333 * i, euler_deg=Vector3(x=i, y=-i, z=0.5 * i), quat=Quaternion(w=1.0))
        for i in range(5)
    ]
    for s in full:
        s.packet_counter = 7
        s.mag.x = 0.25
    assert samples_of(batch_of(full)) == full
    bare = [sample(1, 10 + i) for i in range(3)]
    batch = batch_of(bare)
    assert not batch.euler_deg and not batch.quat and not batch.packet_counter
    assert samples_of(batch) == bare
    parts = [ImuBatch(acc=[s.acc.x, s.acc.y, s.acc.z], gyr=[1, 2, 3]).SerializeToString() for s in bare]
    tail = ImuBatch(drone_id=DRONE, imu_id=1, timestamp_ns=[1, 2, 3], sensor_time_us=[4, 5, 6])
    joined = ImuBatch.FromString(b"".join(parts) + tail.SerializeToString())
    assert list(joined.gyr) == [1, 2, 3] * 3 and list(joined.sensor_time_us) == [4, 5, 6]
    with pytest.raises(QuadnetError):
        batch_of([])


def test_the_batching_rule() -> None:
    """The stream's first sample alone; then batches of under 50 ms (7 samples at 120 Hz), each ended right
    after the sample that reaches an epoch's second-to-last grid time and after the one that reaches its last
    (the runtime's grid from that first sample)."""
    policy = BatchPolicy()
    period, n = 8333, 400
    ends = []  # the last sample of each batch
    for i in range(n):
        if policy.add(1, 5_000_000 + i * period, i * period * 1000, 100):
            ends.append(i)
        for _ in policy.expired((i + 1) * period * 1000):  # a publisher's clock: due before the next one
            ends.append(i)
            policy.ended(1)
    grid = DEFAULT_WINDOW.grid_s(0.0)
    assert ends[0] == 0
    t_s = [(i * period) / 1e6 for i in range(n)]
    for k in range(3):
        for mark in (grid[-2] + k, grid[-1] + k):
            first = next(i for i, t in enumerate(t_s) if t >= mark)
            assert first in ends  # the sample that reaches the mark ends its batch
    sizes = np.diff(ends)  # 7 samples span 50 ms at 120 Hz: the first waits under 50 ms
    assert sizes.max() == 7 and np.median(sizes) == 7 and (sizes.max() - 1) * period < 50_000
    assert batched(
        [("imu/1", sample(1, j * 1000), j * 1000) for j in range(20)], BatchSettings(max_samples=3)
    )
    assert BatchPolicy(BatchSettings(max_age_s=0.01)).expired(0) == []
    with pytest.raises(QuadnetError):
        BatchSettings(max_age_s=0.0)


def test_every_batch_of_a_shipped_flight_fits_the_payload_limit() -> None:
    log = need_flight()
    inputs = log_inputs(log, read_flight_meta(log), DRONE, DEFAULT_BATCH)
    sizes = [b.ByteSize() for _, b in inputs if isinstance(b, ImuBatch)]
    assert max(sizes) <= DEFAULTS.tracker.limits.max_payload_bytes
    samples = sum(len(b.sensor_time_us) for _, b in inputs if isinstance(b, ImuBatch))
    assert samples == 19202 and 6 < samples / len(sizes) < 7


# ------------------------------------------------------------------------------ the boundary, per sample


def anything() -> st.SearchStrategy[float]:
    return st.one_of(
        st.floats(allow_nan=True, allow_infinity=True, width=64),
        st.floats(-200, 200),
        st.sampled_from([0.0, 1e30, -1e30, math.nan, math.inf, 2200.0, 2200.0001, 172.6, 360.0]),
    )


@st.composite
def sample_runs(draw) -> list[ImuSample]:
    """Consecutive samples of one IMU with any values: plausible, extreme, non-finite; any clock steps
    (repeats, steps back, jumps), any time stamp; all of them with the same optional fields."""
    n = draw(st.integers(1, 12))
    orientation = draw(st.sampled_from(["euler", "quat", "none"]))
    t = draw(st.integers(0, (1 << 32) - 1))
    out = []
    for _ in range(n):
        t = (t + draw(st.sampled_from([8333, 8333, 8333, 0, -8333, 3_000_000, 150_000]))) % (1 << 32)
        msg = ImuSample(
            drone_id=DRONE,
            imu_id=1,
            timestamp_ns=draw(st.one_of(st.integers(0, 1 << 62), st.integers(0, (1 << 64) - 1))),
            sensor_time_us=t,
            acc=Vector3(x=draw(anything()), y=draw(anything()), z=draw(anything())),
            gyr=Vector3(x=draw(anything()), y=draw(anything()), z=draw(anything())),
        )
        if orientation == "euler":
            msg.euler_deg.CopyFrom(Vector3(x=draw(anything()), y=draw(anything()), z=draw(anything())))
        elif orientation == "quat":
            q = Quaternion(w=draw(anything()), x=draw(anything()), y=draw(anything()), z=draw(anything()))
            msg.quat.CopyFrom(q)
        out.append(msg)
    return out


def fitting(run: list[ImuSample]) -> list[list[ImuSample]]:
    """A run in batches that each fit the payload limit (as a publisher cuts them: an oversize batch is a
    packet dropped whole, not parsed, which test_a_batch_that_is_not_one_is_dropped_whole_once covers)."""
    limit, parts, part = DEFAULTS.tracker.limits.max_payload_bytes, [], []
    for s in run:
        if part and batch_of([*part, s]).ByteSize() > limit:
            parts.append(part)
            part = []
        part.append(s)
    return [*parts, part]


def tracker_state(tracker: Tracker) -> tuple:
    imu = tracker._imus.get(1)
    clock = tracker._clocks
    return (
        clock.received,
        clock.origin_us,
        clock.leader_us,
        None if imu is None else (imu.clock.raw_us, imu.clock.t_us, len(imu.clock.held), imu.last_t_s),
        None if imu is None else (imu.staged_t, imu.staged_stamp, [list(v) for v in imu.staged_values]),
    )


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(runs=st.lists(sample_runs(), min_size=1, max_size=4))
def test_a_batch_is_checked_and_counted_sample_by_sample(runs: list[list[ImuSample]]) -> None:
    """Every sample of a batch is checked as an ImuSample: the same drops, by the same reasons, and the
    same samples into the tracker (its clock, holds and staging) as the same samples one message each."""
    one, many = Counters(), Counters()
    trackers = []
    for counters, batches in ((one, False), (many, True)):
        tracker = Tracker(DEFAULTS.tracker, DEFAULT_WINDOW, [], lambda *a: None, counters, True)
        decoder = Decoder(tracker)
        for run in runs:
            if batches:
                for part in fitting(run):
                    decoder.imu_batch_payload(1, batch_of(part).SerializeToString())
            else:
                for s in run:
                    decoder.imu_payload(1, s.SerializeToString())
        trackers.append(tracker)
    assert one == many
    assert tracker_state(trackers[0]) == tracker_state(trackers[1])
    total = many.imu_samples + sum(getattr(many, r) for r in DROP_REASONS) + trackers[1].held_samples
    assert total == sum(len(r) for r in runs)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (lambda b: setattr(b, "drone_id", "another"), "malformed"),
        (lambda b: setattr(b, "imu_id", 3), "malformed"),
        (lambda b: b.acc.append(1.0), "malformed"),  # a column one value long
        (lambda b: b.timestamp_ns.pop(), "malformed"),
        (lambda b: b.euler_deg.extend([1.0, 2.0, 3.0]), "malformed"),  # euler for one sample of five
        (lambda b: b.ClearField("sensor_time_us") or b.ClearField("timestamp_ns"), "malformed"),  # empty
    ],
)
def test_a_batch_that_is_not_one_is_dropped_whole_once(change, reason: str) -> None:
    batch = batch_of([sample(1, 1000 + 8333 * i) for i in range(5)])
    change(batch)
    tracker = Tracker(DEFAULTS.tracker, DEFAULT_WINDOW, [], lambda *a: None)
    decoder = Decoder(tracker)
    decoder.imu_batch_payload(1, batch.SerializeToString())
    decoder.imu_batch_payload(1, b"\xff\xff not protobuf")
    decoder.imu_batch_payload(1, b"\x00" * 2000)
    decoder.imu_batch_payload(None, batch.SerializeToString())  # not an imu/K key
    c = tracker.counters
    assert (getattr(c, reason), c.oversize, c.imu_samples) == (3 if reason == "malformed" else 1, 1, 0)


# ----------------------------------------------------------------------- the tracker, any split of a stream


def stream_of(log, limit_s: float | None = None) -> list[tuple[str, ImuSample]]:
    out = []
    for topic, item in log_inputs(log, read_flight_meta(log), DRONE):
        if isinstance(item, ImuSample) and (limit_s is None or item.timestamp_ns < limit_s * 1e9):
            out.append((topic, item))
    return out


def epochs_of(out: list) -> list[tuple]:
    """What the tracker put out, field by field (windows to the bit)."""
    rows = []
    for item in out:
        if isinstance(item, EpochHead):
            rows.append(("head", item.epoch, item.ids, item.x_head.tobytes()))
        elif isinstance(item, ClosedEpoch):
            rows.append(
                (
                    "closed",
                    item.epoch,
                    item.start_s,
                    item.window_end_ns,
                    item.ids,
                    None if item.x is None else item.x.tobytes(),
                    None if item.head is None else item.head.epoch,
                    {i: (y.sin, y.cos, y.n, y.first_deg) for i, y in item.yaw.items()} if item.yaw else {},
                    tuple(item.problems),
                    item.degraded,
                )
            )
    return rows


def track(
    stream: list[tuple[str, object]], heading: str = "sensor", look_ahead: bool = True
) -> tuple[list, Counters]:
    out: list = []
    settings_ = settings_for_log(read_flight_meta(HORIZONTAL_04), drone_id=DRONE, heading=heading)
    tracker = Tracker(
        settings_, DEFAULT_WINDOW, out, lambda *a: None, stream_heads=True, look_ahead=LookAhead(look_ahead)
    )
    decoder = Decoder(tracker)
    for topic, item in stream:
        imu_id = imu_id_from_topic(topic)
        if isinstance(item, ImuBatch):
            decoder.imu_batch(imu_id, item)
        else:
            decoder.imu_message(imu_id, item, stamp_ns=item.timestamp_ns)
    tracker.flush()
    return epochs_of(out), tracker.counters


@pytest.fixture(scope="module")
def flight_stream() -> list[tuple[str, ImuSample]]:
    return stream_of(need_flight(), limit_s=12.0)


@pytest.fixture(scope="module")
def one_by_one(flight_stream) -> tuple[list, Counters]:
    return track(flight_stream)


def split(stream: list[tuple[str, ImuSample]], cuts: list[int]) -> list[tuple[str, ImuBatch]]:
    """Each IMU's samples in batches ending at positions drawn from ``cuts`` (any sizes, 1 to 40)."""
    out: list[tuple[str, ImuBatch]] = []
    pending: dict[str, list[ImuSample]] = {}
    sizes = itertools.cycle(cuts)
    want: dict[str, int] = {}
    for topic, s in stream:
        pending.setdefault(topic, []).append(s)
        if len(pending[topic]) >= want.setdefault(topic, next(sizes)):
            out.append((topic, batch_of(pending.pop(topic))))
            want[topic] = next(sizes)
    out += [(t, batch_of(p)) for t, p in pending.items()]
    return out


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cuts=st.lists(st.integers(1, 40), min_size=1, max_size=20))
def test_any_split_of_a_flight_into_batches_gives_the_same_epochs(flight_stream, one_by_one, cuts) -> None:
    """12 s of flight 4, each IMU's samples cut into batches of any sizes, in an IMU-by-IMU order (a
    batch's samples arrive together): the tracker's heads and epochs are the one-by-one ones, windows to
    the bit, heads, yaws, problems."""
    got, counters = track(split(flight_stream, cuts))
    assert got == one_by_one[0] and counters == one_by_one[1]


def faulty(stream: list[tuple[str, ImuSample]], seed: int) -> list[tuple[str, ImuSample]]:
    """Faults a stream can carry inside its batches: repeats, steps back, clock jumps and a reboot, an
    absurd value, NaN, a silent IMU."""
    rng = np.random.default_rng(seed)
    out = []
    for j, (topic, s) in enumerate(stream):
        s2 = ImuSample()
        s2.CopyFrom(s)
        roll = rng.random()
        if topic == "imu/3" and 3000 < j < 4400:
            continue  # silent 3 s
        if roll < 0.01:
            out.append((topic, s2))  # a duplicate
        elif roll < 0.015:
            s2.sensor_time_us = (s2.sensor_time_us - 20_000) % (1 << 32)  # a step back
        elif roll < 0.018:
            s2.sensor_time_us = (s2.sensor_time_us + 30_000_000) % (1 << 32)  # a stray jump
        elif roll < 0.02:
            s2.acc.x = 1e30 if rng.random() < 0.5 else math.nan
        if topic == "imu/4" and j > 2500:
            s2.sensor_time_us = (s2.sensor_time_us + 7_000_000) % (1 << 32)  # a jump that sticks: re-based
        out.append((topic, s2))
    return out


@pytest.mark.parametrize("seed", [1, 2])
def test_a_faulty_flight_in_batches_gives_the_same_epochs(flight_stream, seed: int) -> None:
    """The same with faults inside the batches: the drops, holds, stray and confirmed jumps, the silent IMU
    and its return are the one-by-one ones, sample for sample. One by one in the batches' order: a batch
    delays its samples past the other IMUs' (up to 50 ms in a replay), and what the clock rules confirm
    against the other IMUs (a re-base, the drift) follows the order of arrival, whatever the kind."""
    stream = faulty(flight_stream, seed)
    for cuts in ([6], [1, 7, 3, 12]):
        batches = split(stream, cuts)
        want = track([(t, s) for t, b in batches for s in samples_of(b)])
        assert want[1].duplicate and want[1].clock_jump and want[1].clock_rebased and want[1].out_of_range
        got = track(batches)
        assert got[0] == want[0] and got[1] == want[1]


def test_the_ahrs_heading_and_look_ahead_off_in_batches(flight_stream) -> None:
    """The AHRS heading (every sample handed out at each close) and a worker behind (no windows built
    ahead): the same epochs too."""
    assert track(split(flight_stream, [6]), "ahrs") == track(flight_stream, "ahrs")
    assert track(split(flight_stream, [5]), look_ahead=False) == track(flight_stream, look_ahead=False)


# -------------------------------------------------------------------------------- both kinds, end to end


FLIGHT_OF = {
    "horizontal": FLIGHTS / "horizontal" / "path_04.mcap",
    "vertical": FLIGHTS / "vertical" / "path_09.mcap",
}


@pytest.mark.parametrize(
    "trajectory, mode, heading, model",
    [
        ("horizontal", "rda", "sensor", None),
        ("vertical", "rda", "sensor", None),
        ("horizontal", "ara", "ahrs", "distance"),
        ("vertical", "rda", "sensor", "distance"),
    ],
)
def test_both_input_kinds_give_the_same_estimates_and_summary(trajectory, mode, heading, model) -> None:
    """The demo flights through the runner (the live pipeline's code) as one sample a message and in the
    replay's batches: every estimate equal field by field, and every figure of the summary ``make demo``
    prints (the latency aside: it is the run's)."""
    log = need_flight(FLIGHT_OF[trajectory])
    loaded = load_models(need_models(), trajectory, model=model)
    runs = [run_log_detailed(log, loaded, mode, heading, batches=b) for b in (None, DEFAULT_BATCH)]
    a, b = runs
    assert a.counters == b.counters and len(a.estimates) == len(b.estimates) > 20
    for x, y in zip(a.estimates, b.estimates, strict=True):
        assert repr(x) == repr(y)  # every field, floats to the bit (NaN too)
    flight = read_flight(log)
    summaries = [
        format_summary(
            evaluate(
                track_of(r.estimates),
                flight,
                loaded.spec.window_s,
                r.counters.dropped(),
                has_height=loaded.has_height,
                spec=loaded.spec,
            )
        )
        for r in runs
    ]
    assert summaries[0] == summaries[1]


def test_a_log_whose_imu_channels_carry_batches_reads_and_replays_as_its_samples(tmp_path) -> None:
    """A flight log recorded off the wire (an IMU channel with the ImuBatch schema, each batch at the log
    time of its arrival): read_flight's arrays and iter_messages' samples are the samples', and the runner
    (what `runtime --replay` and `runtime replay` read) gives the original flight's estimates."""
    source = need_flight(HORIZONTAL_04)
    meta = read_flight_meta(source)
    stream, truth_ns = [], {}
    for m in iter_messages(source):
        msg = m.message
        if imu_id_from_topic(m.topic) is not None:
            msg = ImuSample.FromString(msg.SerializeToString())
            msg.timestamp_ns = m.log_time_ns
        else:
            truth_ns[id(msg)] = m.log_time_ns
        stream.append((m.topic, msg, m.log_time_ns))
    log = tmp_path / "batched.mcap"
    last = 0
    with FlightLogWriter(log) as writer:
        writer.add_metadata(FLIGHT_METADATA, encode_metadata(meta))
        for topic, item in batched(stream, DEFAULT_BATCH):
            if isinstance(item, ImuBatch):
                last = max(last, max(item.timestamp_ns))
            else:
                last = max(last, truth_ns[id(item)])
            writer.write(topic, last, item)
    assert topic_summary(log)["imu/1"][0] == "quadnet.v1.ImuBatch"
    a, b = read_flight(source), read_flight(log)
    for k, x in a.imus.items():
        y = b.imus[k]
        for name in ("sensor_time_us", "packet_counter", "acc", "gyr", "euler_deg"):
            assert np.array_equal(getattr(x, name), getattr(y, name), equal_nan=True), (k, name)
    assert a.truth is not None and b.truth is not None
    assert np.array_equal(a.truth.north_m, b.truth.north_m) and np.array_equal(
        a.truth.log_time_ns, b.truth.log_time_ns
    )
    samples = [m for m in iter_messages(log, ["imu/2"])]
    assert len(samples) == len(a.imus[2].sensor_time_us) and isinstance(samples[0].message, ImuSample)
    loaded = models()
    want, got = (run_log_detailed(p, loaded, "rda", "sensor").estimates for p in (source, log))
    assert len(want) == len(got) > 30
    for e, f in zip(want, got, strict=True):
        assert (e.epoch, e.north_m, e.east_m, e.down_m, e.delta_distance_m) == (
            f.epoch,
            f.north_m,
            f.east_m,
            f.down_m,
            f.delta_distance_m,
        )
