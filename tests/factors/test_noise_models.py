"""factors.noise_models: body-frame Pose3 marginals <-> world ENU, checked three ways."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from factors.errors import DegenerateCovarianceError
from factors.noise_models import (
    check_covariance,
    is_valid_covariance,
    pose_cov_body,
    pose_cov_world,
    pose_prior_noise_enu,
    position_cov_enu,
    robust,
    sqrt_information,
    upper_sqrt_information,
    wrap_angle,
    xyyaw_cov_enu,
    xyyaw_jacobian,
    yaw_gradient,
    yaw_of,
    yaw_variance,
)


def random_pose(rng: np.random.Generator, yaw: float | None = None) -> gtsam.Pose3:
    y = rng.uniform(-math.pi, math.pi) if yaw is None else yaw
    rot = gtsam.Rot3.Ypr(y, rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4))
    return gtsam.Pose3(rot, rng.normal(0, 50, 3))


def random_cov(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return a @ a.T + 0.1 * np.eye(n)


def test_check_covariance_rejects_what_no_noise_model_takes() -> None:
    good = np.array([[2.0, 0.5], [0.5, 1.0]])
    assert np.array_equal(check_covariance(good, 2), good)
    assert is_valid_covariance(good, 2)
    for bad in (
        np.array([[1.0, np.nan], [np.nan, 1.0]]),
        np.array([[1.0, 0.5], [0.4, 1.0]]),  # not symmetric
        np.array([[1.0, 2.0], [2.0, 1.0]]),  # indefinite
        np.zeros((2, 2)),
    ):
        with pytest.raises(DegenerateCovarianceError):
            check_covariance(bad, 2)
        assert not is_valid_covariance(bad, 2)
    with pytest.raises(ValueError, match="must be"):
        check_covariance(np.eye(3), 2)


def test_sqrt_information_is_upper_and_inverts_the_covariance() -> None:
    cov = random_cov(np.random.default_rng(0), 3)
    r = sqrt_information(cov)
    assert np.allclose(np.tril(r, -1), 0)
    assert np.allclose(r.T @ r, np.linalg.inv(cov))
    rows = np.random.default_rng(1).normal(size=(2, 5))
    u = upper_sqrt_information(rows, 5)
    assert u.shape == (5, 5) and np.allclose(np.tril(u, -1), 0)
    assert np.allclose(u.T @ u, rows.T @ rows)


def test_yaw_gradient_matches_numerical_derivative() -> None:
    rng = np.random.default_rng(2)
    for yaw in (0.3, math.pi - 1e-3, -math.pi + 1e-3, 2.0):
        rot = random_pose(rng, yaw).rotation()
        num = numericalDerivative11(lambda r: np.array([yaw_of(r)]), rot)
        assert np.allclose(num[0], yaw_gradient(rot), atol=1e-6)
        # In Euler angles: [0, sin(roll), cos(roll)] / cos(pitch).
        expected = np.array([0.0, math.sin(rot.roll()), math.cos(rot.roll())]) / math.cos(
            rot.pitch()
        )
        assert np.allclose(yaw_gradient(rot), expected)


def test_xyyaw_jacobian_matches_numerical_derivative() -> None:
    rng = np.random.default_rng(3)
    for yaw in (0.5, math.pi - 1e-4, -math.pi + 1e-4, -2.0, 1.0):
        pose = random_pose(rng, yaw)

        def xyyaw(p: gtsam.Pose3, yaw: float = yaw) -> np.ndarray:
            t = p.translation()  # yaw unwrapped around the pose's own, across +-pi
            return np.array([t[0], t[1], yaw + wrap_angle(yaw_of(p.rotation()) - yaw)])

        num = numericalDerivative11(xyyaw, pose)
        assert np.allclose(num, xyyaw_jacobian(pose), atol=1e-6)


def test_known_answer_pose_rotated_90_deg() -> None:
    # Body x (forward) points north: body sigmas 2 m forward, 1 m left, 0.5 m up become
    # 2 m north, 1 m east, 0.5 m up.
    pose = gtsam.Pose3(gtsam.Rot3.Yaw(math.pi / 2), np.array([10.0, 20.0, 30.0]))
    cov = np.diag([0.01, 0.02, 0.03, 4.0, 1.0, 0.25])
    assert np.allclose(position_cov_enu(pose, cov), np.diag([1.0, 4.0, 0.25]))
    assert yaw_variance(pose, cov) == pytest.approx(0.03)
    xyy = xyyaw_cov_enu(pose, cov)
    assert np.allclose(xyy, np.diag([1.0, 4.0, 0.03]))
    world = pose_cov_world(pose, cov)
    assert np.allclose(np.diag(world), [0.02, 0.01, 0.03, 1.0, 4.0, 0.25])


def test_world_body_round_trip() -> None:
    rng = np.random.default_rng(4)
    for _ in range(10):
        pose, cov = random_pose(rng), random_cov(rng, 6)
        world = pose_cov_world(pose, cov)
        assert np.allclose(pose_cov_body(pose, world), cov)
        assert np.allclose(world[3:, 3:], position_cov_enu(pose, cov))


def test_monte_carlo_matches_the_first_order_conversion() -> None:
    # Perturb a tilted pose in its body frame (GTSAM's retract) and look at the world.
    rng = np.random.default_rng(5)
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(2.5, 0.2, -0.3), np.array([1.0, 2.0, 3.0]))
    sig = np.array([0.01, 0.02, 0.03, 0.5, 0.1, 0.3])
    corr = np.eye(6)
    corr[3, 4] = corr[4, 3] = 0.6
    corr[2, 3] = corr[3, 2] = -0.4
    cov = np.outer(sig, sig) * corr
    samples = rng.multivariate_normal(np.zeros(6), cov, 20000)
    xyz, yaws = [], []
    yaw0 = yaw_of(pose.rotation())
    for xi in samples:
        p = pose.retract(xi)
        xyz.append(p.translation())
        yaws.append(yaw0 + wrap_angle(yaw_of(p.rotation()) - yaw0))
    xyz_a, yaw_a = np.array(xyz), np.array(yaws)
    mc = np.cov(np.column_stack([xyz_a[:, :2], yaw_a]).T)
    assert np.allclose(mc, xyyaw_cov_enu(pose, cov), rtol=0.05, atol=1e-4)
    assert np.allclose(np.cov(xyz_a.T), position_cov_enu(pose, cov), rtol=0.05, atol=1e-3)


def test_pose_prior_from_enu_weighs_world_xy_and_yaw_only() -> None:
    rng = np.random.default_rng(6)
    pose = random_pose(rng, yaw=-3.0)
    cov = np.array([[4.0, 1.0, 0.05], [1.0, 2.0, -0.02], [0.05, -0.02, 0.01]])
    factor = gtsam.PriorFactorPose3(1, pose, pose_prior_noise_enu(pose, cov))
    for _ in range(5):
        xi = rng.normal(0, 1e-4, 6)  # small: the noise is first order
        moved = pose.retract(xi)
        v = gtsam.Values()
        v.insert(1, moved)
        d = xyyaw_jacobian(pose) @ xi
        assert 2 * factor.error(v) == pytest.approx(d @ np.linalg.solve(cov, d), rel=1e-3)
    # z, roll and pitch carry no weight (to first order).
    r = pose.rotation()
    tilted = gtsam.Rot3.Ypr(r.yaw(), r.pitch() + 1e-3, r.roll() - 1e-3)
    up = gtsam.Pose3(tilted, pose.translation() + np.array([0.0, 0.0, 0.5]))
    v2 = gtsam.Values()
    v2.insert(1, up)
    assert 2 * factor.error(v2) < 1e-6  # a 1 mrad yaw error alone would give 1e-4
    xy_only = pose_prior_noise_enu(pose, cov[:2, :2])
    assert xy_only.dim() == 6


def test_robust_wraps_and_rejects_bad_names() -> None:
    base = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    assert robust(base, None) is base
    for name in ("huber", "cauchy"):
        assert isinstance(robust(base, name, 2.0), gtsam.noiseModel.Robust)
    with pytest.raises(ValueError, match="robust loss"):
        robust(base, "tukey")
    with pytest.raises(ValueError, match="robust k"):
        robust(base, "huber", 0.0)
