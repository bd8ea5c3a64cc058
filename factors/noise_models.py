"""Covariances between the world (ENU) frame and GTSAM's pose tangent space.

GTSAM writes a Pose3 perturbation in the body frame, rotation first:
``world_T_body' = world_T_body * Expmap([omega, v])`` with ``omega`` and ``v`` in body
axes, so the 6x6 marginal of a Pose3 key is ordered [rotation, translation] and lives in
the body frame. A user thinks in world ENU: position covariance ``cov_enu`` (3x3, m^2)
and the variance of yaw (rad^2, counter-clockwise about +z from east). This is the one
module that converts between the two (STYLE.md, "Frames, units, names"); every function
is first order in the perturbation, as the marginals themselves are.

To first order, ``delta world_t_body = R v`` (R = world_R_body) and
``delta yaw = g . omega`` with ``g = [0, R21, R22] / (R00^2 + R10^2)``, the gradient of
``yaw = atan2(R10, R00)`` with respect to the body-frame rotation perturbation
(``g = [0, sin(roll), cos(roll)] / cos(pitch)`` in ZYX Euler angles).
"""

from __future__ import annotations

import logging
import math

import gtsam
import numpy as np
import numpy.typing as npt

from factors.errors import DegenerateCovarianceError

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

ROBUST_LOSSES = ("huber", "cauchy")
"""Names of the robust losses `robust` accepts."""


# -- checks ----------------------------------------------------------------------------------


def check_covariance(cov: npt.ArrayLike, dim: int, name: str = "cov") -> FloatArray:
    """Return `cov` as a float (dim, dim) array if it is a usable covariance.

    Usable: finite, symmetric (to 1e-9 relative) and positive definite (Cholesky passes).

    Args:
        cov: The covariance, any units.
        dim: Its expected size.
        name: What to call it in the message.

    Raises:
        ValueError: Wrong shape.
        DegenerateCovarianceError: Not finite, not symmetric or not positive definite.
    """
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (dim, dim):
        raise ValueError(f"{name} must be ({dim}, {dim}), got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise DegenerateCovarianceError(f"{name} is not finite: {c.tolist()}")
    scale = max(float(np.abs(c).max()), 1e-300)
    if np.abs(c - c.T).max() > 1e-9 * scale:
        raise DegenerateCovarianceError(f"{name} is not symmetric: {c.tolist()}")
    try:
        np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        raise DegenerateCovarianceError(f"{name} is not positive definite: {c.tolist()}") from None
    return 0.5 * (c + c.T)


def is_valid_covariance(cov: npt.ArrayLike, dim: int) -> bool:
    """True when `check_covariance` accepts `cov` (finite, symmetric, positive definite)."""
    try:
        check_covariance(cov, dim)
    except (ValueError, DegenerateCovarianceError):
        return False
    return True


def sqrt_information(cov: npt.ArrayLike) -> FloatArray:
    """Upper-triangular R with R^T R = cov^-1 (what ``Gaussian.SqrtInformation`` takes).

    Args:
        cov: (n, n) covariance; checked with `check_covariance`.
    """
    c = np.asarray(cov, dtype=np.float64)
    c = check_covariance(c, c.shape[0] if c.ndim == 2 else -1)
    info = np.linalg.inv(c)
    upper = np.linalg.cholesky(0.5 * (info + info.T)).T
    return np.asarray(upper, dtype=np.float64)


def upper_sqrt_information(rows: npt.ArrayLike, dim: int) -> FloatArray:
    """A square upper-triangular (dim, dim) R with R^T R = rows^T rows.

    GTSAM noise models take a square square-root information; a measurement that
    constrains only k < dim directions gives k rows, padded here with zero rows.

    Args:
        rows: (k, dim) rows of a square-root information, k <= dim.
        dim: The error dimension.
    """
    a = np.asarray(rows, dtype=np.float64).reshape(-1, dim)
    padded = np.vstack([a, np.zeros((dim - a.shape[0], dim))]) if a.shape[0] < dim else a
    _, r = np.linalg.qr(padded)
    signs = np.where(np.diag(r) < 0, -1.0, 1.0)
    out: FloatArray = signs[:, None] * r
    return out


def gaussian_sqrt_information(r: npt.ArrayLike) -> gtsam.noiseModel.Base:
    """``Gaussian.SqrtInformation(r)``, or a ``Diagonal`` when r is diagonal.

    A diagonal r with zero entries gives a Diagonal with infinite sigmas (zero precision) on
    those axes, which GTSAM handles as unconstrained directions.
    """
    m = np.asarray(r, dtype=np.float64)
    if np.count_nonzero(m - np.diag(np.diag(m))) == 0:
        return gtsam.noiseModel.Diagonal.Precisions(np.diag(m) ** 2)
    return gtsam.noiseModel.Gaussian.SqrtInformation(m, False)


def robust(noise: gtsam.noiseModel.Base, loss: str | None, k: float = 3.0) -> gtsam.noiseModel.Base:
    """Wrap a noise model in a robust loss.

    GTSAM applies the loss to the norm of the whitened error (its Mahalanobis distance),
    so `k` is in sigmas of the whole measurement, not per axis.

    Args:
        noise: The Gaussian noise model.
        loss: "huber", "cauchy" or None (no wrapping).
        k: The loss's scale [whitened units, sigmas].
    """
    if loss is None:
        return noise
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"robust k must be finite and > 0, got {k!r}")
    est: gtsam.noiseModel.mEstimator.Base
    if loss == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(k)
    elif loss == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(k)
    else:
        raise ValueError(f"robust loss must be one of {ROBUST_LOSSES} or None, got {loss!r}")
    return gtsam.noiseModel.Robust.Create(est, noise)


# -- yaw ------------------------------------------------------------------------------------


def yaw_of(world_R_body: gtsam.Rot3) -> float:
    """Yaw of a body attitude: heading of body x in the world, CCW from east [rad].

    This is the ZYX Euler yaw, ``atan2(R10, R00)``, in (-pi, pi].
    """
    m = world_R_body.matrix()
    return math.atan2(m[1, 0], m[0, 0])


def yaw_gradient(world_R_body: gtsam.Rot3) -> FloatArray:
    """Gradient of yaw with respect to omega in ``world_R_body * Expmap(omega)`` (3,).

    omega is in body axes, as GTSAM's Rot3 tangent.

    Raises:
        ValueError: Body x points straight up or down (yaw undefined).
    """
    m = world_R_body.matrix()
    h2 = m[0, 0] ** 2 + m[1, 0] ** 2
    if h2 < 1e-12:
        raise ValueError("yaw is undefined: body x is vertical (pitch = +-90 deg)")
    return np.array([0.0, m[2, 1], m[2, 2]]) / h2


def wrap_angle(angle: float) -> float:
    """An angle wrapped to [-pi, pi) [rad]."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


# -- body <-> world ---------------------------------------------------------------------------


def xyyaw_jacobian(world_T_body: gtsam.Pose3) -> FloatArray:
    """Jacobian of world [x, y, yaw] by a body-frame Pose3 perturbation [omega, v] (3, 6).

    Rows: world x [m], world y [m], yaw [rad]; columns: GTSAM's tangent order
    (body rotation [rad], body translation [m]).
    """
    rot = world_T_body.rotation()
    jac = np.zeros((3, 6))
    jac[0:2, 3:6] = rot.matrix()[0:2, :]
    jac[2, 0:3] = yaw_gradient(rot)
    return jac


def _blockdiag_rotation(world_T_body: gtsam.Pose3) -> FloatArray:
    r = world_T_body.rotation().matrix()
    out = np.zeros((6, 6))
    out[0:3, 0:3] = r
    out[3:6, 3:6] = r
    return out


def pose_cov_world(world_T_body: gtsam.Pose3, cov_body: npt.ArrayLike) -> FloatArray:
    """A Pose3 marginal (body frame) as world-frame covariance (6, 6).

    Args:
        world_T_body: The pose the marginal belongs to.
        cov_body: (6, 6) marginal in GTSAM's order, body frame [rad^2, m^2].

    Returns:
        (6, 6) covariance of [world rotation vector (rad), world position (m)]:
        ``blkdiag(R, R) cov_body blkdiag(R, R)^T``.
    """
    c = np.asarray(cov_body, dtype=np.float64).reshape(6, 6)
    a = _blockdiag_rotation(world_T_body)
    out: FloatArray = a @ c @ a.T
    return out


def pose_cov_body(world_T_body: gtsam.Pose3, cov_world: npt.ArrayLike) -> FloatArray:
    """The inverse of `pose_cov_world`: world [rotation, position] covariance -> body (6, 6)."""
    c = np.asarray(cov_world, dtype=np.float64).reshape(6, 6)
    a = _blockdiag_rotation(world_T_body)
    out: FloatArray = a.T @ c @ a
    return out


def position_cov_enu(world_T_body: gtsam.Pose3, cov_body: npt.ArrayLike) -> FloatArray:
    """World-frame (ENU) position covariance from a body-frame Pose3 marginal (3, 3) [m^2].

    ``R cov_t R^T`` with cov_t the translation block (the lower right 3x3) of `cov_body`.
    """
    c = np.asarray(cov_body, dtype=np.float64).reshape(6, 6)
    r = world_T_body.rotation().matrix()
    out: FloatArray = r @ c[3:6, 3:6] @ r.T
    return out


def yaw_variance(world_T_body: gtsam.Pose3, cov_body: npt.ArrayLike) -> float:
    """Variance of yaw from a body-frame Pose3 marginal [rad^2] (``g cov_omega g^T``)."""
    c = np.asarray(cov_body, dtype=np.float64).reshape(6, 6)
    g = yaw_gradient(world_T_body.rotation())
    return float(g @ c[0:3, 0:3] @ g)


def xyyaw_cov_enu(world_T_body: gtsam.Pose3, cov_body: npt.ArrayLike) -> FloatArray:
    """Covariance of world [x, y, yaw] from a body-frame Pose3 marginal (3, 3).

    Units: m^2 for x, y; m rad across; rad^2 for yaw.
    """
    c = np.asarray(cov_body, dtype=np.float64).reshape(6, 6)
    jac = xyyaw_jacobian(world_T_body)
    out: FloatArray = jac @ c @ jac.T
    return out


def pose_prior_noise_enu(
    world_T_body: gtsam.Pose3, cov_enu: npt.ArrayLike
) -> gtsam.noiseModel.Base:
    """Body-frame noise for a ``PriorFactorPose3`` at `world_T_body` from an ENU covariance.

    The prior then constrains world x, y (and yaw, for a 3x3 covariance) with exactly that
    covariance to first order, and leaves the other directions (z, roll, pitch; and yaw for
    a 2x2 covariance) free: its information is ``J^T cov^-1 J`` with J the rows of
    `xyyaw_jacobian`, rank 2 or 3.

    Args:
        world_T_body: The prior's mean.
        cov_enu: (2, 2) covariance of world x, y [m^2], or (3, 3) of x, y, yaw
            [m^2, m rad, rad^2].
    """
    c = np.asarray(cov_enu, dtype=np.float64)
    n = c.shape[0] if c.ndim == 2 else 0
    if n not in (2, 3):
        raise ValueError(f"cov_enu must be (2, 2) or (3, 3), got shape {c.shape}")
    rows = sqrt_information(c) @ xyyaw_jacobian(world_T_body)[:n]
    return gtsam.noiseModel.Gaussian.SqrtInformation(upper_sqrt_information(rows, 6), False)
