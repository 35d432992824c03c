"""The navigation filter in the running runtime, through its entry points: `runtime --replay --gnss-window`
(the demo: source switching from gnss to dead_reckoning, the summary's outage and fixes lines), `runtime
replay --gnss-outage` into a runtime process over loopback Zenoh (the fixes back after an outage: one
re-anchor), and the offline evaluation path (``capture_log`` + ``navigate``) against the plain offline run
for every protocol. Real flights, real models."""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys

import pytest
from _runtime_support import HORIZONTAL_04, POSITION_TOL_M, ROOT, Proc, need_flight, need_models
from test_runtime_zenoh import endpoint, positions_listener, runtime_args

from quadnet.runtime.core.protocols import PROTOCOLS, GnssPlan, protocol_plan
from quadnet.runtime.core.scoring import MIN_OUTAGE_S
from quadnet.runtime.edge.runner import capture_log, navigate, run_log_detailed, summarize
from quadnet.runtime.edge.transport import free_port

OUTAGE = re.compile(
    r"^  outage  from ([\d.]+) s to ([\d.]+) s: ([\d.]+) m flown, error at its end ([\d.]+) m "
    r"\(([\d.]+)% of the outage's path\), 1-sigma ([\d.]+) m$"
)
FIXES = re.compile(r"^  fixes  fused (\d+), rejected (\d+)$")


def test_the_demo_switches_from_gnss_to_dead_reckoning_and_reports_the_outage() -> None:
    """`runtime --replay LOG --gnss-window 20` (make demo): the epoch lines say gnss, then dead_reckoning
    once the fixes have stopped; the summary adds the outage's line and the fixes' line, as the offline run
    with the same plan has them."""
    models, log = need_models(), need_flight(HORIZONTAL_04)
    proc = Proc(
        ["--models", str(models), "--mode", "rda", "--replay", str(log), "--max", "--gnss-window", "20"]
    )
    assert proc.wait(60) == 0, proc.output()
    sources = [line.split()[-2] for line in proc.stdout if line.startswith("epoch")]
    switch = sources.index("dead_reckoning")
    assert (
        19 <= switch <= 21
        and set(sources[:switch]) == {"gnss"}
        and set(sources[switch:]) == {"dead_reckoning"}
    )
    offline = summarize(log, run_log_detailed(log, models, "rda", gnss=GnssPlan(window_s=20.0)))
    (outage,) = offline.outages
    got = [OUTAGE.match(line) for line in proc.stdout]
    (line,) = [m for m in got if m]
    start, end, flown, error, pct, sigma = (float(v) for v in line.groups())
    assert (start, end, flown) == pytest.approx((outage.from_s, outage.to_s, outage.flown_m), abs=0.06)
    assert (error, pct, sigma) == pytest.approx((outage.error_m, outage.error_pct, outage.sigma_m), abs=0.06)
    assert 19.5 < start < 20.5 and end == pytest.approx(40.0, abs=0.1) and end - start >= MIN_OUTAGE_S
    (fixes,) = [m for m in (FIXES.match(line) for line in proc.stdout) if m]
    assert (
        (int(fixes.group(1)), int(fixes.group(2)))
        == (offline.fixes_fused, offline.fixes_rejected)
        == (200, 0)
    )


def test_an_outage_from_a_replay_process_ends_in_one_re_anchor() -> None:
    """`runtime replay LOG --gnss-outage 10:25` -> a runtime process -> this subscriber: the estimates say
    gnss, dead_reckoning from about 11.5 s, gnss again from 25 s with reset_counter 1 and every fix after it
    fused; the positions are the offline run's with the same plan."""
    flight = need_flight(HORIZONTAL_04)
    plan = GnssPlan(outages=((10.0, 25.0),))
    ref = run_log_detailed(flight, need_models(), "rda", gnss=plan).estimates
    port = free_port()
    with positions_listener() as positions:
        rt = Proc(runtime_args("rda", port, positions.port))
        try:
            rt.wait_for("runtime: ready")
            replay = Proc(
                ["replay", str(flight), "--max", "--gnss-outage", "10:25", "--connect", endpoint(port)]
            )
            assert replay.wait(60) == 0, replay.output()
            got = positions.wait_count(len(ref), idle_s=0.3)
            rt.signal(signal.SIGINT)
            assert rt.wait(10) == 0, rt.output()
        finally:
            rt.kill()
    assert [m.epoch for m in got] == [e.epoch for e in ref]
    sources = [m.source for m in got]
    back = sources.index("gnss", sources.index("dead_reckoning"))
    assert (
        set(sources[:10]) == {"gnss"}
        and set(sources[12:back]) == {"dead_reckoning"}
        and set(sources[back:]) == {"gnss"}
    )
    assert 24 <= back <= 26 and [m.reset_counter for m in got[back - 1 : back + 1]] == [0, 1]
    assert got[-1].reset_counter == 1 and got[-1].gnss_rejected == 0 and got[back - 1].gnss_age_s > 10
    for m, e in zip(got, ref, strict=True):
        assert (m.north_m, m.east_m, m.down_m) == pytest.approx(
            (e.north_m, e.east_m, e.down_m), abs=POSITION_TOL_M
        )
        assert (m.source, m.reset_counter, m.gnss_rejected) == (e.source, e.reset_counter, e.gnss_rejected)
        assert m.HasField("gnss_age_s") and math.isfinite(m.scale) and m.position_sigma_m.x > 0


@pytest.mark.parametrize("name", PROTOCOLS)
def test_the_evaluations_path_is_the_runtimes(name: str) -> None:
    """The protocol tables run a flight once through the tracker and models and then each protocol's fixes
    through fresh navigators (``capture_log``, ``navigate``): the very estimates of the offline runner fed
    that protocol's fixes."""
    log, models = need_flight(HORIZONTAL_04), need_models()
    plan = protocol_plan(name, 40.0)
    a = navigate(capture_log(log, models, "rda"), plan).estimates
    b = run_log_detailed(log, models, "rda", gnss=plan).estimates
    assert len(a) == len(b) == 40
    for x, y in zip(a, b, strict=True):
        assert x == y


def test_the_gnss_options_need_a_replay_and_sane_values() -> None:
    def runtime(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "quadnet.runtime.cli", "--models", str(need_models()), *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )

    for args, message in (
        (["--gnss-window", "20"], "--gnss-window and --gnss-outage choose a replay's fixes"),
        (["--replay", str(HORIZONTAL_04), "--gnss-outage", "30:20"], "--gnss-outage 30.0:20.0"),
        (["--replay", str(HORIZONTAL_04), "--gnss-outage", "x"], "--gnss-outage 'x': give START:END"),
        (["--replay", str(HORIZONTAL_04), "--gnss-window", "soon"], "--gnss-window 'soon'"),
    ):
        result = runtime(*args)
        assert result.returncode == 2, result.stderr
        (line,) = result.stderr.strip().splitlines()
        assert line.startswith("runtime: error: ") and message in line, line
