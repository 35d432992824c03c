"""The hostile loads of ``runtime bench`` and ``python -m quadnet.runtime.bench.memory``:
``python -m quadnet.runtime.bench.flood --connect ENDPOINT ...``.

Default (the bench's): from ``--start-at`` on, for ``--duration-s``: one valid-looking ImuSample from each of
``--foreign-drones`` drone ids (new ids a runtime must not let grow its state), then a steady
``--malformed-per-s`` of payloads that do not parse and of oversized ones on the ``--victim`` drone's own
keys (which its decoder must drop while it keeps estimating).

``--valid-drones N``: instead, valid samples of four IMUs for each of N drones, clocks advancing at 120 Hz,
as fast as Zenoh takes them, for ``--duration-s`` (padded to ``--payload-bytes`` with an unknown field,
which a parser keeps and the runtime accepts when its ``--max-payload-bytes`` allows). ``--truth-fixes N``:
N valid truth fixes on the victim's key, 10 ms apart on the IMU clock, and no IMU sample at all.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import zenoh

from quadnet.contract.messages_pb2 import GroundTruth, ImuSample, Vector3
from quadnet.runtime.core.topics import key
from quadnet.runtime.edge.arguments import zenoh_options, zenoh_settings
from quadnet.runtime.edge.transport import open_session, plan_session


def _padding(total_bytes: int, payload: bytes) -> bytes:
    """An unknown length-delimited field (number 99) that brings ``payload`` to ``total_bytes``."""
    need = total_bytes - len(payload) - 4
    if need <= 0:
        return b""
    length = bytearray()
    n = need
    while True:
        byte, n = n & 0x7F, n >> 7
        length.append(byte | (0x80 if n else 0))
        if not n:
            break
    return b"\x9a\x06" + bytes(length) + b"x" * need


def valid_flood(
    session: zenoh.Session, drones: int, duration_s: float, payload_bytes: int, first: int = 0
) -> int:
    msg = ImuSample(acc=Vector3(x=0.1, y=-0.2, z=9.8), gyr=Vector3(x=1.0, y=2.0, z=-3.0))
    ids = [f"v{d:04d}" for d in range(first, first + drones)]
    keys = [[key(i, f"imu/{k}") for k in range(1, 5)] for i in ids]
    pad = _padding(payload_bytes, msg.SerializeToString()) if payload_bytes else b""
    sent, tick = 0, 0
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        msg.sensor_time_us = (1_000_000 + tick * 8333) % (1 << 32)
        msg.timestamp_ns = time.time_ns()
        for d in range(drones):
            msg.drone_id = ids[d]
            for k in range(4):
                msg.imu_id = k + 1
                session.put(keys[d][k], msg.SerializeToString() + pad)
                sent += 1
        tick += 1
    return sent


def truth_flood(session: zenoh.Session, victim: str, fixes: int) -> int:
    fix = GroundTruth(timestamp_ns=1, north_m=1.0, east_m=2.0, down_m=-3.0)
    k = key(victim, "truth")
    for j in range(fixes):
        fix.sensor_time_us = (j * 10_000) % (1 << 32)
        session.put(k, fix.SerializeToString())
    return fixes


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m quadnet.runtime.bench.flood", description=__doc__)
    parser.add_argument("--foreign-drones", type=int, default=10_000)
    parser.add_argument("--malformed-per-s", type=float, default=2000.0)
    parser.add_argument("--duration-s", type=float, default=30.0)
    parser.add_argument("--start-at", type=float, default=0.0, metavar="UNIX_S")
    parser.add_argument("--victim", default="d000", help="the drone whose keys get the malformed payloads")
    parser.add_argument("--valid-drones", type=int, default=0, metavar="N")
    parser.add_argument("--first-drone", type=int, default=0, metavar="K", help="--valid-drones: ids from vK")
    parser.add_argument("--payload-bytes", type=int, default=0, metavar="B")
    parser.add_argument("--truth-fixes", type=int, default=0, metavar="N")
    zenoh_options(parser)
    args = parser.parse_args(argv)
    sent = 0
    with open_session(plan_session(zenoh_settings(args))) as session:
        time.sleep(max(0.0, args.start_at - time.time()))
        print("flood: started", file=sys.stderr, flush=True)
        if args.valid_drones:
            sent = valid_flood(
                session, args.valid_drones, args.duration_s, args.payload_bytes, args.first_drone
            )
        elif args.truth_fixes:
            sent = truth_flood(session, args.victim, args.truth_fixes)
        else:
            one = ImuSample(imu_id=1, sensor_time_us=1, acc=Vector3(z=9.8), gyr=Vector3())
            for j in range(args.foreign_drones):
                one.drone_id = f"foreign{j}"
                session.put(key(one.drone_id, "imu/1"), one.SerializeToString())
                sent += 1
            garbage, oversized = b"\xff" * 40, b"\x0a\xff\x0f" + b"x" * 4000
            end = time.monotonic() + args.duration_s
            period = 1.0 / max(args.malformed_per_s, 1e-3)
            next_t = time.monotonic()
            while time.monotonic() < end:
                session.put(key(args.victim, "imu/1"), garbage if sent % 2 else oversized)
                sent += 1
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
    print(f"flood: done: {sent} messages", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
