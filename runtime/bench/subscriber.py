"""The benchmark's independent subscriber:
``python -m quadnet.runtime.bench.subscriber --connect ENDPOINT --out FILE.json``.

Subscribes ``quadnet/*/position`` in its own process and records, for every estimate, its receive time
(``time.time_ns()``, the same clock the replays stamp ``timestamp_ns`` with) minus its ``window_end_ns``:
the end-to-end epoch latency from the last sample's publish to the estimate's arrival. Prints
``subscriber: ready`` once subscribed and ``subscriber: N estimates`` as they come (the bench waits on
these); writes the records as JSON when stopped (SIGINT/SIGTERM).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh
from google.protobuf.message import DecodeError

from quadnet.contract.messages_pb2 import PositionEstimate
from quadnet.runtime.core.errors import QuadnetError
from quadnet.runtime.core.topics import POSITION_TOPIC, key
from quadnet.runtime.edge.arguments import zenoh_options, zenoh_settings
from quadnet.runtime.edge.process import stop_on_signals
from quadnet.runtime.edge.transport import open_session, plan_session


class EstimateArrivals:
    """Every estimate's arrival: drains the subscriber's FIFO in its own thread, the receive time taken as
    ``recv`` returns, and the latency from its ``window_end_ns``."""

    def __init__(self, subscriber: zenoh.Subscriber) -> None:
        self.records: list[tuple[str, int, int, int]] = []  # drone, epoch, received_ns, latency_ns
        self.malformed = 0
        self._handler = subscriber.handler
        self._lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, name="subscriber-recv", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        msg = PositionEstimate()
        recv = self._handler.recv
        while True:
            try:
                sample = recv()
            except zenoh.ZError:  # undeclared
                return
            received_ns = time.time_ns()
            try:
                msg.ParseFromString(sample.payload.to_bytes())
            except DecodeError:
                self.malformed += 1
                continue
            with self._lock:
                self.records.append((msg.drone_id, msg.epoch, received_ns, received_ns - msg.window_end_ns))

    def dump(self, path: Path) -> None:
        with self._lock:
            records = list(self.records)
        data = {
            "count": len(records),
            "malformed": self.malformed,
            "columns": ["drone", "epoch", "received_ns", "latency_ns"],
            "records": records,
        }
        tmp = path.with_suffix(path.suffix + ".partial")
        tmp.write_text(json.dumps(data), encoding="utf-8")
        tmp.replace(path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m quadnet.runtime.bench.subscriber", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.json")
    parser.add_argument("--drone", default="*", help="drone id or '*' (default)")
    zenoh_options(parser)
    args = parser.parse_args(argv)
    stop = threading.Event()
    try:
        plan = plan_session(zenoh_settings(args))
        with stop_on_signals(stop), open_session(plan) as session:
            sub = session.declare_subscriber(
                key(args.drone, POSITION_TOPIC), zenoh.handlers.FifoChannel(1 << 16)
            )
            arrivals = EstimateArrivals(sub)
            print("subscriber: ready", file=sys.stderr, flush=True)
            shown = 0
            while not stop.wait(0.25):
                if len(arrivals.records) != shown:  # progress, for a benchmark waiting for the last ones
                    shown = len(arrivals.records)
                    print(f"subscriber: {shown} estimates", file=sys.stderr, flush=True)
            sub.undeclare()
            arrivals.thread.join(2.0)
    except QuadnetError as exc:
        print(f"subscriber: error: {exc}", file=sys.stderr, flush=True)
        return 2
    arrivals.dump(args.out)
    print(f"subscriber: {len(arrivals.records)} estimates -> {args.out}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
