"""What the graph expects the next fix to be, error state included, for the gate.

A fix whose error correlates with the previous used fix's (`factors.fix_error`) is
predicted as z_k = t_xy(X_k) + rho e_j + n_k: the IMU's prediction of the position plus
the part of the previous fix's error that carries over. A gate against the position
alone, with the fix's whole covariance, would count the carried part as new and let a
fix that jumps away from its predecessors by several times its fresh error pass; the
error state would then carry the jump for as long as it stays correlated. Here the
prediction is the position and the error state together, its covariance from their
joint marginal (the fixes see only their sum, so the two are strongly anti-correlated)
plus the fresh part of the fix's error, (1 - beta rho^2) R. The view part of the error
(`FixModel.view_fraction`), where there is one, is left in the fresh part (not
predicted): the gate errs on the side of taking the fix. A fix with no error state to
chain to is expected at the predicted pose (`position_fix`, `predicted_cov`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import V, X

from factors.backend import FixedLagBackend, Isam2Backend
from factors.noise_models import wrap_angle, xyyaw_cov_enu, yaw_gradient, yaw_of
from geonav.nav.keyframe_factors import Keyframe, KeyframeFactors

FloatArray = npt.NDArray[np.float64]

EPS = 1e-6
"""Step of the numerical Jacobian of the prediction (tangent units) [-]."""


@dataclass(frozen=True, slots=True)
class PredictedFix:
    """The expected fix and its covariances, for `factors.kernel_pose.gate`."""

    mean: FloatArray
    """World x, y [m] (and yaw [rad]): what the fix should be."""
    cov: FloatArray
    """The prediction's covariance, error state included (n, n)."""
    cov_fix: FloatArray
    """The fix's fresh error: its covariance less the part the error state predicts."""


def _xy_yaw(pim: Any, pose: gtsam.Pose3, vel: FloatArray, bias: Any) -> FloatArray:
    p = pim.predict(gtsam.NavState(pose, vel), bias).pose()
    return np.array([p.x(), p.y(), yaw_of(p.rotation())])


def prediction_jacobian(
    pim: Any, state: gtsam.NavState, bias: gtsam.imuBias.ConstantBias
) -> FloatArray:
    """d(x, y, yaw of the prediction) / d(pose tangent, velocity) at `state` (3, 9).

    The pose tangent is GTSAM's (rotation, then body-frame translation); central
    differences of `pim.predict`.
    """
    pose, vel = state.pose(), np.asarray(state.velocity(), dtype=np.float64)
    jac = np.zeros((3, 9))
    for i in range(9):
        d = np.zeros(9)
        d[i] = EPS
        if i < 6:
            hi = _xy_yaw(pim, pose.retract(d[:6]), vel, bias)
            lo = _xy_yaw(pim, pose.retract(-d[:6]), vel, bias)
        else:
            hi = _xy_yaw(pim, pose, vel + d[6:], bias)
            lo = _xy_yaw(pim, pose, vel - d[6:], bias)
        diff = hi - lo
        diff[2] = wrap_angle(float(diff[2]))
        jac[:, i] = diff / (2 * EPS)
    return jac


def predicted_fix(
    pim: Any,
    state: gtsam.NavState,
    bias: gtsam.imuBias.ConstantBias,
    joint_cov: npt.ArrayLike,
    error_xy_m: npt.ArrayLike,
    rho: float,
    coloured_fraction: float,
    fix_cov: npt.ArrayLike,
    preint_cov: npt.ArrayLike,
) -> PredictedFix:
    """The fix keyframe k should see, from keyframe k - 1 and the previous error state.

    Args:
        pim: The IMU from keyframe k - 1 to k (`predict` is used).
        state: Keyframe k - 1's estimate.
        bias: Its bias estimate.
        joint_cov: Joint marginal covariance of keyframe k - 1's pose (6), velocity (3)
            and the previous error state (2), in that order (11, 11).
        error_xy_m: The previous error state's estimate (2,) [m].
        rho: Correlation of this fix's error with it [-].
        coloured_fraction: beta, the correlated part of a fix's error variance [-].
        fix_cov: The fix's covariance (n, n), n = 2 (x, y) or 3 (with yaw).
        preint_cov: The preintegration's own (x, y, yaw) covariance in the world (3, 3).
    """
    r = np.asarray(fix_cov, dtype=np.float64)
    n = r.shape[0]
    e = np.asarray(error_xy_m, dtype=np.float64)
    jac = np.zeros((3, 11))
    jac[:, :9] = prediction_jacobian(pim, state, bias)
    jac[0:2, 9:11] = rho * np.eye(2)
    mean = _xy_yaw(pim, state.pose(), np.asarray(state.velocity()), bias)
    mean[0:2] += rho * e
    j = np.asarray(joint_cov, dtype=np.float64)
    cov = jac @ j @ jac.T + np.asarray(preint_cov, dtype=np.float64)
    cov = 0.5 * (cov + cov.T)
    fresh = r.copy()
    fresh[0:2, 0:2] *= max(0.0, 1.0 - coloured_fraction * rho * rho)
    if not math.isfinite(float(np.sum(cov))):
        raise ValueError("the predicted fix's covariance is not finite")
    return PredictedFix(mean[:n], cov[:n, :n], fresh)


def preint_cov(pose: gtsam.Pose3, pim: gtsam.PreintegratedCombinedMeasurements) -> FloatArray:
    """The preintegration's own (x, y, yaw) covariance in the world, from `pose` (3, 3)."""
    pre = pim.preintMeasCov()
    r = pose.rotation().matrix()
    out = np.zeros((3, 3))
    out[0:2, 0:2] = (r @ pre[3:6, 3:6] @ r.T)[0:2, 0:2]
    g = yaw_gradient(pose.rotation())
    out[2, 2] = float(g @ pre[0:3, 0:3] @ g)
    return out


def predicted_cov(prev: Keyframe, kf: Keyframe, n: int) -> FloatArray:
    """Covariance of the IMU's (x, y, yaw) prediction at `kf` from the solved `prev` (n, n).

    Its pose marginal, its velocity's over the interval and the preintegration's own; the
    cross terms between pose and velocity are left out.
    """
    assert prev.state is not None and prev.cov_pose is not None  # noqa: S101
    assert prev.cov_vel is not None and kf.pim is not None  # noqa: S101
    pose = prev.state.pose()
    cov = xyyaw_cov_enu(pose, prev.cov_pose) + preint_cov(pose, kf.pim)
    dt = (kf.t_ns - prev.t_ns) * 1e-9
    cov[0:2, 0:2] += dt * dt * prev.cov_vel[0:2, 0:2]
    cov = 0.5 * (cov + cov.T)  # GTSAM's marginals are symmetric to rounding only
    return cov[:n, :n]


def position_fix(
    prev: Keyframe, kf: Keyframe, predicted: gtsam.Pose3, fix_cov: npt.ArrayLike
) -> PredictedFix:
    """The expected fix of a fix with no error state to chain to: the predicted pose."""
    r = np.asarray(fix_cov, dtype=np.float64)
    n = r.shape[0]
    mean = np.array([predicted.x(), predicted.y(), yaw_of(predicted.rotation())])[:n]
    return PredictedFix(mean, predicted_cov(prev, kf, n), r)


def chained_fix(
    backend: FixedLagBackend | Isam2Backend,
    factors: KeyframeFactors,
    k: int,
    prev: Keyframe,
    kf: Keyframe,
    fix_cov: FloatArray,
) -> PredictedFix | None:
    """Keyframe k's fix as the graph expects it, with the error state it chains to.

    None when the fix would not chain to one (then `position_fix`).
    """
    chained = factors.chained_error(kf.fix, kf.t_ns)
    if chained is None:
        return None
    e_key, rho = chained
    assert prev.state is not None and prev.bias is not None  # noqa: S101
    assert kf.pim is not None  # noqa: S101
    joint = backend.joint_marginal_covariance([X(k - 1), V(k - 1), e_key])
    e = backend.estimate([e_key]).atVector(e_key)
    preint = preint_cov(prev.state.pose(), kf.pim)
    beta = factors.cfg.fix_coloured_fraction
    return predicted_fix(kf.pim, prev.state, prev.bias, joint, e, rho, beta, fix_cov, preint)
