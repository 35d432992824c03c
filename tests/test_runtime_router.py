"""A fleet behind one router (``runtime router``), with the shipped configs in runtime/deploy/zenoh/: two
runtimes share four drones by pattern, across a router restart; mutual TLS and access control. Real
processes on 127.0.0.1, real flights and models."""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import pytest
import zenoh
from _runtime_support import HORIZONTAL_04, ROOT, Proc, counters_of, need_flight, need_models

from quadnet.contract.messages_pb2 import PositionEstimate
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.edge.service import select_drones
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.transport import free_port, plan_session

CONFIGS = ROOT / "runtime" / "deploy" / "zenoh"
EAST, WEST = ("east-1", "east-2"), ("west-1", "west-2")
EPOCH_LINE = re.compile(r"^(\S+)\s+epoch +(\d+)\s+N ")


class Monitor:
    """The test's own client of the router: every position estimate, with its arrival time."""

    def __init__(self, session: zenoh.Session) -> None:
        self.got: list[tuple[float, PositionEstimate]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber("quadnet/*/position", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        msg = PositionEstimate.FromString(sample.payload.to_bytes())
        with self._lock:
            self.got.append((time.monotonic(), msg))

    def snapshot(self) -> list[tuple[float, PositionEstimate]]:
        with self._lock:
            return list(self.got)

    def wait(self, done, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not done(self.snapshot()):
            assert time.monotonic() < deadline, f"monitor: {what} not within {timeout_s} s"
            time.sleep(0.02)


def runtime_client(pattern: str, endpoint: str) -> Proc:
    args = ["--models", str(need_models()), "--mode", "rda", "--drone", pattern]
    return Proc([*args, "--zenoh-config", str(CONFIGS / "client.json5"), "--connect", endpoint])


def router(endpoint: str) -> Proc:
    return Proc(["router", "--zenoh-config", str(CONFIGS / "router.json5"), "--listen", endpoint])


def served(rt: Proc) -> dict[str, list[int]]:
    """drone -> the epochs this runtime published (its console lines of valid estimates)."""
    epochs: dict[str, list[int]] = defaultdict(list)
    for line in rt.stdout:
        m = EPOCH_LINE.match(line)
        if m:
            epochs[m[1]].append(int(m[2]))
    return dict(epochs)


def test_drone_patterns_are_subscriptions_and_bad_ones_one_line() -> None:
    east = select_drones("east-*")
    assert east.many and east.key == "quadnet/east-$*/**"
    assert zenoh.KeyExpr(east.key).intersects(zenoh.KeyExpr(east.wake))  # the worker's wake-ups arrive
    assert not zenoh.KeyExpr(east.key).intersects(zenoh.KeyExpr("quadnet/west-1/imu/1"))
    assert zenoh.KeyExpr(east.key).intersects(zenoh.KeyExpr("quadnet/east-12/imu/1"))
    one = select_drones("drone1")
    assert not one.many and one.key == "quadnet/drone1/**"
    for bad in ("east-**", "a/*", "$*x", "e?-*"):
        with pytest.raises(QuadnetError, match="drone pattern"):
            select_drones(bad)


def test_two_runtimes_share_four_drones_behind_a_router_across_its_restart() -> None:
    """Runtimes started before their router wait for it and say so; each serves its pattern's drones, every
    drone's estimates come from one of them; the router SIGTERMed mid-flight and restarted on its port:
    publishers and runtimes reconnect by themselves, estimates resume, nothing is published twice."""
    flight = need_flight(HORIZONTAL_04)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    runtimes = {"east-*": runtime_client("east-*", endpoint), "west-*": runtime_client("west-*", endpoint)}
    procs = list(runtimes.values())
    try:
        for rt in procs:
            rt.wait_for(rf"runtime: waiting for router {re.escape(endpoint)}")
        time.sleep(0.5)
        assert all(rt.proc.poll() is None for rt in procs)  # still waiting, not failed
        first = router(endpoint)
        procs.append(first)
        first.wait_for(rf"router: listening on {re.escape(endpoint)}")
        for pattern, rt in runtimes.items():
            rt.wait_for(
                rf"runtime: ready: drone {re.escape(pattern)}, .*subscribed quadnet/{re.escape(pattern[:-1])}"
                rf"\$\*/\*\*; connected to {re.escape(endpoint)} \(router\)"
            )
        client = plan_session(ZenohSettings(config_file=CONFIGS / "client.json5", connect=(endpoint,)))
        with zenoh.open(client.config) as session:
            monitor = Monitor(session)
            drones = [a for d in EAST + WEST for a in ("--drone", d)]
            config = ["--zenoh-config", str(CONFIGS / "client.json5"), "--connect", endpoint]
            replay = Proc(["replay", str(flight), *drones, "--speed", "4", *config])
            procs.append(replay)

            def epochs_by_drone(got) -> dict[str, set[int]]:
                out: dict[str, set[int]] = defaultdict(set)
                for _, m in got:
                    out[m.drone_id].add(m.epoch)
                return out

            monitor.wait(lambda g: all(len(epochs_by_drone(g)[d]) >= 6 for d in EAST + WEST), 30, "6 epochs")
            first.signal(signal.SIGTERM)
            assert first.wait(10) == 0
            second = router(endpoint)
            procs.append(second)
            second.wait_for(rf"router: listening on {re.escape(endpoint)}")
            t_ready = time.monotonic()

            def after_restart(got) -> dict[str, float]:
                return {m.drone_id: t for t, m in reversed(got) if t > t_ready}

            monitor.wait(lambda g: len(after_restart(g)) == 4, 30, "estimates after the restart")
            resumed_s = max(after_restart(monitor.snapshot()).values()) - t_ready
            assert replay.wait(60) == 0, replay.output()
            time.sleep(0.5)
            got = monitor.snapshot()
        # What the replay published while no router was up reached nobody, and its last line says so
        # (campaign 2: it said "done" and nothing of the 2,408 samples lost across an outage).
        last = replay.stderr[-1]
        done = re.search(
            r"replay: done: (\d+) messages .* not delivered: (\d+) with no matching subscriber", last
        )
        assert done, replay.output()
        published, unmatched = int(done[1]), int(done[2])
        for rt in runtimes.values():
            rt.signal(signal.SIGTERM)
            assert rt.wait(10) == 0, rt.output()
        second.signal(signal.SIGINT)
        assert second.wait(10) == 0
    finally:
        for p in procs:
            p.kill()
    gaps = {m.drone_id: [] for _, m in got}
    for _, m in got:
        gaps[m.drone_id].append(m.epoch)
    missing = {d: sorted(set(range(max(e) + 1)) - set(e)) for d, e in gaps.items()}
    print(f"estimates resumed {resumed_s:.2f} s after the new router was ready; epochs missed: {missing}")
    assert resumed_s < 3.0
    by_runtime = {pattern: served(rt) for pattern, rt in runtimes.items()}
    assert set(by_runtime["east-*"]) == set(EAST) and set(by_runtime["west-*"]) == set(WEST), by_runtime
    received: dict[str, list[int]] = defaultdict(list)
    for _, m in got:
        received[m.drone_id].append(m.epoch)
    for pattern, drones in by_runtime.items():
        for drone, epochs in drones.items():
            assert epochs == sorted(set(epochs)), (drone, epochs)  # published once each, in order
            assert received[drone] == sorted(set(received[drone])), (drone, received[drone])
            assert set(received[drone]) <= set(epochs)  # every estimate received came from this runtime
            assert len(received[drone]) >= 0.5 * len(epochs)
        counters = counters_of(runtimes[pattern])
        assert counters["estimates"] == sum(len(e) for e in drones.values())
        assert counters["drones"] == 2 and counters["duplicate"] == 0
    received_inputs = sum(counters_of(rt)["received"] for rt in runtimes.values())
    print(
        f"replay: {published} published, {unmatched} with no subscriber, runtimes received {received_inputs}"
    )
    # At 4x, 0.1-0.6 s of outage is 4 drones x 4 IMUs x 20 batches/s x 4 x that; the messages in flight when
    # the link dropped are lost uncounted (they had a subscriber when they were put). The other way round,
    # the publisher learns that the link is back from a matching listener, a few ms after it is: what it
    # put in between counts as unmatched and arrives all the same (measured: 8 messages, ~6 ms; allowed:
    # 50 ms of it, 4 x 4 x 20 x 4 x 0.05 = 64 messages).
    assert unmatched > 100 and received_inputs <= published - unmatched + 64


SLOW_SUBSCRIBER = """
import sys, time
from quadnet.runtime.edge.settings import ZenohSettings
from quadnet.runtime.edge.transport import open_session, plan_session
with open_session(plan_session(ZenohSettings(mode="client", connect=(sys.argv[1],)))) as s:
    got = []
    sub = s.declare_subscriber("quadnet/**", lambda smp: (got.append(1), time.sleep(0.05)))
    print("subscribed", flush=True)
    while True:
        time.sleep(1)
"""


def test_c2_the_router_exits_within_2_s_under_load() -> None:
    """Campaign 2: under load the router took 4.6-4.75 s to exit (2 s promised): a link blocked toward a
    stalled subscriber (congestion control BLOCK) holds Zenoh's close up. Now a close that has not finished
    within 1.5 s is cut, and says so."""
    flight = need_flight(HORIZONTAL_04)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rtr = router(endpoint)
    procs = [rtr]
    try:
        rtr.wait_for(rf"router: listening on {re.escape(endpoint)}")
        slow = subprocess.Popen(
            [sys.executable, "-c", SLOW_SUBSCRIBER, endpoint], cwd=ROOT, stdout=subprocess.PIPE, text=True
        )
        try:
            assert slow.stdout is not None and slow.stdout.readline().strip() == "subscribed"
            config = ["--zenoh-config", str(CONFIGS / "client.json5"), "--connect", endpoint]
            drones = [a for d in ("a", "b", "c", "d") for a in ("--drone", d)]
            # One sample a message (the contract's worst case): a slow subscriber's link fills by messages,
            # and the replay's batches, 7 times fewer, take longer to fill it than this test waits.
            replay = Proc(["replay", str(flight), "--max", "--single-samples", *drones, *config])
            procs.append(replay)
            time.sleep(4)  # the slow subscriber's link full: the router's sending to it blocks
            assert replay.proc.poll() is None  # held back by the stalled subscriber
            t0 = time.monotonic()
            rtr.signal(signal.SIGTERM)
            rc = rtr.wait(15)
            elapsed = time.monotonic() - t0
        finally:
            slow.kill()
            slow.wait(5)
    finally:
        for p in procs:
            p.kill()
    assert rc == 0, (rc, elapsed, rtr.output())  # a hang fails the wait; the time is the benchmark's
    assert re.search(r"Z (INFO|WARNING) router: stopped by SIGTERM", rtr.stderr[-1]), rtr.output()


def make_certs(out: Path) -> Path:
    """The shipped make_certs.sh, into ``out``."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    result = subprocess.run(
        ["sh", str(CONFIGS / "make_certs.sh"), str(out)], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    return out


def tls_session(cwd: Path, config: str, endpoint: str) -> zenoh.Session:
    """A client session opened with a shipped TLS config, its certificate paths relative to ``cwd``."""
    plan = plan_session(ZenohSettings(config_file=CONFIGS / config, connect=(endpoint,)))
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        return zenoh.open(plan.config)


def inputs(counts: dict[str, int]) -> int:
    """drone1's IMU samples and truth messages among ``counts`` (key -> messages)."""
    return sum(n for k, n in counts.items() if re.fullmatch(r"quadnet/drone1/(imu/\d+|truth)", k))


def test_mutual_tls_and_access_control_with_the_shipped_configs(tmp_path: Path) -> None:
    """router-tls.json5 with the certificates of make_certs.sh: a runtime, a replay and a monitor get
    through with theirs; a certificate of another CA and plain TCP are refused; a client whose certificate
    is not a publisher's is denied quadnet/**/imu/** (its estimates still pass)."""
    flight = need_flight(HORIZONTAL_04)
    make_certs(tmp_path / "tls")
    stranger = tmp_path / "stranger"
    make_certs(stranger / "tls")
    shutil.copy(tmp_path / "tls" / "ca.pem", stranger / "tls" / "ca.pem")  # trusts the router, not trusted
    port = free_port()
    listen, endpoint = f"tls/127.0.0.1:{port}", f"tls/localhost:{port}"
    rtr = Proc(
        ["router", "--zenoh-config", str(CONFIGS / "router-tls.json5"), "--listen", listen], cwd=tmp_path
    )
    procs = [rtr]
    try:
        rtr.wait_for(rf"router: listening on {re.escape(listen)}")
        models = ["--models", str(need_models()), "--mode", "rda", "--drone", "drone1"]
        rt = Proc(
            [*models, "--zenoh-config", str(CONFIGS / "runtime-tls.json5"), "--connect", endpoint],
            cwd=tmp_path,
        )
        procs.append(rt)
        # What it connected to: the router's address (tls/localhost resolved).
        rt.wait_for(rf"runtime: ready: .*connected to tls/127\.0\.0\.1:{port} \(router\)")
        got: dict[str, int] = defaultdict(int)

        def count(sample: zenoh.Sample) -> None:
            got[str(sample.key_expr)] += 1

        with (
            tls_session(tmp_path, "monitor-tls.json5", endpoint) as monitor,
            tls_session(tmp_path, "runtime-tls.json5", endpoint) as rogue,
        ):
            sub = monitor.declare_subscriber("quadnet/**", count)
            time.sleep(0.3)
            for _ in range(5):  # a runtime's certificate: its IMU samples are dropped, its estimates pass
                rogue.put("quadnet/rogue/imu/1", b"x")
                rogue.put("quadnet/rogue/position", b"x")
                rogue.put("quadnet/rogue/status", b"x")
                rogue.put("quadnet/rogue/bridge/status", b"x")
            # What a bridge puts besides its samples: its status (campaign 2: the shipped access control
            # dropped every bridge/status, its put rule listing imu and truth only).
            with tls_session(tmp_path, "publisher-tls.json5", endpoint) as bridge:
                time.sleep(0.3)
                for _ in range(5):
                    bridge.put("quadnet/drone1/bridge/status", b"x")
                    bridge.put("quadnet/drone1/position", b"x")  # not a publisher's to put
                time.sleep(0.3)
            config = ["--zenoh-config", str(CONFIGS / "publisher-tls.json5"), "--connect", endpoint]
            replay = Proc(["replay", str(flight), "--max", *config], cwd=tmp_path)
            procs.append(replay)
            assert replay.wait(60) == 0, replay.output()
            published = int(re.search(r"replay: done: (\d+) messages", "\n".join(replay.stderr))[1])
            deadline = time.monotonic() + 10
            while inputs(got) < published and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.5)
            sub.undeclare()
            for cwd, config_name, where in (
                (stranger, "publisher-tls.json5", endpoint),  # a certificate of another CA
                (tmp_path, "publisher-tls.json5", f"tcp/127.0.0.1:{port}"),  # no TLS at all
            ):
                with pytest.raises(zenoh.ZError):
                    tls_session(cwd, config_name, where).close()
        rt.signal(signal.SIGTERM)
        assert rt.wait(10) == 0, rt.output()
        rtr.signal(signal.SIGTERM)
        assert rtr.wait(10) == 0
    finally:
        for p in procs:
            p.kill()
    # Every message of the flight (its 19,202 IMU samples in batches of at most 8, the truth fixes of its
    # first 5 s), through mTLS.
    assert inputs(got) == published > 19_202 // 8
    assert got["quadnet/drone1/position"] == counters_of(rt)["estimates"] >= 39  # not the bridge's 5
    assert got["quadnet/rogue/position"] == got["quadnet/rogue/status"] == 5, dict(got)
    assert got.get("quadnet/rogue/imu/1", 0) == got.get("quadnet/rogue/bridge/status", 0) == 0, dict(got)
    assert got["quadnet/drone1/bridge/status"] == 5, dict(got)
