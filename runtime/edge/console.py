"""What a person reads on the console: one line per epoch."""

from __future__ import annotations

import math
import sys
from typing import TextIO

from quadnet.runtime.edge.navigation.navigator import Estimate


def epoch_line(e: Estimate) -> str:
    if not e.valid:
        return f"epoch {e.epoch:4d}  {e.status}"
    imus = ",".join(map(str, e.imus_used))
    sigma = ""
    if math.isfinite(e.position_sigma_m[0]):  # the position's planar 1-sigma
        sigma = f"+- {math.hypot(e.position_sigma_m[0], e.position_sigma_m[1]):5.2f} m  "
    return (
        f"epoch {e.epoch:4d}  N {e.north_m:9.2f}  E {e.east_m:9.2f}  D {e.down_m:7.2f} m  "
        f"dist {e.delta_distance_m:6.2f} m  dh {e.delta_height_m:+6.2f} m  {sigma}hdg {e.heading_deg:6.1f}  "
        f"imus {imus:<8} {e.source:<14} {e.status}"
    )


class EpochPrinter:
    """Prints each estimate's line (tagged with the drone id when one runtime serves a fleet)."""

    def __init__(self, out: TextIO = sys.stdout, tag_drone: bool = False) -> None:
        self.out = out
        self.tag_drone = tag_drone

    def __call__(self, e: Estimate) -> None:
        line = epoch_line(e)
        print(f"{e.drone_id}  {line}" if self.tag_drone else line, file=self.out, flush=True)
