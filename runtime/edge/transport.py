"""The Zenoh adapter: session configuration, protobuf publishers, and the subscriber the worker drains.

The configuration is ``quadnet.runtime.edge.zenoh_config``'s (safe defaults, a json5 file, the command line).
Sessions are only opened with ``with open_session(...)``, so they close on every exit path (an unclosed
session keeps the process alive).
"""

from __future__ import annotations

import collections
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import zenoh

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.topics import ENCODING, schema_name
from quadnet.runtime.edge.zenoh_config import LOOPBACK, SessionPlan, free_port, plan_session

__all__ = ["LOOPBACK", "Inbound", "KeyPut", "SessionPlan", "free_port", "open_session", "plan_session"]
# A client retries its router this often while it waits for it.
ROUTER_RETRY_S = 0.5
# Zenoh's own threads on a small box: the socket accepting runtime handed over to the receive runtime,
# which gets one worker thread (zenoh-runtime's documented ZENOH_RUNTIME; defaults: 2 receive threads and
# a separate acceptor thread handing every message across), measured on 2 cores: about a quarter less
# Zenoh CPU per sample at real time. Sending stays on its own runtime: a receive thread can block on the
# runtime's full FIFO (back-pressure), and sending must go on meanwhile (all on one thread, the worker's
# estimates and Zenoh's receiving wait for each other: measured, a 100-drone fleet stalled for seconds).
# A ZENOH_RUNTIME set by the user wins; Zenoh reads it once, when the process opens its first session.
ZENOH_RUNTIME_TUNED = "(acc: (handover: rx), rx: (worker_threads: 1))"


@contextmanager
def open_session(
    plan: SessionPlan, stop: threading.Event | None = None, say: Callable[[str], None] | None = None
) -> Iterator[zenoh.Session]:
    """The session, closed on every exit path. A client whose router is not up yet waits for it (saying so
    once through ``say``) until ``stop`` is set; a peer fails at once with what it could not open."""
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME_TUNED)
    where = ", ".join(plan.listen + plan.connect) or "the configured endpoints"
    waited = False
    while True:
        try:
            session = zenoh.open(plan.config)
            break
        except zenoh.ZError as exc:
            if plan.mode != "client" or stop is None:
                raise QuadnetError(f"cannot open the zenoh session on {where}: {exc}") from exc
            if not waited and say is not None:
                say(f"waiting for router {', '.join(plan.connect) or where}")
            waited = True
            if stop.wait(ROUTER_RETRY_S):
                raise QuadnetError(f"stopped while waiting for router {where}") from exc
    with session:
        yield session


def connected_to(session: zenoh.Session) -> tuple[str, ...]:
    """The far ends of the session's links (a client's router, a peer's peers)."""
    return tuple(sorted({str(link.dst) for link in session.info.links()}))


def encoding_of(message_type: type) -> zenoh.Encoding:
    """``application/protobuf`` with the message's full name as schema."""
    return zenoh.Encoding(ENCODING).with_schema(schema_name(message_type))


def proto_publisher(
    session: zenoh.Session, key_expr: str, message_type: type, express: bool = False
) -> zenoh.Publisher:
    """Reliable, blocking under congestion (a replay must not lose samples)."""
    return session.declare_publisher(
        key_expr,
        encoding=encoding_of(message_type),
        congestion_control=zenoh.CongestionControl.BLOCK,
        express=express,
    )


class KeyPut:
    """Puts on one key without declaring it, with a publisher's settings (reliable, BLOCK).

    For what the runtime publishes inside the key space it subscribes to: a declared publisher or key
    expression there makes Zenoh match every incoming sample against it (measured on 2 cores: 6 -> 20 us
    of Zenoh CPU per received sample with 50 drones' position publishers declared), plain puts do not.
    ``remote_only``: not delivered to this session's own subscribers."""

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        message_type: type,
        express: bool = False,
        remote_only: bool = False,
    ) -> None:
        self.session = session
        self.key_expr = key_expr
        self.encoding = encoding_of(message_type)
        self.express = express
        self.destination = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY

    def put(self, payload: bytes) -> None:
        self.session.put(
            self.key_expr,
            payload,
            encoding=self.encoding,
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=self.express,
            allowed_destination=self.destination,
        )


class Inbound:
    """A subscriber whose samples wait in a Zenoh FIFO channel until the worker thread drains them.

    The channel lives on the Rust side: a sample costs no Python call, no GIL and no thread hand-off
    until the worker takes it, in batches (``recv`` blocks with the GIL released, ``try_recv`` drains).
    Nothing is dropped: a full channel holds Zenoh's reader back, which with reliable transport and
    CongestionControl.BLOCK slows the publishers instead of losing samples (zenoh-python's callback
    subscriber, the old path, sat behind the same kind of FIFO, 256 deep).

    ``control`` hands the worker a command after every sample already queued: the command goes into a
    deque, and a session-local wake-up sample carrying this process's random token follows the samples
    through the same channel (a remote sample on the key cannot fake it: it lacks the token).
    """

    def __init__(self, session: zenoh.Session, key_expr: str, wake_key: str, capacity: int) -> None:
        self.session = session
        self.wake_key = wake_key
        self.token = os.urandom(16)
        self.commands: collections.deque[str] = collections.deque()
        # allowed_origin ANY: the wake-up samples are this session's own; its estimates are not (their
        # publishers send to remote subscribers only).
        self.subscriber = session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity))
        self.handler = self.subscriber.handler

    def control(self, command: str) -> None:
        """A command for the worker, after every sample already queued (may wait for room in the FIFO)."""
        self.commands.append(command)
        self.session.put(self.wake_key, self.token, allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def close(self) -> None:
        """No more samples; the worker's ``recv`` ends (ZError) once the channel is drained."""
        self.subscriber.undeclare()
