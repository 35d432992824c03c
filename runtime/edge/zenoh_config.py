"""The Zenoh session's configuration: the project's safe defaults, a user's json5 file on top, the command
line on top of both.

Safe defaults (kept unless the file sets the key itself): peer mode, multicast scouting off, listening on a
free loopback port when no endpoint is given at all (printed, so that peers can ``--connect`` to it), and
input bounded: a message over ``MAX_MESSAGE_BYTES`` is dropped by Zenoh before it reaches Python, and a
receive batch is at most ``RX_BUFFER_BYTES``, so a queued sample pins at most that much memory. What the
file sets is read with the json5 library (``zenoh.Config`` fills every key with Zenoh's own default, which
hides what the file said). A listen endpoint on port 0 gets a free port here, so that the ready line can
print where the session really listens.
"""

from __future__ import annotations

import json
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import json5
import zenoh

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.edge.settings import ZenohSettings

LOOPBACK = "127.0.0.1"
# Far above any contract message (an ImuSample is about 120 bytes), far below Zenoh's 1 GiB default.
MAX_MESSAGE_BYTES = 64 * 1024
RX_BUFFER_BYTES = 16 * 1024
_SAFE_DEFAULTS: dict[str, Any] = {
    "scouting/multicast/enabled": False,
    "transport/link/rx/max_message_size": MAX_MESSAGE_BYTES,
    "transport/link/rx/buffer_size": RX_BUFFER_BYTES,
}
# What the runtime's receive queue may pin, whatever arrives: a queued sample keeps its receive buffer (a
# batch of RX_BUFFER_BYTES, or a reassembled message up to the session's message limit) alive.
QUEUE_BUDGET_BYTES = 128 << 20
# Room in a message for what is not its payload (key, encoding, headers).
_MESSAGE_OVERHEAD_BYTES = 1024


def inbound_message_bytes(max_payload_bytes: int) -> int:
    """The runtime's Zenoh message limit: its payload limit and room for the rest, never below one receive
    batch (a bigger message is dropped by Zenoh before it is queued: it cannot pin memory)."""
    return max(RX_BUFFER_BYTES, max_payload_bytes + _MESSAGE_OVERHEAD_BYTES)


def queue_capacity(wanted_messages: int, message_bytes: int) -> int:
    """How many samples the receive queue holds within QUEUE_BUDGET_BYTES (``wanted_messages`` at most)."""
    per_sample = max(RX_BUFFER_BYTES, message_bytes)
    return max(64, min(wanted_messages, QUEUE_BUDGET_BYTES // per_sample))


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port free on ``host`` right now (the OS picks it)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class SessionPlan:
    config: zenoh.Config
    mode: str
    listen: tuple[str, ...]  # the endpoints this session listens on (what a peer connects to)
    connect: tuple[str, ...]


def _file_values(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        values = json5.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise QuadnetError(f"zenoh config {path} is not readable json5 ({exc})") from exc
    if not isinstance(values, dict):
        raise QuadnetError(f"zenoh config {path} is not a json5 object")
    return values


def _lookup(values: dict[str, Any], key: str) -> Any:
    node: Any = values
    for part in key.split("/"):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _endpoints(value: Any, mode: str) -> tuple[str, ...]:
    """A config file's endpoints: a list, or a per-mode object {"peer": [...], "router": [...]}."""
    if isinstance(value, dict):
        value = value.get(mode, [])
    return tuple(str(e) for e in value) if isinstance(value, list) else ()


def _with_real_port(endpoint: str) -> str:
    """``tcp/HOST:0`` with a free port of HOST instead of 0 (other endpoints as they are)."""
    proto, sep, rest = endpoint.partition("/")
    host, colon, port = rest.split("#")[0].rpartition(":")
    if not (sep and colon and port == "0" and proto in ("tcp", "tls", "udp", "quic")):
        return endpoint
    bare = host.strip("[]")
    real = free_port("::" if bare in ("::", "") else "0.0.0.0" if bare == "0.0.0.0" else bare)
    return endpoint.replace(f"{host}:0", f"{host}:{real}", 1)


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise QuadnetError(f"zenoh config {key}={value!r} rejected: {exc}") from exc


def plan_session(settings: ZenohSettings) -> SessionPlan:
    values = _file_values(settings.config_file)
    try:
        config = zenoh.Config.from_file(str(settings.config_file)) if settings.config_file else zenoh.Config()
    except zenoh.ZError as exc:
        raise QuadnetError(f"zenoh config {settings.config_file} is invalid: {exc}") from exc
    defaults = dict(_SAFE_DEFAULTS)
    if settings.max_message_bytes is not None:
        defaults["transport/link/rx/max_message_size"] = settings.max_message_bytes
    for key, value in defaults.items():
        if _lookup(values, key) is None:
            _insert(config, key, value)
    mode = settings.mode or str(values.get("mode") or "peer")
    if mode == "client" and not (settings.connect or _lookup(values, "connect/endpoints")):
        raise QuadnetError(
            "zenoh client mode needs --connect ENDPOINT (a router) or a config file that has one"
        )
    _insert(config, "mode", mode)
    connect = settings.connect or _endpoints(_lookup(values, "connect/endpoints"), mode)
    listen = settings.listen or _endpoints(_lookup(values, "listen/endpoints"), mode)
    if not listen and not connect and settings.listen_when_alone and mode == "peer":
        listen = (f"tcp/{LOOPBACK}:0",)
    listen = tuple(_with_real_port(e) for e in listen)
    if listen or _lookup(values, "listen/endpoints") is None:
        _insert(config, "listen/endpoints", list(listen))
    if connect or _lookup(values, "connect/endpoints") is None:
        _insert(config, "connect/endpoints", list(connect))
    return SessionPlan(config, mode, tuple(listen), tuple(connect))
