"""Odometry: a BetweenFactorPose3 from any relative-motion source and its covariance.

GTSAM's ``BetweenFactorPose3(i, j, i_T_j, noise)`` has the error
``Logmap(i_T_j_measured^-1 * (world_T_i^-1 world_T_j))``, a tangent vector at the measured
relative pose: rotation first, and its translation part in the axes of the later pose j.
`odometry_factor` takes a covariance already in that convention (what a VO or wheel
odometry front end that uses GTSAM conventions reports); `planar_odometry_factor` takes
dx, dy, dyaw in the body frame of the earlier pose i, as a planar odometer reports them,
and rotates the covariance into GTSAM's convention. Visual odometry from images is
computed elsewhere in geonav; this module takes only its numbers.
"""

from __future__ import annotations

import logging
import math

import gtsam
import numpy as np
import numpy.typing as npt

from factors.noise_models import check_covariance, robust

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


def odometry_factor(
    key_i: int,
    key_j: int,
    i_T_j: gtsam.Pose3,
    cov: npt.ArrayLike,
    loss: str | None = None,
    loss_k: float = 3.0,
) -> gtsam.BetweenFactorPose3:
    """A relative-pose factor with a full 6x6 covariance.

    Args:
        key_i: The earlier Pose3 key (world_T_i).
        key_j: The later Pose3 key (world_T_j).
        i_T_j: Measured pose of j in the frame of i.
        cov: (6, 6) covariance in GTSAM's tangent order at the measurement: rotation
            [rad^2] first, then translation [m^2] in the axes of pose j.
        loss: Robust loss ("huber", "cauchy") or None.
        loss_k: Robust loss scale [sigmas].
    """
    c = check_covariance(cov, 6, "odometry covariance")
    noise = robust(gtsam.noiseModel.Gaussian.Covariance(c), loss, loss_k)
    return gtsam.BetweenFactorPose3(key_i, key_j, i_T_j, noise)


def planar_odometry_factor(
    key_i: int,
    key_j: int,
    dx_m: float,
    dy_m: float,
    dyaw: float,
    cov: npt.ArrayLike,
    loose_rotation_sigma: float = 1.0,
    loose_z_sigma_m: float = 10.0,
    loss: str | None = None,
    loss_k: float = 3.0,
) -> gtsam.BetweenFactorPose3:
    """A relative-pose factor from planar motion: dx, dy, dyaw in the earlier body frame.

    The measurement is ``i_T_j = (Rz(dyaw), [dx, dy, 0])``; roll, pitch and z get loose
    sigmas (they are for the IMU and the altitude source to fix). The covariance of
    [dx, dy] (frame i) is rotated into the axes of j, where GTSAM's error lives:
    ``v = Rz(dyaw)^T delta_t``.

    Args:
        key_i: The earlier Pose3 key.
        key_j: The later Pose3 key.
        dx_m: Forward motion in the body frame of i [m].
        dy_m: Leftward motion in the body frame of i [m].
        dyaw: Change of heading, CCW [rad].
        cov: (3, 3) covariance of [dx, dy, dyaw] [m^2, m rad, rad^2].
        loose_rotation_sigma: Sigma on relative roll and pitch [rad].
        loose_z_sigma_m: Sigma on relative z [m].
        loss: Robust loss ("huber", "cauchy") or None.
        loss_k: Robust loss scale [sigmas].
    """
    values = (dx_m, dy_m, dyaw, loose_rotation_sigma, loose_z_sigma_m)
    if not all(math.isfinite(v) for v in values) or min(values[3:]) <= 0:
        raise ValueError(f"motion must be finite and loose sigmas > 0, got {values}")
    c3 = check_covariance(cov, 3, "planar odometry covariance")
    # Order [dx, dy, dyaw] -> tangent [rx, ry, rz, tx, ty, tz] (t in frame i).
    c6 = np.zeros((6, 6))
    idx = [3, 4, 2]
    c6[np.ix_(idx, idx)] = c3
    c6[0, 0] = c6[1, 1] = loose_rotation_sigma**2
    c6[5, 5] = loose_z_sigma_m**2
    rz = gtsam.Rot3.Rz(dyaw).matrix()
    a = np.eye(6)
    a[3:6, 3:6] = rz.T  # translation error in the axes of j
    measured = gtsam.Pose3(gtsam.Rot3.Rz(dyaw), np.array([dx_m, dy_m, 0.0]))
    return odometry_factor(key_i, key_j, measured, a @ c6 @ a.T, loss, loss_k)
