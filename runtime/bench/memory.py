"""The runtime's memory under floods: ``python -m quadnet.runtime.bench.memory [--quick] [--only NAME] [--out
FILE]``.

Each scenario starts a runtime process (``--drone '*'`` on loopback), waits for its ready line, runs the flood
publishers (``quadnet.runtime.bench.flood``, processes of their own), then stops the runtime and reads its
peak RSS (the kernel's ``VmHWM``: the high-water mark, nothing sampled and missed) and its diagnostics. The
README's memory bound is the largest peak printed here.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from quadnet.runtime.edge.diagnostics import read_record
from quadnet.runtime.edge.zenoh_config import free_port


@dataclass(frozen=True)
class Scenario:
    name: str
    what: str
    floods: list[list[str]]  # each a flood process's arguments
    runtime_args: list[str] = field(default_factory=list)
    settle_s: float = 2.0  # after the floods, before the stop


def _valid(publishers: int, drones: int, seconds: float, payload_bytes: int = 0) -> list[list[str]]:
    """``publishers`` flood processes, ``drones`` drone ids each (distinct), valid samples of 4 IMUs."""
    return [
        [
            *("--valid-drones", f"{drones}", "--first-drone", f"{drones * k}"),
            *("--duration-s", f"{seconds}", "--payload-bytes", f"{payload_bytes}"),
        ]
        for k in range(publishers)
    ]


def scenarios(quick: bool) -> list[Scenario]:
    s = 3.0 if quick else 20.0
    return [
        Scenario("idle", "a fleet runtime with nothing arriving", []),
        Scenario(
            "valid-128",
            f"128 drones x 4 IMUs of valid samples, as fast as 4 publishers go, {s:g} s",
            _valid(4, 32, s),
        ),
        Scenario(
            "valid-1000",
            f"1000 drone ids x 4 IMUs of valid samples (128 served), 2 publishers, {s:g} s",
            _valid(2, 500, s),
        ),
        Scenario(
            "truth",
            f"{int(9e4 * s):,} valid truth fixes on one drone before any IMU sample",
            [["--truth-fixes", f"{int(9e4 * s)}", "--victim", "t1"]],
        ),
        Scenario(
            "payload-60k",
            f"60 KB valid samples of 128 drones, --max-payload-bytes 65536, 4 publishers, {s:g} s",
            _valid(4, 32, s, 60_000),
            ["--max-payload-bytes", "65536"],
        ),
        Scenario(
            "oversize-60k",
            f"60 KB samples of 128 drones at the default --max-payload-bytes, 4 publishers, {s:g} s",
            _valid(4, 32, s, 60_000),
        ),
        Scenario(
            "hostile",
            f"10,000 foreign ids then 2000 malformed or oversized payloads/s, {s:g} s",
            [["--foreign-drones", "10000", "--duration-s", f"{s}"]],
        ),
    ]


def _status_kb(pid: int, key: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return 0


def run_scenario(sc: Scenario, models: Path, workdir: Path) -> dict:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    diag = workdir / f"{sc.name}.json"
    rt_args = ["--models", str(models), "--drone", "*", "--quiet", "--listen", endpoint, "--diagnostics"]
    rt = subprocess.Popen(
        [sys.executable, "-m", "quadnet.runtime.cli", *rt_args, str(diag), *sc.runtime_args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert rt.stderr is not None
    for line in rt.stderr:
        if "runtime: ready" in line:
            break
    else:
        raise SystemExit(f"memory: the runtime did not start: {rt.wait()}")
    floods = [
        subprocess.Popen(
            [sys.executable, "-m", "quadnet.runtime.bench.flood", *args, "--connect", endpoint],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for args in sc.floods
    ]
    t0 = time.monotonic()
    for f in floods:
        f.wait()
    flood_s = time.monotonic() - t0
    time.sleep(sc.settle_s)
    peak_mb = _status_kb(rt.pid, "VmHWM") / 1024
    rss_mb = _status_kb(rt.pid, "VmRSS") / 1024
    rt.send_signal(signal.SIGINT)
    rest = rt.communicate(timeout=30)[1]
    rec = read_record(diag)
    counters = rec["counters"]
    return {
        "name": sc.name,
        "what": sc.what,
        "peak_rss_mb": round(peak_mb, 1),
        "rss_at_end_mb": round(rss_mb, 1),
        "flood_s": round(flood_s, 1),
        "received": rec["received"],
        "imu_samples": counters["imu_samples"],
        "truth_samples": counters["truth_samples"],
        "truth_excess": counters.get("truth_excess", 0),
        "dropped": sum(rec["dropped"].values()),
        "drones": rec["drones"],
        "fleet": rec["fleet"],
        "exit": rt.returncode,
        "errors": [line for line in rest.splitlines() if "error" in line.lower()],
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m quadnet.runtime.bench.memory", description=__doc__)
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--quick", action="store_true", help="3 s floods instead of 20 s")
    parser.add_argument("--only", action="append", metavar="NAME", help="run only these scenarios")
    parser.add_argument("--out", type=Path, metavar="FILE.json", help="also write the results here")
    args = parser.parse_args(argv)
    chosen = [s for s in scenarios(args.quick) if not args.only or s.name in args.only]
    results = []
    with tempfile.TemporaryDirectory(prefix="quadnet-memory-") as tmp:
        for sc in chosen:
            r = run_scenario(sc, args.models, Path(tmp))
            results.append(r)
            print(
                f"{r['name']:<12} peak RSS {r['peak_rss_mb']:7.1f} MB (at end {r['rss_at_end_mb']:6.1f}), "
                f"{r['received']:>9,} received in {r['flood_s']:5.1f} s, {r['drones']} drones, "
                f"exit {r['exit']}: {r['what']}",
                flush=True,
            )
    worst = max(results, key=lambda r: r["peak_rss_mb"])
    print(f"largest peak: {worst['peak_rss_mb']:.1f} MB ({worst['name']})")
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=1) + "\n")
    return 0 if all(r["exit"] == 0 and not r["errors"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
