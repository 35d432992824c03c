"""``runtime --foxglove``: a WebSocket client speaking Foxglove's protocol (the ``websockets`` package)
connects to a real runtime during a replay, gets the server info and the advertised channels, subscribes,
and decodes the position messages it is sent; the view's errors are one line each."""

from __future__ import annotations

import asyncio
import base64
import json
import re
import socket
import struct
import time
from pathlib import Path

import pytest
from _runtime_support import HORIZONTAL_04, Proc, need_flight, need_models

from quadnet.runtime.core.frames import ned_to_enu
from quadnet.runtime.edge.zenoh_config import free_port
from quadnet.runtime.flightlog import iter_messages

websockets = pytest.importorskip("websockets", reason="the dev extra's websockets client")
pytest.importorskip("foxglove", reason="foxglove-sdk, the view extra")

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # the SDK's, and the older ws-protocol's
WANTED = ("position", "foxglove/estimate_pose")


def message_class(channel: dict) -> type:
    """The protobuf class of an advertised channel, from its schema (base64 FileDescriptorSet)."""
    from google.protobuf.descriptor_pb2 import FileDescriptorSet
    from google.protobuf.descriptor_pool import DescriptorPool
    from google.protobuf.message_factory import GetMessageClass

    pool = DescriptorPool()
    for file in FileDescriptorSet.FromString(base64.b64decode(channel["schema"])).file:
        pool.Add(file)
    return GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def watch(url: str, deadline_s: float) -> dict:
    """Connect as soon as the server is up, subscribe to WANTED once advertised, collect until the
    runtime closes the connection (its run ended) or the deadline."""
    deadline = time.monotonic() + deadline_s
    while True:
        try:
            ws = await websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=5)
            break
        except (OSError, websockets.exceptions.InvalidHandshake):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.02)
    got: dict = {
        "subprotocol": ws.subprotocol,
        "ops": [],
        "channels": {},
        "messages": {t: [] for t in WANTED},
    }
    subscribed: dict[int, tuple[str, type, int]] = {}  # subscription id -> topic, class, channel id
    try:
        while time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.monotonic()))
            except (websockets.exceptions.ConnectionClosed, TimeoutError):
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                got["ops"].append(op["op"])
                if op["op"] == "serverInfo":
                    got["server_info"] = op
                elif op["op"] == "status" and op["message"].startswith("Unknown channel ID: "):
                    # foxglove-sdk 0.30 advertises a channel created while a client is connected a moment
                    # before it accepts subscriptions to it (the runtime creates its channels up front, so
                    # this is for any created later): subscribe again, as a client has to.
                    channel_id = int(op["message"].rsplit(" ", 1)[1])
                    retry = [
                        {"id": i, "channelId": c} for i, (_, _, c) in subscribed.items() if c == channel_id
                    ]
                    await asyncio.sleep(0.02)
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": retry}))
                    got["resubscribed"] = got.get("resubscribed", 0) + 1
                elif op["op"] == "advertise":
                    got.setdefault("first_advertise", [c["topic"] for c in op["channels"]])
                    for channel in op["channels"]:
                        got["channels"][channel["topic"]] = channel
                    new = [
                        t
                        for t in WANTED
                        if t in got["channels"] and t not in {s[0] for s in subscribed.values()}
                    ]
                    subs = []
                    for topic in new:
                        sub_id, channel = len(subscribed) + 1, got["channels"][topic]
                        subscribed[sub_id] = (topic, message_class(channel), channel["id"])
                        subs.append({"id": sub_id, "channelId": channel["id"]})
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            opcode, sub_id, log_time_ns = struct.unpack_from("<BIQ", frame, 0)  # MessageData header
            assert opcode == 0x01, opcode
            topic, cls, _ = subscribed[sub_id]
            got["messages"][topic].append((log_time_ns, cls.FromString(frame[13:])))
    finally:
        await ws.close()
    return got


def test_a_websocket_client_sees_a_replay_live(tmp_path: Path) -> None:
    port = free_port()
    recording = tmp_path / "viewed.mcap"
    flight = need_flight(HORIZONTAL_04)
    args = ["--models", str(need_models()), "--mode", "rda", "--replay", str(flight), "--max", "--quiet"]
    rt = Proc([*args, "--foxglove", f"127.0.0.1:{port}", "--record", str(recording)])
    try:
        got = asyncio.run(watch(f"ws://127.0.0.1:{port}", deadline_s=60))
        assert rt.wait(30) == 0, rt.output()
    finally:
        rt.kill()
    assert got["subprotocol"] == "foxglove.sdk.v1"
    assert got["ops"][0] == "serverInfo" and got["server_info"]["name"] == "quadnet-runtime"
    # every channel of the run advertised at once, before its first message (no subscription race)
    assert got["ops"][1] == "advertise" and {"imu/1", "position", "foxglove/estimate_pose"} <= set(
        got["first_advertise"]
    )
    channels = got["channels"]
    for topic in ("imu/1", "imu/4", "truth", "position", "foxglove/truth_pose", "foxglove/frames"):
        assert topic in channels, sorted(channels)
        assert channels[topic]["encoding"] == "protobuf" and channels[topic]["schemaEncoding"] == "protobuf"
    assert channels["position"]["schemaName"] == "quadnet.v1.PositionEstimate"
    assert channels["foxglove/estimate_pose"]["schemaName"] == "foxglove.PoseInFrame"
    # What the client decoded is what the runtime recorded (same run), epoch for epoch.
    recorded = {m.message.epoch: m for m in iter_messages(recording, ["position"])}
    live = got["messages"]["position"]
    assert len(live) >= 20, (len(live), got.get("resubscribed"), rt.output())
    epochs = [m.epoch for _, m in live]
    assert epochs == sorted(set(epochs)) and epochs[-1] == max(recorded)
    for log_time_ns, m in live:
        r = recorded[m.epoch]
        same = m.SerializeToString(deterministic=True) == r.message.SerializeToString(deterministic=True)
        assert same and log_time_ns == r.log_time_ns, (m, r)
    poses = got["messages"]["foxglove/estimate_pose"]
    assert len(poses) >= 10
    by_time = {log_ns: m for log_ns, m in live}
    for log_ns, pose in poses:
        if log_ns in by_time:
            m = by_time[log_ns]
            p = pose.pose.position
            assert (p.x, p.y, p.z) == pytest.approx(ned_to_enu(m.north_m, m.east_m, m.down_m))
    assert any("foxglove on ws://127.0.0.1:" in line for line in rt.stderr)
    assert any("messages sent to the view, 0 dropped" in line for line in rt.stderr), rt.stderr


def one_error_line(rt: Proc) -> str:
    assert rt.wait(60) == 2, rt.output()
    lines = [line for line in rt.stderr if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("runtime: error: "), rt.output()
    return lines[0]


def test_without_the_view_extra_foxglove_is_one_clear_error_line(tmp_path: Path) -> None:
    """foxglove-sdk missing (a package of that name that fails to import, first on the path)."""
    shadow = tmp_path / "shadow" / "foxglove"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('No module named foxglove')\n")
    args = ["--models", str(need_models()), "--replay", str(need_flight(HORIZONTAL_04)), "--max"]
    rt = Proc([*args, "--foxglove", "127.0.0.1:0"], env={"PYTHONPATH": str(tmp_path / "shadow")})
    assert "pip install 'quadnet-mimu[view]'" in one_error_line(rt)


def test_a_busy_port_is_one_clear_error_line() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        args = ["--models", str(need_models()), "--replay", str(need_flight(HORIZONTAL_04)), "--max"]
        line = one_error_line(Proc([*args, "--foxglove", f"127.0.0.1:{port}"]))
    assert f"--foxglove 127.0.0.1:{port}: cannot serve there" in line


def test_a_slow_view_never_holds_the_worker_up() -> None:
    """The worker's ``offer`` only queues: with the sender asleep, what does not fit is dropped and
    counted at once; what was queued is sent at close."""
    from quadnet.contract.messages_pb2 import PositionEstimate
    from quadnet.runtime.edge.live_view import LiveView
    from quadnet.runtime.edge.settings import ViewSettings

    view = LiveView(ViewSettings(port=0, queue_capacity_messages=10, send_period_s=1.0))
    try:
        t0 = time.perf_counter()
        for epoch in range(100):
            view.offer("position", time.time_ns(), PositionEstimate(epoch=epoch))
        elapsed_s = time.perf_counter() - t0
    finally:
        view.close()
    # Never blocking is what the counts say: the queue kept 10, the other 90 were dropped at once.
    assert view.offered == 100 and view.dropped == 90 and view.sent == 10, elapsed_s


def test_a_viewer_sending_garbage_is_a_few_lines_on_stderr() -> None:
    """Campaign 2: one viewer sending garbage wrote 5,611 stderr lines (foxglove-sdk logs each bad frame).
    Now its lines are rate-limited (a few, then one every 5 s saying how many were left out), the run goes
    on, and a real viewer still gets its messages."""
    port = free_port()
    flight = need_flight(HORIZONTAL_04)
    args = ["--models", str(need_models()), "--replay", str(flight), "--speed", "4", "--quiet"]
    rt = Proc([*args, "--foxglove", f"127.0.0.1:{port}"])

    async def garbage() -> None:
        deadline = time.monotonic() + 30
        while True:
            try:
                ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS)
                break
            except (OSError, websockets.exceptions.InvalidHandshake):
                assert time.monotonic() < deadline
                await asyncio.sleep(0.05)
        async with ws:
            for _ in range(2000):
                await ws.send(b"\xff\x00garbage")
                await ws.send('{"op": "nonsense"}')
            await asyncio.sleep(0.5)

    async def both() -> dict:
        return (await asyncio.gather(garbage(), watch(f"ws://127.0.0.1:{port}", deadline_s=40)))[1]

    try:
        got = asyncio.run(both())
        assert rt.wait(60) == 0, rt.output()
    finally:
        rt.kill()
    sdk = [line for line in rt.stderr if "Invalid message" in line]
    assert 2 <= len(sdk) <= 20 and all(re.search(r"Z \w+ foxglove[.\w]*: ", line) for line in sdk), sdk
    assert len(got["messages"]["position"]) >= 30
    assert "Traceback" not in "\n".join(rt.output())
