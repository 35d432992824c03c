"""The propagation on the scalar path (``--model distance``): the paper's distance along the heading.

The scalar models give no uncertainty: the distance has a fixed 1-sigma along the heading, and across it a
share of the distance itself, because a quadrotor's nose is not its course (it swings sideways and flies
tail-first; the filter's angle learns the mean, not the swing); the height change a fixed 1-sigma.
"""

from __future__ import annotations

from quadnet.runtime.edge.navigation.motion import EpochMotion, rotated
from quadnet.runtime.edge.settings import NavigationSettings


def distance_motion(
    start_s: float,
    end_s: float,
    distance_m: float,
    height_m: float,
    psi_deg: float,
    settings: NavigationSettings,
) -> EpochMotion:
    across = settings.distance_across_share * distance_m
    return rotated(
        start_s,
        end_s,
        distance_m,
        0.0,
        height_m,
        settings.distance_sigma_m**2,
        across * across,
        settings.height_sigma_m**2,
        psi_deg,
    )
