"""``--foxglove [HOST:PORT]``: the run's channels served live over Foxglove's WebSocket protocol.

foxglove-sdk (the optional ``view`` extra) runs the server. The worker never waits for it: ``offer``
serializes the message and appends it to a bounded queue, or counts it as dropped when the queue is full (a
slow or stuck viewer); a sender thread hands the queue to the server every ``send_period_s``. The SDK itself
keeps a bounded backlog per client and drops its oldest messages for a client that cannot keep up. The
channels are the recording's (``quadnet.runtime.edge.taps``): ``imu/K``, ``truth``, ``position``, ``status``
and ``foxglove/...``, protobuf with the message's full name as schema; a message's WebSocket log time is the
wall clock at handling, as in a recording.
"""

from __future__ import annotations

import collections
import logging
import sys
import threading
from collections.abc import Sequence
from typing import Any

from google.protobuf.message import Message
from mcap_protobuf.schema import build_file_descriptor_set

from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.ratelimit import RateLimit, route_logger
from quadnet.runtime.edge import logs
from quadnet.runtime.edge.settings import ViewSettings

SERVER_NAME = "quadnet-runtime"
# foxglove-sdk logs each bad frame a viewer sends (Python logging, logger "foxglove.websocket..."): one
# viewer sending garbage wrote 5,611 stderr lines. Its lines go to stderr rate-limited, per logger and level.
SDK_LOGGER = "foxglove"
SDK_LINES = RateLimit(per_s=0.2, burst=5)


class LiveView:
    def __init__(self, settings: ViewSettings, topics: Sequence[tuple[str, type]] = ()) -> None:
        """``topics``: the channels known up front (topic, message type), advertised from the start: a
        channel created while a client is connected is advertised a moment before foxglove-sdk (0.30)
        accepts subscriptions to it, and a client that subscribes at once is told "Unknown channel ID"."""
        try:
            import foxglove
        except ImportError as exc:
            raise QuadnetError(
                "--foxglove needs foxglove-sdk, the runtime's view extra: pip install 'quadnet-mimu[view]'"
            ) from exc
        self._foxglove = foxglove
        self.settings = settings
        self._log_handler = route_logger(SDK_LOGGER, sys.stderr, "runtime: foxglove", SDK_LINES)
        self._log_handler.setFormatter(logs.formatter())  # the service log's format (text or JSON)
        self._suppressed_before = SDK_LINES.suppressed_total
        self._context = foxglove.Context()  # this run's channels only (several runtimes in one process)
        try:
            self._server = foxglove.start_server(
                name=SERVER_NAME,
                host=settings.host,
                port=settings.port,
                context=self._context,
                message_backlog_size=settings.client_backlog_messages,
            )
        except (RuntimeError, OSError) as exc:
            self._unroute_log()
            raise QuadnetError(
                f"--foxglove {settings.host}:{settings.port}: cannot serve there: {exc}"
            ) from exc
        self.port = int(self._server.port)
        host = f"[{settings.host}]" if ":" in settings.host else settings.host
        self.url = f"ws://{host}:{self.port}"
        self._queue: collections.deque[tuple[str, int, bytes, type]] = collections.deque()
        self._channels: dict[str, Any] = {}
        self.offered = 0
        self.dropped = 0  # not queued: the sender was this far behind
        self.sent = 0
        for topic, message_type in topics:
            self._channels[topic] = self._channel(topic, message_type)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._send, name="quadnet-foxglove", daemon=True)
        self._thread.start()

    def offer(self, topic: str, log_time_ns: int, message: Message) -> None:
        """Called by the worker: never blocks (the message is serialized now, it may be reused)."""
        self.offered += 1
        if len(self._queue) >= self.settings.queue_capacity_messages:
            self.dropped += 1
            return
        self._queue.append((topic, log_time_ns, message.SerializeToString(), type(message)))

    def _send(self) -> None:
        queue, period = self._queue, self.settings.send_period_s
        while True:
            stopping = self._stop.wait(period)
            while queue:
                topic, log_time_ns, data, message_type = queue.popleft()
                channel = self._channels.get(topic)
                if channel is None:
                    channel = self._channels[topic] = self._channel(topic, message_type)
                channel.log(data, log_time=log_time_ns)
                self.sent += 1
            if stopping:
                return

    def _channel(self, topic: str, message_type: type) -> Any:
        fox = self._foxglove
        name = message_type.DESCRIPTOR.full_name
        schema = fox.Schema(
            name=name,
            encoding="protobuf",
            data=build_file_descriptor_set(message_type).SerializeToString(deterministic=True),
        )
        return fox.Channel(topic, message_encoding="protobuf", schema=schema, context=self._context)

    def close(self) -> None:
        """Send what is queued, then stop the server."""
        self._stop.set()
        self._thread.join(2.0)
        self._server.stop()
        self._unroute_log()

    def _unroute_log(self) -> None:
        logger = logging.getLogger(SDK_LOGGER)
        logger.removeHandler(self._log_handler)
        logger.propagate = True
        left_out = SDK_LINES.suppressed_total - self._suppressed_before
        if left_out:
            logging.getLogger("runtime.foxglove").warning("%d more of the SDK's lines not shown", left_out)
