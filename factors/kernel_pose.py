"""The kernel localizer's fix as a unary factor on (x, y, yaw) of a Pose3, and its gate.

A fix says where the body is in world x, y [m] and, optionally, its yaw [rad], with a
covariance in world ENU (+ yaw). Roll, pitch and z are left to the IMU and the altitude
source. `KernelPoseFactor.built_in` turns it into GTSAM's own factors (the online path:
a Python CustomFactor costs about ten times a built-in one per linearization, see
bench/backend.py):

- x, y: ``PoseTranslationPrior3D``. Its error is ``world_t_body - measured`` in the
  world frame (checked in gtsam 4.3: the Jacobian is ``[0, R]``), so the ENU 2x2
  covariance goes in as it is, with zero precision on z. This is exact.
- yaw: ``PoseRotationPrior3D`` at ``Rz(yaw) Ry(pitch_ref) Rx(roll_ref)`` (roll and pitch
  of a reference attitude, the current prediction), with a rank-one square-root
  information ``g / sigma_yaw`` where g is the yaw gradient (`noise_models.yaw_gradient`).
  Its whitened error is ``(yaw - yaw_measured) / sigma_yaw`` exactly, wrapped at +-pi,
  while the pose's roll and pitch equal the reference's, and up to terms of second order
  in their difference otherwise (tests/factors/test_kernel_pose.py); roll and pitch get
  no information (the information matrix is rank one, along the yaw gradient).

Split this way the xy-yaw cross-covariance of the fix is dropped (the two factors are
independent, each with its marginal). The kernel localizer estimates heading separately
from position (DESIGN.md: the heading search runs after the position fix), so that
cross term is zero there anyway. `KernelPoseFactor.exact` is a CustomFactor on
[x, y, yaw] with the full 3x3 covariance for sources that do correlate them.

`heading_with_altitude` is the yaw part for a map-matching heading that errs with the
altitude the live image was magnified by (the heading search confuses a small scale
error with a turn): ``yaw_fix = yaw + k (z_ref - z)``, k measured by the calibration. It
couples yaw and z, so that fixes erring alike through a slowly varying altitude error
are not taken as independent evidence on yaw (a Python CustomFactor).

`gate` tests a fix against the predicted pose with a chi-square test of the
innovation.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

from factors.noise_models import (
    check_covariance,
    gaussian_sqrt_information,
    robust,
    sqrt_information,
    upper_sqrt_information,
    wrap_angle,
    xyyaw_jacobian,
    yaw_gradient,
    yaw_of,
)
from factors.tilted_fix import tilted_fix_factor

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class KernelPoseFactor:
    """A fix on world x, y and optionally yaw of one Pose3 key.

    Shape:
        cov: (3, 3) over [x, y, yaw] when `yaw` is given, else (2, 2) over [x, y].
    """

    x_m: float
    """World (ENU) x, east [m]."""
    y_m: float
    """World (ENU) y, north [m]."""
    yaw: float | None
    """Yaw of body x, CCW from east [rad]; None for a position-only fix."""
    cov: FloatArray
    """Covariance in world ENU [m^2; m rad; rad^2]."""
    loss: str | None = None
    """Robust loss: "huber", "cauchy" or None (Gaussian)."""
    loss_k: float = 3.0
    """Robust loss scale on the whitened error norm [sigmas]."""

    def __post_init__(self) -> None:
        values = (self.x_m, self.y_m) + (() if self.yaw is None else (self.yaw,))
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"fix must be finite, got {values}")
        dim = 2 if self.yaw is None else 3
        object.__setattr__(self, "cov", check_covariance(self.cov, dim, "fix covariance"))

    @property
    def dim(self) -> int:
        """2 for x, y; 3 for x, y, yaw."""
        return 2 if self.yaw is None else 3

    @property
    def mean(self) -> FloatArray:
        """[x, y] or [x, y, yaw] [m, m, rad]."""
        out = [self.x_m, self.y_m] + ([] if self.yaw is None else [self.yaw])
        return np.asarray(out, dtype=np.float64)

    def built_in(self, key: int, world_R_body_ref: gtsam.Rot3) -> list[gtsam.NonlinearFactor]:
        """GTSAM's own factors for this fix: a translation prior and, with yaw, a rotation prior.

        Args:
            key: The Pose3 key (world_T_body).
            world_R_body_ref: Attitude whose roll and pitch the yaw prior is centred on (the
                prediction for this key); unused for a position-only fix.

        Returns:
            One or two factors; the xy-yaw cross-covariance is dropped (module docstring).
        """
        w = sqrt_information(self.cov[0:2, 0:2])
        r_xy = np.zeros((3, 3))
        r_xy[0:2, 0:2] = w
        xy = gtsam.PoseTranslationPrior3D(
            key,
            gtsam.Pose3(gtsam.Rot3(), np.array([self.x_m, self.y_m, 0.0])),
            robust(gaussian_sqrt_information(r_xy), self.loss, self.loss_k),
        )
        if self.yaw is None:
            return [xy]
        measured = gtsam.Rot3.Ypr(self.yaw, world_R_body_ref.pitch(), world_R_body_ref.roll())
        sigma_yaw = math.sqrt(float(self.cov[2, 2]))
        rows = (yaw_gradient(measured) / sigma_yaw)[None, :]
        noise = gaussian_sqrt_information(upper_sqrt_information(rows, 3))
        yaw = gtsam.PoseRotationPrior3D(
            key,
            gtsam.Pose3(measured, np.zeros(3)),
            robust(noise, self.loss, self.loss_k),
        )
        return [xy, yaw]

    def tilted(self, key: int, world_R_levelled: npt.ArrayLike) -> gtsam.CustomFactor:
        """The x, y part for a camera fixed to the body (`factors.tilted_fix`).

        Its image was levelled under the attitude `world_R_levelled` (3, 3); under this fix's loss.
        """
        w = sqrt_information(self.cov[0:2, 0:2])
        noise = robust(gaussian_sqrt_information(w), self.loss, self.loss_k)
        return tilted_fix_factor(key, [self.x_m, self.y_m], world_R_levelled, noise)

    def exact(self, key: int) -> gtsam.CustomFactor:
        """A CustomFactor on [x, y(, yaw)] with the full covariance (Python; slower).

        The error is ``[t_x - x, t_y - y, wrap(yaw(R) - yaw)]``, its Jacobian the rows of
        `noise_models.xyyaw_jacobian`.
        """
        noise = robust(gtsam.noiseModel.Gaussian.Covariance(self.cov), self.loss, self.loss_k)
        mean = self.mean
        dim = self.dim

        def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: Any) -> FloatArray:
            pose = values.atPose3(this.keys()[0])
            t = pose.translation()
            e = np.array([t[0] - mean[0], t[1] - mean[1], 0.0])
            if dim == 3:
                e[2] = wrap_angle(yaw_of(pose.rotation()) - mean[2])
            if jacobians is not None:
                jacobians[0] = xyyaw_jacobian(pose)[:dim]
            return e[:dim]

        return gtsam.CustomFactor(noise, [key], error)


def heading_with_altitude(
    key: int,
    yaw_rad: float,
    sigma_yaw_rad: float,
    yaw_per_z_rad_per_m: float,
    z_ref_m: float,
    loss: str | None = None,
    loss_k: float = 3.0,
) -> gtsam.CustomFactor:
    """A heading fix that errs by k per metre of altitude error: ``yaw + k (z_ref - z)``.

    The fix was taken from an image magnified as if from world z `z_ref_m`; when the body
    was at z instead, the heading found is off by ``k (z_ref - z)``. The error is
    ``wrap(yaw(R) + k (z_ref - t_z) - yaw_rad)``; its Jacobian by the body-frame Pose3
    perturbation [omega, v] is ``[yaw_gradient(R), -k R[2, :]]`` (z moves by the world z
    row of R for a body-frame translation). With k = 0 it is the yaw of `built_in`'s
    rotation prior.

    Args:
        key: The Pose3 key (world_T_body).
        yaw_rad: The fix's heading, CCW from east [rad].
        sigma_yaw_rad: Its standard deviation at the true altitude [rad].
        yaw_per_z_rad_per_m: k [rad/m].
        z_ref_m: World z the image was magnified to [m].
        loss: Robust loss ("huber", "cauchy") or None.
        loss_k: Robust loss scale [sigmas].
    """
    values = (yaw_rad, sigma_yaw_rad, yaw_per_z_rad_per_m, z_ref_m)
    if not all(math.isfinite(v) for v in values) or sigma_yaw_rad <= 0:
        raise ValueError(f"heading fix needs finite values and sigma > 0, got {values}")
    noise = robust(gtsam.noiseModel.Isotropic.Sigma(1, sigma_yaw_rad), loss, loss_k)
    k = float(yaw_per_z_rad_per_m)
    offset = float(yaw_rad) - k * float(z_ref_m)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: Any) -> FloatArray:
        pose = values.atPose3(this.keys()[0])
        rot = pose.rotation()
        z = float(pose.translation()[2])
        if jacobians is not None:
            j = np.zeros((1, 6))
            j[0, 0:3] = yaw_gradient(rot)
            j[0, 3:6] = -k * rot.matrix()[2, :]
            jacobians[0] = j
        return np.array([wrap_angle(yaw_of(rot) - k * z - offset)])

    return gtsam.CustomFactor(noise, [key], error)


# -- gate -------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class GateResult:
    """The outcome of a chi-square gate."""

    accepted: bool
    """True when d2 <= threshold."""
    d2: float
    """Squared Mahalanobis distance of the innovation [dimensionless]."""
    threshold: float
    """Chi-square quantile it was compared with."""
    dof: int
    """Degrees of freedom (2 for x, y; 3 with yaw)."""


def gate(
    predicted_mean: npt.ArrayLike,
    predicted_cov: npt.ArrayLike,
    fix_mean: npt.ArrayLike,
    fix_cov: npt.ArrayLike,
    probability: float = 0.999,
) -> GateResult:
    """Chi-square test of a fix against the prediction.

    ``d2 = r^T (P + R)^-1 r`` with ``r = fix - predicted`` (yaw wrapped to [-pi, pi)),
    accepted when ``d2 <= chi2.ppf(probability, dof)``.

    Args:
        predicted_mean: (2,) world x, y [m] or (3,) with yaw [rad].
        predicted_cov: (n, n) prediction covariance, same order and units.
        fix_mean: (n,) the fix.
        fix_cov: (n, n) the fix's covariance.
        probability: Gate probability; a fix from the predicted distribution passes with it.
    """
    mean_p = np.asarray(predicted_mean, dtype=np.float64).ravel()
    mean_f = np.asarray(fix_mean, dtype=np.float64).ravel()
    n = len(mean_f)
    if n not in (2, 3) or mean_p.shape != (n,):
        raise ValueError(f"means must both be (2,) or (3,), got {mean_p.shape}, {mean_f.shape}")
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability!r}")
    s = check_covariance(predicted_cov, n, "predicted covariance") + check_covariance(
        fix_cov, n, "fix covariance"
    )
    r = mean_f - mean_p
    if n == 3:
        r[2] = wrap_angle(float(r[2]))
    d2 = float(r @ np.linalg.solve(s, r))
    threshold = chi2_quantile(probability, n)
    return GateResult(d2 <= threshold, d2, threshold, n)


def chi2_cdf(x: float, dof: int) -> float:
    """Chi-square CDF for an integer number of degrees of freedom (closed form)."""
    if dof < 1:
        raise ValueError(f"dof must be >= 1, got {dof}")
    if x <= 0:
        return 0.0
    h = x / 2.0
    if dof % 2 == 0:
        term, total = 1.0, 1.0
        for i in range(1, dof // 2):
            term *= h / i
            total += term
        return max(0.0, 1.0 - math.exp(-h) * total)
    total = 0.0
    term = math.sqrt(h) / math.gamma(1.5)
    for i in range(1, (dof - 1) // 2 + 1):
        total += term
        term *= h / (i + 0.5)
    return max(0.0, math.erf(math.sqrt(h)) - math.exp(-h) * total)


@functools.lru_cache(maxsize=256)
def chi2_quantile(probability: float, dof: int) -> float:
    """Inverse of `chi2_cdf` by bisection (to 1e-10 relative; cached)."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability!r}")
    lo, hi = 0.0, float(dof) + 10.0
    while chi2_cdf(hi, dof) < probability:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < probability:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10 * hi:
            break
    return 0.5 * (lo + hi)
