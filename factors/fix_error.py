"""Fixes whose errors are correlated from one to the next: the error as a state.

A map-matching fix errs alike at nearby poses (the same grid phase, the same texture), so
consecutive fixes are not independent measurements. Modelled as a first-order
Gauss-Markov error e_k (ENU x, y) carried in the graph, a standard state augmentation for
coloured measurement noise:

    z_k = t_xy(X_k) + e_k + w_k,          w_k ~ N(0, P_white)      (`fix_with_error`)
    e_k = rho_k e_j + n_k,                n_k ~ N(0, (1 - rho_k^2) P_coloured)
                                                                   (`error_chain`)
    e_first ~ N(0, P_coloured)                                     (`error_prior`)

rho_k is the correlation between this fix's error and the previous fix's (j). With
rho = 0 the pair of factors is one independent fix of covariance P_white + P_coloured;
with rho = 1 the error is the same as before and the fix says nothing new about the
position. Every factor here is on an (x, y) error in the world frame, in metres.

A fix may carry several such errors that decorrelate differently (geonav's navigator
adds a second one, the part views from nearly the same pose share, which repeats at
rest): `fix_with_error` takes their keys and adds them all, z = t_xy + e_k + w_k + w.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

from factors.noise_models import check_covariance, robust
from factors.tilted_fix import tilted_fix_h

FloatArray = npt.NDArray[np.float64]

CHAIN_FLOOR = 1e-6
"""Smallest (1 - rho^2) in the chain's covariance (rho = 1 would be singular) [-]."""


def fix_with_error(
    pose_key: int,
    error_key: int | Sequence[int],
    x_m: float,
    y_m: float,
    cov_white_m2: npt.ArrayLike,
    loss: str | None = None,
    loss_k: float = 3.0,
    world_R_levelled: npt.ArrayLike | None = None,
) -> gtsam.CustomFactor:
    """The fix z = (x, y) on a Pose3 (world_T_body) and its error states (2-vectors).

    Error ``t_xy + sum(e) - z`` over the error keys (one, or several parts of the error
    that decorrelate differently); Jacobians ``[0, R_xy]`` (GTSAM's Pose3 tangent is
    rotation then body-frame translation) and the identity for each. With `world_R_levelled`
    (a camera fixed to the body, levelled under that attitude), t_xy is
    `factors.tilted_fix.tilted_fix_h` instead.
    """
    cov = check_covariance(cov_white_m2, 2, "cov_white_m2")
    noise = robust(gtsam.noiseModel.Gaussian.Covariance(cov), loss, loss_k)
    z = np.array([x_m, y_m], dtype=np.float64)
    error_keys = [error_key] if isinstance(error_key, int) else list(error_key)
    levelled_R_world = (
        None
        if world_R_levelled is None
        else np.asarray(world_R_levelled, dtype=np.float64).reshape(3, 3).T
    )
    if not error_keys:
        raise ValueError("fix_with_error needs at least one error key")

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: Any) -> FloatArray:
        keys = this.keys()
        pose = values.atPose3(keys[0])
        if levelled_R_world is None:
            out: FloatArray = np.asarray(pose.translation(), dtype=np.float64)[:2] - z
            j = None
            if jacobians is not None:
                j = np.zeros((2, 6))
                j[:, 3:6] = pose.rotation().matrix()[0:2, :]
        else:
            h, j = tilted_fix_h(pose, levelled_R_world, jacobians is not None)
            out = h - z
        for key in keys[1:]:
            out = out + values.atVector(key)
        if jacobians is not None:
            jacobians[0] = j
            for i in range(1, len(keys)):
                jacobians[i] = np.eye(2)
        return out

    return gtsam.CustomFactor(noise, [pose_key, *error_keys], error)


def error_chain(
    error_key: int, previous_key: int, rho: float, cov_coloured_m2: npt.ArrayLike
) -> gtsam.CustomFactor:
    """e_k = rho e_j + n, n ~ N(0, (1 - rho^2) P): error ``e_k - rho e_j``."""
    if not 0.0 <= rho <= 1.0:
        raise ValueError(f"rho must be in [0, 1], got {rho!r}")
    cov = check_covariance(cov_coloured_m2, 2, "cov_coloured_m2")
    noise = gtsam.noiseModel.Gaussian.Covariance(max(CHAIN_FLOOR, 1.0 - rho * rho) * cov)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: Any) -> FloatArray:
        ek = values.atVector(this.keys()[0])
        ej = values.atVector(this.keys()[1])
        if jacobians is not None:
            jacobians[0] = np.eye(2)
            jacobians[1] = -rho * np.eye(2)
        out: FloatArray = np.asarray(ek - rho * ej, dtype=np.float64)
        return out

    return gtsam.CustomFactor(noise, [error_key, previous_key], error)


def error_prior(error_key: int, cov_coloured_m2: npt.ArrayLike) -> gtsam.PriorFactorVector:
    """The first error of a chain: e ~ N(0, P)."""
    cov = check_covariance(cov_coloured_m2, 2, "cov_coloured_m2")
    return gtsam.PriorFactorVector(
        error_key, np.zeros(2), gtsam.noiseModel.Gaussian.Covariance(cov)
    )
