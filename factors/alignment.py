"""Initial heading from position fixes and IMU motion (numpy only).

Least squares on fixes ``f_k`` at times ``t_k`` (relative to the first) and the
displacements ``a_k`` the IMU predicts with roll and pitch known and yaw 0 (the yaw-free
frame): ``f_k = p0 + v0 t_k + 1/2 q t_k^2 + Rz(yaw) a_k``, linear in
(p0, v0, q, cos yaw, sin yaw). A static start has v0 = q = 0; otherwise q absorbs a
constant tilt error and accelerometer bias. Without IMU information beyond constant
acceleration, `track_heading` gives the direction of travel instead.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def solve_heading(
    t_s: FloatArray,
    fix_xy: FloatArray,
    fix_std: FloatArray,
    imu_xy: FloatArray,
    static: bool,
) -> tuple[float, float, FloatArray, FloatArray] | None:
    """Least-squares heading: fix = p0 + v0 t + q t^2 / 2 + Rz(yaw) imu_xy.

    Args:
        t_s: (N,) fix times since the first [s].
        fix_xy: (N, 2) fixes, world x, y [m].
        fix_std: (N, 2) their standard deviations [m].
        imu_xy: (N, 2) IMU-predicted displacement in the yaw-free frame [m].
        static: The start is static (v0 = q = 0).

    Returns:
        yaw [rad], its sigma [rad], p0 (2,) [m], v0 (2,) [m/s]; None if not solvable.
    """
    n = len(t_s)
    cols = 4 if static else 8
    if 2 * n <= cols + 2:
        return None
    a = np.zeros((2 * n, cols))
    a[0::2, 0] = 1.0
    a[1::2, 1] = 1.0
    cs = slice(2, 4) if static else slice(6, 8)
    a[0::2, cs.start] = imu_xy[:, 0]
    a[0::2, cs.start + 1] = -imu_xy[:, 1]
    a[1::2, cs.start] = imu_xy[:, 1]
    a[1::2, cs.start + 1] = imu_xy[:, 0]
    if not static:
        a[0::2, 2] = t_s
        a[1::2, 3] = t_s
        a[0::2, 4] = 0.5 * t_s**2
        a[1::2, 5] = 0.5 * t_s**2
    b = fix_xy.reshape(-1)
    w = 1.0 / fix_std.reshape(-1)
    aw, bw = a * w[:, None], b * w
    normal = aw.T @ aw
    if np.linalg.cond(normal) > 1e12:
        return None
    theta = np.linalg.solve(normal, aw.T @ bw)
    resid = bw - aw @ theta
    scale = max(1.0, float(resid @ resid) / max(1, 2 * n - cols))
    cov = np.linalg.inv(normal) * scale
    c, s = theta[cs]
    r2 = c * c + s * s
    if not 0.25 < r2 < 2.25:
        return None
    jac = np.array([-s, c]) / r2
    sigma = math.sqrt(float(jac @ cov[cs, cs] @ jac))
    v0 = np.zeros(2) if static else np.asarray(theta[2:4], dtype=np.float64)
    return math.atan2(s, c), sigma, np.asarray(theta[0:2], dtype=np.float64), v0


def track_heading(t_s: FloatArray, fix_xy: FloatArray) -> tuple[float, FloatArray, FloatArray]:
    """Direction of travel from a straight-line fit of the fixes: yaw, p0 (2,), v (2,)."""
    a = np.column_stack([np.ones_like(t_s), t_s])
    coef, *_ = np.linalg.lstsq(a, fix_xy, rcond=None)
    p0, v = coef[0], coef[1]
    return math.atan2(v[1], v[0]), p0, v


def imu_informative(t_s: FloatArray, imu_xy: FloatArray, min_m: float = 1.0) -> bool:
    """Whether the IMU displacement departs from constant acceleration by over `min_m` [m].

    Only that part tells the heading when the initial velocity is unknown.
    """
    a = np.column_stack([np.ones_like(t_s), t_s, t_s**2])
    coef, *_ = np.linalg.lstsq(a, imu_xy, rcond=None)
    return float(np.max(np.hypot(*(imu_xy - a @ coef).T))) > min_m
