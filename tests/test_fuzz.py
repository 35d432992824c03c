"""Property-based fuzz of the input boundary (hypothesis): arbitrary bytes and arbitrary valid-but-extreme
messages through the decoder, the tracker, the shipped models and the navigator. Never an exception, every
message counted exactly once (used, dropped by one reason, or held for a clock jump's confirmation), and
every published position finite."""

from __future__ import annotations

import math
import tempfile
from functools import cache
from pathlib import Path

import numpy as np
from _runtime_support import need_models
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from quadnet.contract.messages_pb2 import GroundTruth, ImuSample, Quaternion, Vector3
from quadnet.runtime.edge.codec import to_message
from quadnet.runtime.edge.diagnostics import DROP_REASONS
from quadnet.runtime.edge.inference import ModelSet, load_models
from quadnet.runtime.edge.recorder import Recorder
from quadnet.runtime.edge.runner import OfflinePipeline
from quadnet.runtime.edge.settings import DEFAULTS
from quadnet.runtime.edge.taps import Taps
from quadnet.runtime.flightlog import message_counts

DRONE = "drone1"


@cache
def models() -> ModelSet:
    return load_models(need_models(), "horizontal")


def anything() -> st.SearchStrategy[float]:
    return st.floats(allow_nan=True, allow_infinity=True, width=64)


def vectors() -> st.SearchStrategy[Vector3]:
    return st.builds(Vector3, x=anything(), y=anything(), z=anything())


imu_messages = st.builds(
    ImuSample,
    drone_id=st.sampled_from([DRONE, DRONE, "other", ""]),
    imu_id=st.integers(0, 9),
    timestamp_ns=st.integers(0, (1 << 64) - 1),
    sensor_time_us=st.integers(0, (1 << 32) - 1),
    packet_counter=st.integers(0, (1 << 32) - 1),
    acc=vectors(),
    gyr=vectors(),
    euler_deg=vectors(),
    quat=st.builds(Quaternion, w=anything(), x=anything(), y=anything(), z=anything()),
).map(lambda m: m.SerializeToString())
truth_messages = st.builds(
    GroundTruth,
    timestamp_ns=st.integers(0, (1 << 64) - 1),
    north_m=anything(),
    east_m=anything(),
    down_m=anything(),
    sensor_time_us=st.integers(0, (1 << 32) - 1),
).map(lambda m: m.SerializeToString())


def flight(n: int, seed: int, start_us: int) -> list[tuple[str, bytes]]:
    """A plausible stream to mutate: IMUs 1..4 at 120 Hz for n ticks from ``start_us`` (across the 2^32
    wrap when it is near), moving, so that epochs close and the models run."""
    rng = np.random.default_rng(seed)
    acc = rng.normal(0, 2, (n, 3)) + np.array([0.0, 0.0, 9.8])
    gyr = rng.normal(0, 30, (n, 3))
    out = []
    for j in range(n):
        for i in range(1, 5):
            msg = ImuSample(
                drone_id=DRONE,
                imu_id=i,
                timestamp_ns=j,
                sensor_time_us=(start_us + j * 8333) % (1 << 32),
                acc=Vector3(x=acc[j, 0], y=acc[j, 1], z=acc[j, 2]),
                gyr=Vector3(x=gyr[j, 0], y=gyr[j, 1], z=gyr[j, 2]),
                euler_deg=Vector3(z=(j * 0.1 + 40 * i) % 360 - 180),
            )
            out.append((f"imu/{i}", msg.SerializeToString()))
    return out


plausible = st.builds(
    flight,
    st.integers(100, 700),
    st.integers(0, (1 << 32) - 1),
    st.one_of(st.integers(0, (1 << 32) - 1), st.integers((1 << 32) - 3_000_000, (1 << 32) - 1)),
)
messages = st.one_of(
    st.tuples(
        st.sampled_from(["imu/1", "imu/2", "imu/3", "imu/4", "imu/8", "imu/x"]), st.binary(max_size=200)
    ),
    st.tuples(st.sampled_from(["imu/1", "imu/2", "imu/3", "imu/4"]), imu_messages),
    st.tuples(st.just("truth"), st.one_of(truth_messages, st.binary(max_size=100))),
    st.tuples(st.just("imu/1"), st.binary(min_size=1100, max_size=1200)),
)


def feed(stream: list[tuple[str, bytes]], taps: Taps | None = None) -> OfflinePipeline:
    pipe = OfflinePipeline(DEFAULTS.tracker, models())
    if taps is not None:
        pipe.decoder.on_input = taps.input
    for topic, payload in stream:
        if topic == "truth":
            pipe.decoder.truth_payload(payload)
        else:
            tail = topic.split("/", 1)[1]
            pipe.decoder.imu_payload(int(tail) if tail.isdigit() and int(tail) > 0 else None, payload)
        pipe.drain()
    pipe.flush()
    return pipe


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    base=plausible,
    noise=st.lists(messages, max_size=80),
    at=st.lists(st.integers(0, 2800), max_size=80),
    copies=st.lists(st.tuples(st.integers(0, 2800), st.integers(0, 2800)), max_size=30),
)
def test_every_message_is_counted_once_and_nothing_escapes(base, noise, at, copies) -> None:
    stream = list(base)
    for source, position in copies:  # repeats and stale samples: duplicates, out of order, clock jumps
        if stream:
            stream.insert(min(position, len(stream)), stream[source % len(stream)])
    for position, message in zip(at, noise, strict=False):
        stream.insert(min(position, len(stream)), message)
    stream += noise[len(at) :]
    pipe = feed(stream)
    c = pipe.counters
    dropped = sum(getattr(c, r) for r in DROP_REASONS)
    assert c.imu_samples + c.truth_samples + dropped + pipe.tracker.held_samples == len(stream)
    event(f"{len([e for e in pipe.estimates if e.valid]) // 2 * 2} estimates")
    for e in pipe.estimates:
        assert math.isfinite(e.north_m) and math.isfinite(e.east_m) and math.isfinite(e.down_m), e
        assert e.epoch >= 0 and abs(e.delta_distance_m) <= DEFAULTS.tracker.limits.max_epoch_m


plausible_fixes = st.builds(
    GroundTruth,
    timestamp_ns=st.integers(0, (1 << 63) - 1),
    north_m=st.floats(-1000, 1000),
    east_m=st.floats(-1000, 1000),
    down_m=st.floats(-100, 100),
    sensor_time_us=st.integers(0, (1 << 32) - 1),
).map(lambda m: ("truth", m.SerializeToString()))


def valid_sample(imu_id: int, sensor_time_us: int) -> tuple[str, bytes]:
    msg = ImuSample(
        drone_id=DRONE,
        imu_id=imu_id,
        timestamp_ns=7,
        sensor_time_us=sensor_time_us,
        acc=Vector3(z=9.8),
        gyr=Vector3(x=1.0),
    )
    return (f"imu/{imu_id}", msg.SerializeToString())


# Valid samples on any clock: a sensor far behind or ahead, across the wrap.
stray_clocks = st.builds(valid_sample, st.integers(1, 4), st.integers(0, (1 << 32) - 1))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    base=plausible,
    extra=st.lists(st.one_of(plausible_fixes, stray_clocks), max_size=40),
    at=st.lists(st.integers(0, 2800), max_size=40),
    first=st.lists(st.one_of(plausible_fixes, stray_clocks), max_size=4),
)
def test_a_recording_takes_every_message_the_boundary_accepted(base, extra, at, first) -> None:
    """Campaign 2, bug 1: valid messages on any clock (fixes at any sensor time, samples far behind or
    ahead, across the 2^32 wrap, before the first one) never kill a recording: every input the tracker
    used and every estimate is in the log, and it reads back (before: the recorder's own clock went
    below zero, `argument out of range`, and the run died)."""
    stream = list(first) + list(base)
    for position, message in zip(at, extra, strict=False):
        stream.insert(min(position, len(stream)), message)
    stream += extra[len(at) :]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fuzz.mcap"
        taps = Taps(Recorder(out, {"source": "fuzz"}, {}), None, 1.0)
        pipe = feed(stream, taps)
        for e in pipe.estimates:
            if e.valid:
                taps.estimate(to_message(e, 1))
        taps.close()
        counts = message_counts(out)
    c = pipe.counters
    assert sum(n for t, n in counts.items() if t.startswith("imu/")) == c.imu_samples
    assert counts.get("truth", 0) == c.truth_samples
    assert counts.get("position", 0) == sum(e.valid for e in pipe.estimates)
