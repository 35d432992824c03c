"""`runtime bridge` end to end through its entry point, without a radio: four fake DOTs (``--emulate``:
bumble, one emulated controller each on a LocalLink) replay a recorded session of data/xsens at 60 Hz,
five times faster than real time; the bridge process publishes over loopback Zenoh; the real runtime
process (the shipped models) turns the samples into estimates; this test's subscriber checks counts,
values, continuity, the status, the recording, and the estimates against the offline runner on the same
rows as a 60 Hz flight log. Also `runtime bridge --scan`, and the one-line errors."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _bridge_support import check_stream, collector, endpoint
from _runtime_support import ROOT, Proc, counters_of, need_models

from quadnet.contract.messages_pb2 import BridgeSensorStatus, ImuSample, Vector3
from quadnet.runtime.bridge.emulation.world import MACS, rows_from_log
from quadnet.runtime.core.topics import imu_topic
from quadnet.runtime.edge.runner import run_log_detailed
from quadnet.runtime.edge.transport import free_port
from quadnet.runtime.flightlog import (
    FLIGHT_METADATA,
    FlightLogWriter,
    encode_metadata,
    message_counts,
    read_flight,
)

SESSION = ROOT / "data" / "xsens" / "20220707_111109.mcap"
DRONE = "live"
SECONDS = 24.0  # of flight, 60 Hz
SPEED = 5.0
State = BridgeSensorStatus.State
SENSOR_ARGS = [a for k, mac in enumerate(MACS, 1) for a in ("--sensor", f"{k}={mac}")]


def write_spec(tmp: Path, **extra: object) -> Path:
    spec = {
        "speed": SPEED,
        "log": str(SESSION),
        "every": 2,
        "seconds": SECONDS,
        "synced": True,  # the recorded DOTs were synced: their SampleTimeFine is the log's
        "sensors": [{"mac": mac, "imu": k} for k, mac in enumerate(MACS, 1)],
        "report": str(tmp / "fakes.json"),
        **extra,
    }
    path = tmp / "spec.json"
    path.write_text(json.dumps(spec))
    return path


def sixty_hz_log(path: Path, order: list[int], streams: dict, source: dict, samples: dict) -> None:
    """The rows the bridge delivered, as a 60 Hz flight log of the source's own values and SampleTimeFine,
    in the order the bridge published them (log time = the arrival stamps, never decreasing)."""
    flight = read_flight(SESSION)
    euler = {k: imu.euler_deg[::2] for k, imu in flight.imus.items()}
    seen = dict.fromkeys(streams, 0)
    last = 0
    with FlightLogWriter(path) as writer:
        writer.add_metadata(FLIGHT_METADATA, encode_metadata({"trajectory": "horizontal", "folder": "xsens"}))
        for k in order:
            i = seen[k]
            seen[k] += 1
            j = streams[k].rows[i]
            rows = source[k]
            last = max(last, samples[k][i].timestamp_ns)
            msg = ImuSample(
                imu_id=k,
                timestamp_ns=last,
                sensor_time_us=int(rows.time_us[j]) % (1 << 32),
                packet_counter=j,
                acc=Vector3(x=rows.acc[j][0], y=rows.acc[j][1], z=rows.acc[j][2]),
                gyr=Vector3(x=rows.gyr[j][0], y=rows.gyr[j][1], z=rows.gyr[j][2]),
                euler_deg=Vector3(x=euler[k][j][0], y=euler[k][j][1], z=euler[k][j][2]),
            )
            writer.write(imu_topic(k), last, msg)


def test_bridge_streams_four_emulated_dots_into_the_runtime(tmp_path: Path) -> None:
    if not SESSION.is_file():
        pytest.skip(f"{SESSION} is missing")
    models = need_models()
    spec = write_spec(tmp_path)
    recording = tmp_path / "live.mcap"
    with collector(DRONE) as sub:
        rt_port = free_port()
        rt = Proc(
            [
                "--models",
                str(models),
                "--mode",
                "rda",
                "--drone",
                DRONE,
                "--quiet",
                "--listen",
                endpoint(rt_port),
                "--connect",
                endpoint(sub.port),
            ]
        )
        bridge = None
        try:
            rt.wait_for("runtime: ready")
            bridge = Proc(
                [
                    "bridge",
                    "--emulate",
                    str(spec),
                    "--drone",
                    DRONE,
                    *SENSOR_ARGS,
                    "--record",
                    str(recording),
                    "--silence-s",
                    "3",
                    "--connect",
                    endpoint(sub.port),
                    "--connect",
                    endpoint(rt_port),
                ]
            )
            bridge.wait_for("every fake DOT has sent its last row", timeout_s=60)
            bridge.signal(signal.SIGINT)
            assert bridge.wait(20) == 0, bridge.output()
            sub.wait_quiet(0.5)
            rt.signal(signal.SIGINT)
            assert rt.wait(10) == 0, rt.output()
        finally:
            rt.kill()
            if bridge is not None:
                bridge.kill()
    out = "\n".join(bridge.stderr)
    assert "bridge: stopped by SIGINT" in out and "Traceback" not in out
    assert sum(f"imu{k}: connected" in out for k in range(1, 5)) == 4 and "synchronising" not in out
    fakes = json.loads((tmp_path / "fakes.json").read_text())["fakes"]
    data = sub.data
    source = rows_from_log(SESSION, every=2, seconds=SECONDS)

    # Every sample each fake sent came through, once, in order, with the row's values (float32).
    streams = {}
    for k, fake in enumerate(fakes, 1):
        # SIGINT: measurement stopped, then the sensor disconnected (the peripheral sees 0x13, remote user
        # terminated: the bridge hung up).
        assert fake["events"][-2:] == ["stop", "disconnect:19"], fake["events"]
        s = streams[k] = check_stream(data.imu[k], source[k])
        assert len(data.imu[k]) == fake["sent"] > 0.9 * SECONDS * 60
        assert (s.rows[0], s.rows[-1]) == (fake["first_row"], fake["last_row"])
        assert s.counter_gaps == s.row_gaps == 0
        quat32 = np.array([[m.quat.w, m.quat.x, m.quat.y, m.quat.z] for m in data.imu[k]])
        assert np.array_equal(quat32, source[k].quat[s.rows].astype(np.float32))
    # The synced sensors' clock on the common time base: SampleTimeFine plus one constant for all four.
    offsets = {int(v) for k, s in streams.items() for v in s.common_us - source[k].time_us[s.rows]}
    assert len(offsets) == 1, offsets
    flight = read_flight(SESSION)
    for k, s in streams.items():
        euler = np.array([[m.euler_deg.x, m.euler_deg.y, m.euler_deg.z] for m in data.imu[k]])
        diff = (euler - flight.imus[k].euler_deg[::2][s.rows] + 180) % 360 - 180
        assert np.abs(diff).max() < 2e-3  # the bridge's Euler from the quaternion = the sensor's own Euler

    # Status: four streaming, synced, at the output rate, no gaps, no reconnects; the last one "stopped".
    streaming = [m for m in data.status if all(s.state == State.STATE_STREAMING for s in m.sensors)]
    assert len(streaming) >= 3
    for m in streaming[1:]:
        assert all(s.connected and s.synced and s.gaps == 0 and s.reconnects == 0 for s in m.sensors)
        assert all(s.battery_percent == 87 and s.payload == "custom5" and s.mtu == 247 for s in m.sensors)
    # The status' rate: each second's samples over that second on the bridge's clock (the emulation's,
    # 5x). Campaign 2: a median of 69.5 Hz against 60 +- 3 on a busy machine, where the emulated link
    # delivers in bursts: a rate of arrivals is the machine's, not the bridge's. What the bridge must get
    # right whatever the load: its rate is what it counted over the time it counted (the status' own
    # stamps, x5), and the output rate is 60 Hz on the sensors' clock.
    pairs = [(a, b) for a, b in itertools.pairwise(data.status[1:]) if a in streaming and b in streaming]
    assert len(pairs) >= 5
    for a, b in pairs:
        elapsed_s = (b.timestamp_ns - a.timestamp_ns) * SPEED / 1e9
        for sa, sb in zip(a.sensors, b.sensors, strict=True):
            counted_hz = (sb.samples - sa.samples) / elapsed_s
            assert abs(sb.rate_hz - counted_hz) <= 0.02 * counted_hz + 0.5, (sb, counted_hz)
    for k, s in streams.items():
        assert abs(float(np.median(np.diff(s.common_us))) - 1e6 / 60) <= 1, k
    assert data.status[-1].state == "stopped"

    # The recording: what the bridge published, as a flight log that reads like any other.
    log = read_flight(recording)
    assert {k: len(v) for k, v in log.imus.items()} == {k: len(v) for k, v in data.imu.items()}
    for k, imu in log.imus.items():
        assert np.array_equal(imu.sensor_time_us, [m.sensor_time_us for m in data.imu[k]])
        assert np.array_equal(imu.acc, [[m.acc.x, m.acc.y, m.acc.z] for m in data.imu[k]])
    assert message_counts(recording)["bridge/status"] >= len(streaming)
    meta = log.meta
    assert meta["recorded_by"] == "runtime bridge --record" and meta["trajectory"] == "horizontal"
    assert [s["mac"] for s in meta["sensors"]] == list(MACS) and meta["sensors"][0]["firmware"] == "2.6.0"

    # The runtime took every sample (the status topic is no input of its), and its estimates are the
    # offline runner's on the same rows as a 60 Hz flight log of the source's own values and clock.
    counters = counters_of(rt)
    assert counters["imu_samples"] == sum(len(v) for v in data.imu.values())
    assert all(counters[r] == 0 for r in ("malformed", "duplicate", "out_of_order", "non_finite"))
    sixty = tmp_path / "sixty.mcap"
    sixty_hz_log(sixty, data.order, streams, source, data.imu)
    offline = run_log_detailed(sixty, models, "rda").estimates
    live = data.positions
    assert [m.epoch for m in live] == list(range(len(live))) and len(live) >= len(offline) - 1 >= SECONDS - 3
    for m, e in zip(live, offline, strict=False):
        assert tuple(m.imus_used) == e.imus_used
        assert abs(m.delta_distance_m - e.delta_distance_m) < 1e-4, (m.epoch, m.delta_distance_m, e)
        assert np.allclose((m.north_m, m.east_m, m.down_m), (e.north_m, e.east_m, e.down_m), atol=1e-3)
    assert all(tuple(m.imus_used) == (1, 2, 3, 4) for m in live[1:])


def test_scan_lists_the_dots_in_range(tmp_path: Path) -> None:
    scan = Proc(["bridge", "--scan", "--seconds", "1", "--emulate", str(write_spec(tmp_path))])
    assert scan.wait(30) == 0, scan.output()
    lines = [line for line in scan.stdout if line.startswith("Movella DOT")]
    assert sorted(line.split()[2] for line in lines) == sorted(MACS)
    assert all(line.endswith("-50 dBm") for line in lines) and scan.stdout[-1] == "4 DOTs found"


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_the_runtime_never_imports_the_bridge_libraries_and_a_missing_extra_is_one_line() -> None:
    clean = _run(
        "import sys, contextlib, io\n"
        "import quadnet.runtime, quadnet.runtime.cli, quadnet.runtime.bridge.command\n"
        "import quadnet.runtime.bridge.protocol, quadnet.runtime.bridge.timebase\n"
        "import quadnet.runtime.bridge.settings, quadnet.runtime.bridge.output\n"
        "from quadnet.runtime.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
        "    try:\n"
        "        main(['bridge', '--help'])\n"
        "    except SystemExit:\n"
        "        pass\n"
        "assert '--sensor' in out.getvalue() and '--scan' in out.getvalue()\n"
        "libraries = ('bleak', 'bleak_retry_connector', 'bumble')\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in libraries))\n"
    )
    assert clean.returncode == 0 and clean.stdout.strip() == "[]", clean.stderr
    missing = _run(
        "import sys\n"
        "sys.modules['bleak'] = None  # as if the bridge extra were not installed\n"
        "from quadnet.runtime.cli import main\n"
        f"sys.exit(main(['bridge', '--sensor', '1={MACS[0]}']))\n"
    )
    assert missing.returncode == 2
    assert missing.stderr.strip().splitlines() == [
        "runtime: error: runtime bridge needs the bridge extra (bleak is not installed): "
        "pip install '.[bridge]'"
    ]


def test_bad_arguments_are_one_clear_line(tmp_path: Path) -> None:
    """Campaign 2, bugs 7 and 8 among them: `--record DIR` ran the whole flight, then a traceback
    (IsADirectoryError); an unknown fault key in the --emulate spec was a 36-line TypeError traceback."""
    bad_fault = tmp_path / "bad"
    bad_fault.mkdir()
    spec = write_spec(tmp_path)
    faulty = json.loads(spec.read_text())
    faulty["sensors"][0]["faults"] = {"drop_evry": 3}
    (bad_fault / "spec.json").write_text(json.dumps(faulty))
    faulty["sensors"][0]["faults"] = {"drop_every": "often"}
    (bad_fault / "type.json").write_text(json.dumps(faulty))
    (tmp_path / "left.mcap.partial").write_bytes(b"a killed run's recording")
    cases = {
        ("--emulate", str(spec), *SENSOR_ARGS, "--record", str(tmp_path)): "is a directory",
        ("--emulate", str(spec), *SENSOR_ARGS, "--record", str(tmp_path / "left.mcap")): "runtime recover",
        ("--emulate", str(bad_fault / "spec.json"), *SENSOR_ARGS): "unknown key(s) 'drop_evry'",
        ("--emulate", str(bad_fault / "type.json"), *SENSOR_ARGS): "drop_every must be a non-negative int",
        ("--sensor", "1=not-a-mac"): "is not a Bluetooth MAC address",
        ("--sensor", f"1={MACS[0]}", "--sensor", f"1={MACS[1]}"): "must be distinct",
        ("--emulate", str(tmp_path / "none.json"), "--sensor", f"1={MACS[0]}"): "no such file",
        (): "give the sensors",
    }
    for args, needle in cases.items():
        p = subprocess.run(
            [sys.executable, "-m", "quadnet.runtime.cli", "bridge", *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and needle in lines[0], (args, p.stderr)
    assert (tmp_path / "left.mcap.partial").read_bytes() == b"a killed run's recording"


@pytest.mark.skipif(
    os.path.exists("/run/dbus/system_bus_socket"), reason="a D-Bus system bus is here: BlueZ may be real"
)
def test_without_bluetooth_the_bridge_says_so_in_one_line() -> None:
    p = subprocess.run(
        [sys.executable, "-m", "quadnet.runtime.cli", "bridge", "--sensor", f"1={MACS[0]}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and "Bluetooth is not available" in lines[-1] and "Traceback" not in p.stderr
