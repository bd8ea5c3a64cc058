"""factors.kernel_pose: the built-in pair and the exact CustomFactor on (x, y, yaw), the gate."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11
from scipy.stats import chi2

from factors.errors import DegenerateCovarianceError
from factors.kernel_pose import (
    KernelPoseFactor,
    chi2_cdf,
    chi2_quantile,
    gate,
    heading_with_altitude,
)
from factors.noise_models import wrap_angle, yaw_of

KEY = gtsam.symbol("x", 7)
COV = np.array([[4.0, 1.2, 0.0], [1.2, 1.0, 0.0], [0.0, 0.0, 0.02]])  # m^2, rad^2
COV_CROSS = np.array([[4.0, 1.2, 0.1], [1.2, 1.0, -0.05], [0.1, -0.05, 0.02]])


def values_of(pose: gtsam.Pose3) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(KEY, pose)
    return v


def tilted(yaw: float, xyz: tuple[float, float, float] = (10.0, -5.0, 40.0)) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Ypr(yaw, 0.25, -0.35), np.array(xyz))


def whitened_d2(factors: list[gtsam.NonlinearFactor], pose: gtsam.Pose3) -> float:
    return float(sum(2 * f.error(values_of(pose)) for f in factors))


def test_built_in_error_is_zero_at_the_measurement() -> None:
    truth = tilted(3.0)
    fix = KernelPoseFactor(10.0, -5.0, 3.0, COV)
    factors = fix.built_in(KEY, truth.rotation())
    assert len(factors) == 2
    assert whitened_d2(factors, truth) == pytest.approx(0.0, abs=1e-18)
    # z is left alone; roll and pitch to second order (the yaw prior is centred on the
    # reference's roll and pitch, the prediction's, which moves little after it).
    higher = gtsam.Pose3(truth.rotation(), np.array([10.0, -5.0, 3.0]))
    assert whitened_d2(factors, higher) == pytest.approx(0.0, abs=1e-18)
    r = truth.rotation()
    for d in (1e-3, 1e-2):
        other = gtsam.Pose3(gtsam.Rot3.Ypr(3.0, r.pitch() + d, r.roll() - d), truth.translation())
        assert whitened_d2(factors, other) < (2 * d) ** 4 / COV[2, 2]


@pytest.mark.parametrize("yaw_true", [0.4, math.pi - 0.01, -math.pi + 0.01])
def test_built_in_whitened_error_is_the_enu_mahalanobis_distance(yaw_true: float) -> None:
    # A tilted pose, off in x, y and (across +-pi) in yaw; roll and pitch as the reference.
    pose = tilted(yaw_true, (11.5, -6.2, 40.0))
    fix = KernelPoseFactor(10.0, -5.0, wrap_angle(yaw_true + 0.15), COV_CROSS)
    d_xy = np.array([1.5, -1.2])
    d_yaw = -0.15
    # The split drops the xy-yaw cross terms: by hand with the block-diagonal covariance.
    expected = d_xy @ np.linalg.solve(COV_CROSS[:2, :2], d_xy) + d_yaw**2 / COV_CROSS[2, 2]
    got = whitened_d2(fix.built_in(KEY, pose.rotation()), pose)
    assert got == pytest.approx(expected, rel=1e-9)
    # The exact factor keeps them: the full Mahalanobis distance.
    d = np.array([*d_xy, d_yaw])
    full = d @ np.linalg.solve(COV_CROSS, d)
    assert 2 * fix.exact(KEY).error(values_of(pose)) == pytest.approx(full, rel=1e-9)


def test_built_in_and_exact_agree_without_cross_covariance() -> None:
    rng = np.random.default_rng(0)
    fix = KernelPoseFactor(10.0, -5.0, 2.9, COV)
    ref = tilted(2.9).rotation()
    built_in, exact = fix.built_in(KEY, ref), fix.exact(KEY)
    for _ in range(20):
        # Any x, y, z and yaw (roll and pitch as the reference): equal to rounding.
        yaw = rng.uniform(-math.pi, math.pi)
        pose = gtsam.Pose3(gtsam.Rot3.Ypr(yaw, ref.pitch(), ref.roll()), rng.normal(0, 5, 3))
        assert whitened_d2(built_in, pose) == pytest.approx(
            2 * exact.error(values_of(pose)), rel=1e-9
        )


def test_exact_factor_jacobian_matches_numerical_derivative() -> None:
    rng = np.random.default_rng(1)
    for yaw in (math.pi - 1e-3, -math.pi + 1e-3, 0.7, -2.2):
        for dim in (2, 3):
            pose = gtsam.Pose3(
                gtsam.Rot3.Ypr(yaw, rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)),
                rng.normal(0, 20, 3),
            )
            fix = KernelPoseFactor(1.0, 2.0, None if dim == 2 else -yaw, COV[:dim, :dim], loss=None)
            factor = fix.exact(KEY)
            jac = factor.linearize(values_of(pose)).jacobian()[0]
            whiten = gtsam.noiseModel.Gaussian.Covariance(COV[:dim, :dim])

            def err(p: gtsam.Pose3, f: gtsam.CustomFactor = factor) -> np.ndarray:
                return np.asarray(f.unwhitenedError(values_of(p)))

            num = numericalDerivative11(err, pose)
            assert np.allclose(whiten.Whiten(num), jac, atol=1e-6)


def test_heading_with_altitude_jacobian_matches_numerical_derivative() -> None:
    rng = np.random.default_rng(4)
    for yaw in (math.pi - 1e-3, -math.pi + 1e-3, 0.7, -2.2):
        pose = gtsam.Pose3(
            gtsam.Rot3.Ypr(yaw, rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)),
            rng.normal(0, 20, 3),
        )
        factor = heading_with_altitude(KEY, -yaw, 0.01, 0.013, 41.0)
        jac = factor.linearize(values_of(pose)).jacobian()[0]

        def err(p: gtsam.Pose3, f: gtsam.CustomFactor = factor) -> np.ndarray:
            return np.asarray(f.unwhitenedError(values_of(p)))

        num = numericalDerivative11(err, pose)
        assert np.allclose(num / 0.01, jac, atol=1e-6)


def test_heading_with_altitude_is_the_heading_off_by_k_per_metre() -> None:
    # The body at z = 39.5 m, the image magnified as if from 40 m: a fix erring by
    # k * 0.5 m is exact, and the error is zero there and only there.
    k, sigma = 0.013, 0.004
    pose = tilted(0.3, (10.0, -5.0, 39.5))
    exact = heading_with_altitude(KEY, 0.3 + k * 0.5, sigma, k, 40.0)
    assert exact.error(values_of(pose)) == pytest.approx(0.0, abs=1e-18)
    plain = heading_with_altitude(KEY, 0.3 + k * 0.5, sigma, 0.0, 40.0)
    assert 2 * plain.error(values_of(pose)) == pytest.approx((k * 0.5 / sigma) ** 2)
    # k = 0: the built-in yaw prior's error (roll and pitch as its reference)
    fix = KernelPoseFactor(10.0, -5.0, 0.35, np.diag([1.0, 1.0, sigma**2]))
    yaw_prior = fix.built_in(KEY, pose.rotation())[1]
    none = heading_with_altitude(KEY, 0.35, sigma, 0.0, 40.0)
    assert none.error(values_of(pose)) == pytest.approx(yaw_prior.error(values_of(pose)))
    with pytest.raises(ValueError, match="sigma > 0"):
        heading_with_altitude(KEY, 0.3, 0.0, k, 40.0)


def test_position_only_fix_is_one_translation_prior() -> None:
    fix = KernelPoseFactor(3.0, 4.0, None, COV[:2, :2], loss="huber")
    (factor,) = fix.built_in(KEY, gtsam.Rot3())
    assert isinstance(factor, gtsam.PoseTranslationPrior3D)
    assert fix.dim == 2 and np.array_equal(fix.mean, [3.0, 4.0])


def test_fix_with_a_bad_covariance_is_refused() -> None:
    with pytest.raises(DegenerateCovarianceError):
        KernelPoseFactor(0.0, 0.0, 0.0, np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="must be"):
        KernelPoseFactor(0.0, 0.0, None, np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        KernelPoseFactor(math.nan, 0.0, None, np.eye(2))


def test_robust_loss_bounds_the_pull_of_an_outlier() -> None:
    pose = tilted(0.0)
    far = gtsam.Pose3(pose.rotation(), pose.translation() + np.array([50.0, 0.0, 0.0]))
    gauss = KernelPoseFactor(10.0, -5.0, None, np.eye(2)).built_in(KEY, pose.rotation())[0]
    huber = KernelPoseFactor(10.0, -5.0, None, np.eye(2), loss="huber", loss_k=3.0)
    factor = huber.built_in(KEY, pose.rotation())[0]
    assert factor.error(values_of(far)) < 0.2 * gauss.error(values_of(far))


def test_gate_accepts_within_and_rejects_beyond_the_chi2_bound() -> None:
    p_cov, f_cov = np.diag([1.0, 1.0, 0.01]), np.diag([1.0, 1.0, 0.01])
    ok = gate([0.0, 0.0, 3.1], p_cov, [1.0, -1.0, -3.1], f_cov, 0.999)
    # yaw wraps: 3.1 and -3.1 are 0.083 rad apart, not 6.2
    assert ok.accepted and ok.dof == 3
    d = np.array([1.0, -1.0, 2 * math.pi - 6.2])
    assert ok.d2 == pytest.approx(d @ np.linalg.solve(p_cov + f_cov, d))
    assert ok.threshold == pytest.approx(chi2.ppf(0.999, 3))
    bad = gate([0.0, 0.0], np.eye(2), [5.0, 5.0], np.eye(2), 0.999)
    assert not bad.accepted and bad.d2 == pytest.approx(25.0)


def test_gate_passes_the_right_fraction_of_consistent_fixes() -> None:
    rng = np.random.default_rng(2)
    cov = np.array([[2.0, 0.5], [0.5, 1.0]])
    fixes = rng.multivariate_normal(np.zeros(2), 2 * cov, 4000)
    passed = np.mean([gate([0, 0], cov, f, cov, 0.9).accepted for f in fixes])
    assert passed == pytest.approx(0.9, abs=0.015)


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 7])
def test_chi2_matches_scipy(dof: int) -> None:
    for x in (0.1, 1.0, 5.0, 20.0):
        assert chi2_cdf(x, dof) == pytest.approx(chi2.cdf(x, dof), abs=1e-12)
    for p in (0.5, 0.95, 0.9999):
        assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-8)


def test_yaw_of_is_heading_of_body_x() -> None:
    assert yaw_of(gtsam.Rot3.Ypr(-2.5, 0.3, 0.2)) == pytest.approx(-2.5)
