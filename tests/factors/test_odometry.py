"""factors.odometry: relative-motion factors in GTSAM's convention and from planar motion."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from factors.odometry import odometry_factor, planar_odometry_factor


def error_of(factor: gtsam.NonlinearFactor, a: gtsam.Pose3, b: gtsam.Pose3) -> float:
    v = gtsam.Values()
    v.insert(1, a)
    v.insert(2, b)
    return 2 * factor.error(v)


def test_planar_error_is_zero_at_the_measurement_and_mahalanobis_nearby() -> None:
    world_T_i = gtsam.Pose3(gtsam.Rot3.Ypr(2.0, 0.0, 0.0), np.array([5.0, -3.0, 40.0]))
    dx, dy, dyaw = 4.0, 0.5, 0.6
    i_T_j = gtsam.Pose3(gtsam.Rot3.Rz(dyaw), np.array([dx, dy, 0.0]))
    cov = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, -0.001], [0.002, -0.001, 0.0004]])
    f = planar_odometry_factor(1, 2, dx, dy, dyaw, cov)
    assert error_of(f, world_T_i, world_T_i * i_T_j) == pytest.approx(0.0, abs=1e-18)
    # Move j by small amounts in i's planar frame: the error is their Mahalanobis distance
    # under cov, stated in the frame of i.
    rng = np.random.default_rng(0)
    for _ in range(5):
        d = rng.normal(0, 1e-3, 3)
        moved = gtsam.Pose3(gtsam.Rot3.Rz(dyaw + d[2]), np.array([dx + d[0], dy + d[1], 0.0]))
        got = error_of(f, world_T_i, world_T_i * moved)
        assert got == pytest.approx(d @ np.linalg.solve(cov, d), rel=1e-3)
    # z and tilt are loose: 1 m up costs (1 / 10 m)^2.
    up = gtsam.Pose3(gtsam.Rot3.Rz(dyaw), np.array([dx, dy, 1.0]))
    assert error_of(f, world_T_i, world_T_i * up) == pytest.approx(0.01, rel=1e-6)


def test_general_odometry_uses_gtsam_tangent_convention() -> None:
    a = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.1, -0.2), np.array([1.0, 2.0, 3.0]))
    rel = gtsam.Pose3(gtsam.Rot3.Ypr(0.1, 0.02, 0.01), np.array([2.0, 0.1, -0.1]))
    cov = np.diag([1e-4, 1e-4, 4e-4, 0.01, 0.02, 0.05])
    f = odometry_factor(1, 2, rel, cov)
    xi = np.array([0.001, -0.002, 0.003, 0.05, -0.02, 0.01])
    b = a * rel * gtsam.Pose3.Expmap(xi)
    assert error_of(f, a, b) == pytest.approx(xi @ np.linalg.solve(cov, xi), rel=1e-6)
    with pytest.raises(ValueError):
        planar_odometry_factor(1, 2, math.nan, 0.0, 0.0, np.eye(3))
