"""`runtime bench` and what it measures: a fleet runtime (`--drone '*'`), batched inference across drones,
windows built one sample ahead, fleet replays (several drones per process, looped flights), and the
quick bench end to end (real processes, real Zenoh on 127.0.0.1, real models and flights; the runtime's
figures from its diagnostics record). No timing thresholds: the figures are checked for being there and
sane, not for being fast. Where the bench stops: tests/test_bench_boundaries.py."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh
from _runtime_support import (
    EPOCH_TOL_M,
    HORIZONTAL_04,
    POSITION_TOL_M,
    ROOT,
    Proc,
    counters_of,
    need_flight,
    need_models,
)

from quadnet.contract.messages_pb2 import ImuBatch, ImuSample, PositionEstimate
from quadnet.runtime.core.batches import samples_of
from quadnet.runtime.core.manifest import RTOL
from quadnet.runtime.core.timebase import unwrap_us
from quadnet.runtime.core.topics import imu_id_from_topic
from quadnet.runtime.core.windows import imu_window
from quadnet.runtime.edge.diagnostics import DROP_REASONS, STAGES
from quadnet.runtime.edge.inference import Inference, load_models
from quadnet.runtime.edge.lookahead import build_prefix, complete_window
from quadnet.runtime.edge.navigation.navigator import Navigator
from quadnet.runtime.edge.ringbuffer import ImuRing
from quadnet.runtime.edge.runner import OfflinePipeline, run_log_detailed, settings_for_log
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.tracker import Tracker
from quadnet.runtime.edge.transport import encoding_of, free_port, open_session, plan_session
from quadnet.runtime.flightlog import message_counts, read_flight, read_flight_meta


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def imu_samples(path: Path) -> list[tuple]:
    """The flight's IMU samples in log-time order as Tracker.add_imu arguments (stamped with log time)."""
    log = read_flight(path)
    rows = []
    for imu_id, a in log.imus.items():
        yaw = a.euler_deg[:, 2] if a.euler_deg is not None else np.full(len(a), math.nan)
        for j in range(len(a)):
            rows.append(
                (int(a.log_time_ns[j]), imu_id, int(a.sensor_time_us[j]), *a.acc[j], *a.gyr[j], float(yaw[j]))
            )
    rows.sort(key=lambda r: (r[0], r[1]))
    return [(r[1], r[2], r[0], *r[3:]) for r in rows]


@pytest.mark.parametrize("mode", ["rda", "ara"])
def test_epochs_of_many_drones_in_one_model_call_equal_one_call_per_epoch(mode: str) -> None:
    """What a fleet worker does (closed epochs of every drone collected, then one onnxruntime call per
    model) gives bit for bit what a tracker running its models at once gives."""
    flight = need_flight(HORIZONTAL_04)
    models = load_models(need_models(), "horizontal")
    settings = settings_for_log(read_flight_meta(flight), mode=mode)
    samples = imu_samples(flight)
    reference = OfflinePipeline(settings, models)
    for smp in samples:
        reference.tracker.add_imu(*smp)
        reference.drain()
    alone = reference.estimates
    outbox: list = []
    drones = {}
    for i in range(3):
        drone_settings = replace(settings, drone_id=f"d{i}")
        nav = Navigator(drone_settings, models.spec, models=models)
        drones[f"d{i}"] = (
            Tracker(drone_settings, models.spec, outbox, nav.add_truth, nav.counters, models.streaming),
            nav,
        )
    inference = Inference(models)
    out: dict[str, list] = {d: [] for d in drones}
    calls = 0
    for j in range(0, len(samples), 97):  # batches that close epochs of several drones together
        for smp in samples[j : j + 97]:
            for tracker, _ in drones.values():
                tracker.add_imu(*smp)
        if outbox:
            calls += 1
            items = list(outbox)
            outbox.clear()
            for r in inference.run(items):
                nav = drones[r.epoch.drone_id][1]
                out[r.epoch.drone_id].append(nav.finish_epoch(r))
    assert len(alone) > 30 and calls < 3 * len(alone)  # epochs of several drones went in one call
    for got in out.values():
        assert len(got) == len(alone)
        for a, b in zip(got, alone, strict=True):
            assert (a.epoch, a.delta_distance_m, a.north_m, a.east_m, a.heading_deg, a.imus_used) == (
                b.epoch,
                b.delta_distance_m,
                b.north_m,
                b.east_m,
                b.heading_deg,
                b.imus_used,
            )
            # The sigmas come out of the close graph's mixture (Exp, Log): onnxruntime's vector kernels
            # round those by the batch's length, so they agree to float32 rounding, not bit for bit.
            assert a.model == b.model
            assert a.delta_sigma_m == pytest.approx(b.delta_sigma_m, rel=1e-6)
            assert a.position_sigma_m == pytest.approx(b.position_sigma_m, rel=1e-6)


def test_a_window_built_one_sample_ahead_is_the_whole_span_window() -> None:
    """quadnet.runtime.edge.lookahead: the prefix plus the samples since equals
    quadnet.runtime.core.windows.imu_window bit for bit, on every epoch of a real IMU."""
    log = read_flight(need_flight(HORIZONTAL_04))
    spec = load_models(need_models(), "horizontal").spec
    imu = log.imus[2]
    t_us = unwrap_us(imu.sensor_time_us)
    origin = int(t_us[0])
    t_s = (t_us - origin) / 1e6
    values = np.hstack([imu.acc, imu.gyr])
    yaw = imu.euler_deg[:, 2] if imu.euler_deg is not None else np.full(len(imu), math.nan)
    checked = 0
    for k in range(1, int(t_s[-1]) - 1):
        grid = spec.grid_s(k * spec.window_s)
        cut = int(np.searchsorted(t_s, grid[-2], side="left"))  # the first sample at or after grid[-2]
        ring = ImuRing(2048)
        ring.extend(t_us[: cut + 1], imu.log_time_ns[: cut + 1], values[: cut + 1], yaw[: cut + 1])
        prefix = build_prefix(ring, k, origin, grid, spec)
        assert prefix is not None
        after = range(cut + 1, cut + 6)
        got = complete_window(
            prefix,
            [int(t_us[j]) for j in after],
            [int(imu.log_time_ns[j]) for j in after],
            [(*map(float, values[j]), float(yaw[j])) for j in after],
            origin,
            grid,
            spec,
        )
        assert got is not None
        window, stamp, yaws = got
        expected = imu_window(t_s, values, float(grid[0]), spec)
        assert expected is not None and window is not None
        assert np.array_equal(window, expected)
        inside = (t_s >= grid[0]) & (t_s <= grid[-1])
        assert np.array_equal(np.concatenate([prefix.yaw_deg, yaws]), yaw[inside], equal_nan=True)
        hi = int(np.searchsorted(t_s, grid[-1], side="left"))
        assert stamp == int(imu.log_time_ns[: hi + 1].max())
        checked += 1
    assert checked > 30


class Collector:
    """This test's own Zenoh session, listening: every sample under quadnet/** (a batch's one by one)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.imu: dict[str, list[ImuSample]] = {}
        self.imu_messages = 0
        self.other = 0
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber("quadnet/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        k = str(sample.key_expr).split("/")
        with self._lock:
            if k[2] == "imu":
                payload = sample.payload.to_bytes()
                if sample.encoding == encoding_of(ImuBatch):
                    got = samples_of(ImuBatch.FromString(payload))
                else:
                    got = [ImuSample.FromString(payload)]
                self.imu.setdefault(k[1], []).extend(got)
                self.imu_messages += 1
            else:
                self.other += 1


def test_one_replay_process_plays_a_fleet_with_looped_clocks() -> None:
    flight = need_flight(HORIZONTAL_04)
    counts = message_counts(flight)
    per_loop = sum(n for t, n in counts.items() if imu_id_from_topic(t))
    span_s = read_flight(flight).imus[1].log_time_ns[-1] / 1e9
    duration_s = span_s * 1.5  # one and a half loops
    port = free_port()
    with open_session(plan_session(ZenohSettings(listen=(endpoint(port),)))) as session:
        got = Collector(session)
        replay = Proc(
            [
                "replay",
                str(flight),
                "--drone",
                "fa",
                "--drone",
                "fb",
                "--stagger-s",
                "0.5",
                "--speed",
                "40",
                "--duration-s",
                f"{duration_s}",
                "--connect",
                endpoint(port),
            ]
        )
        assert replay.wait(60) == 0, replay.output()
        sent = int(replay.wait_for(r"replay: done: (\d+) messages").group(1))
        deadline = time.monotonic() + 10  # what is still in flight on a loaded machine
        while got.imu_messages + got.other < sent and time.monotonic() < deadline:
            time.sleep(0.05)
    assert sorted(got.imu) == ["fa", "fb"]
    assert got.imu_messages + got.other == sent  # the replay's batches and fixes
    for drone, msgs in got.imu.items():
        assert per_loop < len(msgs) < 2 * per_loop
        assert all(m.drone_id == drone and m.timestamp_ns > 0 for m in msgs)
        for imu_id in (1, 2, 3, 4):
            t = np.array([m.sensor_time_us for m in msgs if m.imu_id == imu_id], np.int64)
            assert np.all(np.diff(t) > 0)  # the second loop continues the clock
            assert (t[-1] - t[0]) / 1e6 == pytest.approx(duration_s, abs=0.05)
        stamps = [m.timestamp_ns for m in msgs]
        assert stamps == sorted(stamps)


class Positions:
    def __init__(self, session: zenoh.Session) -> None:
        self.by_drone: dict[str, list[PositionEstimate]] = {}
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber("quadnet/*/position", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        msg = PositionEstimate.FromString(sample.payload.to_bytes())
        with self._lock:
            self.by_drone.setdefault(msg.drone_id, []).append(msg)

    def count(self) -> int:
        with self._lock:
            return sum(len(v) for v in self.by_drone.values())


def test_a_fleet_runtime_gives_every_drone_its_offline_estimates() -> None:
    """`runtime --drone '*'`: three drones from one replay process at --max, each drone's estimates are
    the offline run of its flight; nothing lost, one counters line for the fleet."""
    flight = need_flight(HORIZONTAL_04)
    models = need_models()
    offline = run_log_detailed(flight, models, "rda").estimates
    runtime_port = free_port()
    positions_port = free_port()
    offset = read_flight_meta(flight)["imu_to_truth_offset_s"]
    with open_session(plan_session(ZenohSettings(listen=(endpoint(positions_port),)))) as session:
        positions = Positions(session)
        rt = Proc(
            [
                "--models",
                str(models),
                "--drone",
                "*",
                "--quiet",
                "--imu-to-truth-offset-s",
                str(offset),
                "--listen",
                endpoint(runtime_port),
                "--connect",
                endpoint(positions_port),
            ]
        )
        try:
            rt.wait_for("runtime: ready: drone [*]")
            drones = ["alpha", "bravo", "charlie"]
            replay = Proc(
                [
                    "replay",
                    str(flight),
                    *[arg for d in drones for arg in ("--drone", d)],
                    "--stagger-s",
                    "0.3",
                    "--max",
                    "--connect",
                    endpoint(runtime_port),
                ]
            )
            assert replay.wait(90) == 0, replay.output()
            deadline = time.monotonic() + 20
            while positions.count() < 3 * len(offline) and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)
            rt.signal()
            assert rt.wait(10) == 0, rt.output()
        finally:
            rt.kill()
    assert sorted(positions.by_drone) == drones
    for drone in drones:
        got = positions.by_drone[drone]
        assert [m.epoch for m in got] == list(range(len(offline)))
        for m, e in zip(got, offline, strict=True):
            assert m.delta_distance_m == pytest.approx(e.delta_distance_m, abs=EPOCH_TOL_M)
            assert (m.north_m, m.east_m) == pytest.approx((e.north_m, e.east_m), abs=POSITION_TOL_M)
    counters = counters_of(rt)
    sent = int(replay.wait_for(r"replay: done: (\d+) messages").group(1))
    assert counters["drones"] == 3 and counters["received"] == sent
    assert counters["imu_samples"] == 3 * sum(
        n for t, n in message_counts(flight).items() if imu_id_from_topic(t)
    )
    assert all(counters[r] == 0 for r in ("malformed", "non_finite", "duplicate", "out_of_order"))


def test_fleet_mode_refuses_replay_and_record(tmp_path: Path) -> None:
    rt = Proc(["--models", str(need_models()), "--drone", "*", "--replay", str(need_flight(HORIZONTAL_04))])
    assert rt.wait(30) == 2
    assert any("--drone ID, not '*'" in line for line in rt.stderr), rt.output()


def finite_positive(x: object) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def check_run(r: dict, drones: int, min_epochs: int) -> None:
    lat = r["latency_ms"]
    assert lat["count"] == r["estimates"] >= min_epochs
    assert all(finite_positive(lat[k]) for k in ("p50", "p90", "p99", "max", "mean"))
    assert lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
    assert r["drones"] == r["drones_seen"] == drones and r["estimates_min_per_drone"] >= 1
    assert r["sent"] == r["received"] > 0 and r["lost"] == 0 and r["unprocessed"] == 0
    assert not any(r["dropped"].values())
    assert finite_positive(r["runtime_cpu_s"]) and finite_positive(r["cpu_pct_per_drone"])
    assert finite_positive(r["cpu_s_per_flight_s_per_drone"]) and finite_positive(r["peak_rss_mb"])
    assert r["publishers_max_late_s"] >= 0 and r["other_load_cores"] >= 0
    # from the runtime's diagnostics record: its counters, and its own latency up to the publish, which
    # ends before the subscriber's receive of the same estimates
    counters = r["runtime_counters"]
    assert counters["received"] == r["received"] and counters["drones"] == drones
    assert counters["estimates"] == r["estimates"] and set(r["dropped"]) == set(DROP_REASONS)
    own = r["runtime_latency_ms"]
    assert own["epochs"] == r["estimates"] and 0 < own["p50"] <= lat["p50"] and own["max"] <= lat["max"]


def test_bench_quick_writes_every_figure(tmp_path: Path) -> None:
    need_flight(HORIZONTAL_04)
    need_flight(HORIZONTAL_04.parents[1] / "vertical" / "path_09.mcap")
    out = tmp_path / "bench.json"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "quadnet.runtime.cli",
            "bench",
            "--quick",
            "--models",
            str(need_models()),
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    logs = re.search(r"logs in (\S+)", result.stdout + result.stderr)
    assert logs and not Path(logs.group(1)).exists()  # the processes' logs go once the bench succeeded
    report = json.loads(out.read_text())
    assert report["quick"] is True and report["date"]
    assert report["machine"]["cpu_model"] and report["machine"]["cores"] >= 1
    assert report["machine"]["pinned_cpus"] == [0, 1]
    versions = report["versions"]
    assert all(versions[k] for k in ("python", "onnxruntime", "zenoh", "numpy"))
    check_run(report["realtime"], 1, min_epochs=4)  # --quick: 5 s of flight
    check_run(report["realtime_no_streaming"], 1, min_epochs=4)
    for run in (report["realtime"], report["realtime_no_streaming"]):
        assert list(run["stages_ms"]) == list(STAGES) and all(v >= 0 for v in run["stages_ms"].values())
    assert report["realtime"]["runtime_counters"]["streamed_epochs"] > 0
    assert report["realtime_no_streaming"]["runtime_counters"]["streamed_epochs"] == 0
    check_run(report["fast"], 1, min_epochs=28)  # 30 s of flight at 20x
    hostile = report["hostile"]  # beside the flood: 500 foreign ids, malformed payloads
    assert hostile["estimates"] >= 5 and hostile["drones_seen"] == 1 and hostile["latency_ms"]["p99"] > 0
    assert hostile["received"] > hostile["sent"] > 0  # the flood is input too, counted and dropped
    assert hostile["lost"] is None  # its flood counts as handled: no sent-minus-handled figure beside it
    assert hostile["fleet_counters"]["too_many_drones"] >= 500 - 128
    assert hostile["dropped"]["malformed"] + hostile["dropped"]["oversize"] > 100
    fleet = report["fleet"]
    assert fleet["max_drones"] >= 1 and fleet["steps"], result.stderr[-3000:]
    for step in fleet["steps"]:
        check_run(step, step["drones"], min_epochs=step["drones"])
        assert step["held"] == (step["verdict"] == "held")
    models = report["inference"]["models"]
    assert {"horizontal-distance", "vertical-distance", "vertical-height"} <= set(models)
    for m in models.values():
        assert finite_positive(m["onnxruntime_float32_us"])
        assert m["onnxruntime_int8_us"] is None or finite_positive(m["onnxruntime_int8_us"])
        t = m["torch"]
        if versions["torch"]:
            assert finite_positive(t["torch_us"]) and finite_positive(t["torch_over_onnxruntime"])
            assert t["max_rel_diff"] <= RTOL  # the very same network in both
            assert t["built_from"].startswith("quadnet.trainer.model, config 'edge'")
        else:
            assert "skipped" in t
    for flight in ("horizontal/path_04", "vertical/path_09"):
        row = report["int8_accuracy"][flight]
        assert finite_positive(row["float32"]["distance_rmse_m"])
        if "distance_rmse_m" in row.get("int8", {}):
            assert finite_positive(row["int8"]["distance_rmse_m"])
    assert finite_positive(report["int8_accuracy"]["vertical/path_09"]["float32"]["height_rmse_m"])
    assert set(report["targets"]) >= {"realtime_p50_ms", "cpu_pct_per_drone", "fleet_drones"}
    assert "fleet (batched): max" in result.stdout and "fleet (single): max" in result.stdout
    assert "p99 ms" in result.stdout
    nav = report["navigation"]  # the filter's per-epoch cost, offline, per GNSS plan
    assert len(nav["plans"]) == 3 and report["targets"]["navigation_filter_us"]["measured"] is not None
    for row in nav["plans"].values():
        assert row["epochs"] >= 30 and 0 < row["filter_us_per_epoch"] < row["navigator_us_per_epoch"]
    assert (
        nav["plans"]["10 Hz fixes throughout"]["fixes"] > 300
        and "navigation filter per epoch" in result.stdout
    )
