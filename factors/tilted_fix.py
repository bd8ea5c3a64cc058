"""The fix of a camera fixed to the body, warped level under a reference attitude.

A fixed camera's image is levelled before localization under the attitude the graph
predicted (`R_ref`, `geonav.nav.frame_warp`). Where the true attitude R differs, the
levelled image is centred not on the ground below the body but where the ray that
`R_ref` took for straight down really meets the ground. That ray is d = R R_ref^T e_down
in the world, so the localizer reports

    h(X) = p_xy + p_z d_xy / (-d_z)

for the body pose X = (R, p) over the ground plane z = 0 (the camera's lever arm is left
out). h(X) = p_xy where R = R_ref. The factor's error is h(X) - fix, in the world frame,
under the fix's 2x2 covariance, so that the graph moves the attitude rather than the
position where a tilt explains a moved fix (0.7 m per degree at 40 m).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
E_DOWN = np.array([0.0, 0.0, -1.0])


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def tilted_fix_h(
    pose: gtsam.Pose3, levelled_R_world: FloatArray, jacobian: bool = False
) -> tuple[FloatArray, FloatArray | None]:
    """h(X) (2,) and, with `jacobian`, dh/dX (2, 6) in GTSAM's Pose3 tangent [omega, v].

    `levelled_R_world` is R_ref^T (3, 3), R_ref the attitude the image was levelled under.
    """
    R = pose.rotation().matrix()
    p = pose.translation()
    c = levelled_R_world @ E_DOWN  # the reference's down, in the body frame
    d = R @ c
    s = d[:2] / -d[2]
    h = p[:2] + p[2] * s
    if not jacobian:
        return h, None
    ds_dd = np.hstack([np.eye(2) / -d[2], (d[:2] / d[2] ** 2)[:, None]])  # (2, 3)
    dd_domega = -R @ _skew(c)  # R Exp(w) c ~ R c - R [c]x w
    dh_domega = p[2] * ds_dd @ dd_domega
    dh_dv = (np.hstack([np.eye(2), s[:, None]])) @ R  # p(v) = p + R v
    return h, np.hstack([dh_domega, dh_dv])


def _error(
    measured_xy: FloatArray,
    levelled_R_world: FloatArray,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list[FloatArray] | None,
) -> FloatArray:
    pose = values.atPose3(this.keys()[0])
    h, H = tilted_fix_h(pose, levelled_R_world, jacobians is not None)
    if jacobians is not None and H is not None:
        jacobians[0] = H
    return h - measured_xy


def tilted_fix_factor(
    key: int,
    measured_xy: npt.ArrayLike,
    world_R_levelled: npt.ArrayLike,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """The factor on Pose3 `key`: h(X) - measured_xy, levelled under `world_R_levelled`."""
    xy = np.asarray(measured_xy, dtype=np.float64).reshape(2)
    levelled_R_world = np.asarray(world_R_levelled, dtype=np.float64).reshape(3, 3).T.copy()
    fn: Any = partial(_error, xy, levelled_R_world)
    return gtsam.CustomFactor(noise, [key], fn)


def up_factor(
    key: int, body_up: npt.ArrayLike, sigma_rad: float, noise_wrap: Any = None
) -> gtsam.NonlinearFactor:
    """The factor on Pose3 `key`: the world's up is `body_up` in the body frame.

    R body_up = e_z, each of the two directions with `sigma_rad` (GTSAM's AttitudeFactor).

    `noise_wrap` turns the Gaussian noise model into another (a robust loss); None: none.
    """
    noise = gtsam.noiseModel.Isotropic.Sigma(2, float(sigma_rad))
    if noise_wrap is not None:
        noise = noise_wrap(noise)
    up = gtsam.Unit3(np.asarray(body_up, dtype=np.float64).reshape(3))
    return gtsam.AttitudeFactorPose3(key, gtsam.Unit3(np.array([0.0, 0.0, 1.0])), noise, up)
