"""`runtime bench`'s bridge part (quadnet.runtime.bench.bridge) in its quick mode: four emulated DOTs at 60 Hz
in real time, the emulation alone and with the bridge publishing to a subscriber process. Checks that every
figure is measured and consistent, not how fast it is (speed targets are the benchmark's)."""

from __future__ import annotations

import math

from _runtime_support import HORIZONTAL_04, need_flight

from quadnet.runtime.bench.bridge import bridge_figures, format_line


def test_bridge_figures_quick() -> None:
    f = bridge_figures(quick=True, flight=need_flight(HORIZONTAL_04))
    alone, full = f["emulation_alone"], f["bridge_with_emulation"]
    expected = 4 * 60 * f["seconds"]
    for n in (alone["notifications"], full["published"]):
        assert abs(n - expected) <= 0.1 * expected  # real time: 4 sensors x 60 Hz
    assert full["gaps"] == 0 and f["subscriber_received"] >= full["published"]
    # Each sample's wait is counted when its batch goes out: a batch (at most 8) per sensor either side.
    assert abs(full["arrival_to_publish_us"]["count"] - full["published"]) <= 4 * 8
    for value in (
        alone["cpu_us_per_notification"],
        full["cpu_us_per_notification"],
        f["arrival_to_publish_p50_us"],
        alone["link_latency_us"]["p50"],
    ):
        assert math.isfinite(value) and value > 0
    assert f["arrival_to_publish_p99_us"] >= f["arrival_to_publish_p50_us"]
    assert f["bridge_cpu_pct_per_sensor_at_60hz"] == round(f["bridge_cpu_us_per_notification"] * 60 / 1e4, 2)
    assert format_line(f).startswith("bridge: 4 emulated DOTs at 60 Hz")
