"""The propagation on the displacement path: the displacement model's epoch vector and its log-variances.

The model gives (forward, left, up) in the gravity-aligned yaw frame of the runtime's relative heading psi
(plus one constant per flight, which the filter's angle learns) and the log-variance of each axis, trained
with the Gaussian negative log-likelihood (TLIO's, AirIO's measurement). On vertical flights the up axis is
the vertical height model's (better on climbs than the vector's own), with the vector's up variance.
"""

from __future__ import annotations

from quadnet.runtime.edge.navigation.motion import EpochMotion, rotated


def vector_motion(
    start_s: float,
    end_s: float,
    forward_m: float,
    left_m: float,
    up_m: float,
    variances: tuple[float, float, float],
    psi_deg: float,
    variance_scale: float,
    up_variance_scale: float = 1.0,
) -> EpochMotion:
    var_f, var_l, var_up = variances
    return rotated(
        start_s,
        end_s,
        forward_m,
        left_m,
        up_m,
        var_f * variance_scale,
        var_l * variance_scale,
        var_up * up_variance_scale,
        psi_deg,
    )
