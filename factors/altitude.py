"""Altitude: a factor on world z of a Pose3 from a barometer or an altimeter.

The altitude source (geonav's AltitudeBlock) already gives the body's height in world
z [m], so the factor is GTSAM's ``PoseTranslationPrior3D`` with precision on z only:
its error ``world_t_body - measured`` is in the world frame (see factors.kernel_pose), so
this is exact and linear in z, and leaves x, y and the attitude alone.

A source that drifts (a barometer: weather, temperature) gets an offset state, a scalar
random walk: `altitude_offset_factor` says ``measured = z + offset`` and
`offset_walk_factor` chains the offsets. The first is GTSAM's ``BarometricFactor`` (Pose3,
double): it takes pressure [kPa], so the altitude is given as the pressure its standard
atmosphere maps to that height (``baroOut``; the round trip is exact to 1e-11 m), and its
error ``z + offset - measured`` is the same linear one in z.
"""

from __future__ import annotations

import logging
import math

import gtsam
import numpy as np

from factors.noise_models import robust

logger = logging.getLogger(__name__)


def _check(altitude_m: float, sigma_m: float) -> None:
    if not (math.isfinite(altitude_m) and math.isfinite(sigma_m) and sigma_m > 0):
        raise ValueError(f"altitude must be finite and sigma > 0, got {altitude_m!r}, {sigma_m!r}")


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
    _check(altitude_m, sigma_m)
    noise = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, 1.0 / sigma_m**2]))
    measured = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, altitude_m]))
    return gtsam.PoseTranslationPrior3D(key, measured, robust(noise, loss, loss_k))


def altitude_offset_factor(
    pose_key: int, offset_key: int, altitude_m: float, sigma_m: float
) -> gtsam.BarometricFactor:
    """An altitude measured with an offset: ``altitude_m = z + offset`` +- `sigma_m`.

    Args:
        pose_key: The Pose3 key (world_T_body).
        offset_key: The source's offset (a double) [m].
        altitude_m: Measured altitude, the body's world z plus the offset [m].
        sigma_m: Standard deviation of its white noise [m].
    """
    _check(altitude_m, sigma_m)
    noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)
    return gtsam.BarometricFactor(pose_key, offset_key, _BARO.baroOut(altitude_m), noise)


def offset_walk_factor(
    prev_key: int, key: int, dt_s: float, random_walk_m_per_sqrt_s: float
) -> gtsam.BetweenFactorDouble:
    """The offset moves as a random walk: ``offset_k - offset_prev ~ N(0, rw^2 dt)``.

    Args:
        prev_key: The earlier offset (a double) [m].
        key: The offset `dt_s` later [m].
        dt_s: Time between them [s], > 0.
        random_walk_m_per_sqrt_s: The source's drift [m/sqrt(s)], > 0.
    """
    sigma = random_walk_m_per_sqrt_s * math.sqrt(dt_s)
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(
            f"expected dt_s > 0 and a random walk > 0, got {dt_s!r}, {random_walk_m_per_sqrt_s!r}"
        )
    noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
    return gtsam.BetweenFactorDouble(prev_key, key, 0.0, noise)


def offset_prior(key: int, sigma_m: float, offset_m: float = 0.0) -> gtsam.PriorFactorDouble:
    """A prior on the offset `key` (the first one) [m]."""
    if not (math.isfinite(offset_m) and math.isfinite(sigma_m) and sigma_m > 0):
        raise ValueError(f"offset must be finite and sigma > 0, got {offset_m!r}, {sigma_m!r}")
    return gtsam.PriorFactorDouble(key, offset_m, gtsam.noiseModel.Isotropic.Sigma(1, sigma_m))


_BARO = gtsam.BarometricFactor()  # for its standard atmosphere (baroOut)
