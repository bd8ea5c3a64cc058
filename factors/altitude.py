"""Altitude: a factor on world z of a Pose3 from a barometer or an altimeter.

The altitude source (geonav's AltitudeBlock) already gives the body's height in world
z [m], so the factor is GTSAM's ``PoseTranslationPrior3D`` with precision on z only:
its error ``world_t_body - measured`` is in the world frame (see factors.kernel_pose), so
this is exact and linear in z, and leaves x, y and the attitude alone.

GTSAM's ``BarometricFactor`` was not chosen: it takes raw pressure [kPa], converts it
with the standard atmosphere and needs a separate bias variable; our logs carry
altitude, and a slow barometer drift is covered by the sigma given (or by an offset the
caller subtracts).
"""

from __future__ import annotations

import logging
import math

import gtsam
import numpy as np

from factors.noise_models import robust

logger = logging.getLogger(__name__)


def altitude_factor(
    key: int,
    altitude_m: float,
    sigma_m: float,
    loss: str | None = None,
    loss_k: float = 3.0,
) -> gtsam.PoseTranslationPrior3D:
    """A prior on world z of the Pose3 `key`.

    Args:
        key: The Pose3 key (world_T_body).
        altitude_m: Measured world z of the body [m].
        sigma_m: Its standard deviation [m].
        loss: Robust loss ("huber", "cauchy") or None.
        loss_k: Robust loss scale [sigmas].
    """
    if not (math.isfinite(altitude_m) and math.isfinite(sigma_m) and sigma_m > 0):
        raise ValueError(f"altitude must be finite and sigma > 0, got {altitude_m!r}, {sigma_m!r}")
    noise = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, 1.0 / sigma_m**2]))
    measured = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, altitude_m]))
    return gtsam.PoseTranslationPrior3D(key, measured, robust(noise, loss, loss_k))
