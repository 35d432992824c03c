"""One epoch's motion as the filter propagates it: the models' displacement in NED before the calibration.

Both paths give the same thing (``quadnet.runtime.edge.navigation.displacement`` the displacement model's
vector, ``quadnet.runtime.edge.navigation.distance`` the scalar distance along the heading): the epoch's
planar displacement M = b exp(i psi) (north + i east, b = forward - i left in the frame of the runtime's
relative heading psi), its covariance in NED, and the up change with its variance. The filter
(``quadnet.runtime.edge.navigation.state``) turns M into the position's step with its calibration: scale *
exp(i angle) * M.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class EpochMotion:
    start_s: float  # the window on the common time base
    end_s: float
    model_ne: complex  # M: north + i east, metres, before the calibration
    # M's covariance (north-north, north-east, east-east), m^2
    var_nn: float
    cov_ne: float
    var_ee: float
    up_m: float  # the up change (positive up), before the up-rate bias
    var_up: float


def rotated(
    start_s: float,
    end_s: float,
    forward_m: float,
    left_m: float,
    up_m: float,
    var_forward: float,
    var_left: float,
    var_up: float,
    psi_deg: float,
) -> EpochMotion:
    """The motion of a (forward, left, up) displacement with per-axis variances, the forward axis at heading
    ``psi_deg`` (clockwise from north; left is 90 deg counter-clockwise of it)."""
    psi = math.radians(psi_deg)
    c, s = math.cos(psi), math.sin(psi)
    model = complex(forward_m, -left_m) * complex(c, s)
    return EpochMotion(
        start_s,
        end_s,
        model,
        var_forward * c * c + var_left * s * s,
        (var_forward - var_left) * c * s,
        var_forward * s * s + var_left * c * c,
        up_m,
        var_up,
    )
