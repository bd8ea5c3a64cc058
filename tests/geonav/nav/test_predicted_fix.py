"""geonav.nav.predicted_fix: the expected fix and its covariance, against sampling."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from factors.imu import ImuNoise, preintegration_params
from factors.noise_models import wrap_angle, yaw_of
from geonav.nav.predicted_fix import predicted_fix


def _pim() -> gtsam.PreintegratedCombinedMeasurements:
    noise = ImuNoise(1e-4, 1e-5, 1e-3, 1e-4)
    pim = gtsam.PreintegratedCombinedMeasurements(
        preintegration_params(noise, None, 9.81), gtsam.imuBias.ConstantBias()
    )
    for _ in range(100):  # 0.5 s turning and accelerating
        pim.integrateMeasurement(np.array([0.0, 0.05, 0.4]), np.array([1.0, 0.5, 9.81]), 0.005)
    return pim


def test_the_prediction_covariance_is_that_of_sampled_states() -> None:
    pim = _pim()
    bias = gtsam.imuBias.ConstantBias()
    state = gtsam.NavState(
        gtsam.Pose3(gtsam.Rot3.Ypr(0.7, 0.05, -0.03), np.array([10.0, -4.0, 40.0])),
        np.array([3.0, 1.0, 0.2]),
    )
    rng = np.random.default_rng(3)
    a = rng.normal(0, 1, (11, 11))
    joint = 0.01 * a @ a.T + np.diag([1e-4] * 3 + [0.04] * 3 + [0.01] * 3 + [0.25] * 2)
    e = np.array([0.3, -0.2])
    rho, beta = 0.8, 0.9
    fix_cov = np.diag([0.5, 0.3, 0.01])
    zero = np.zeros((3, 3))
    out = predicted_fix(pim, state, bias, joint, e, rho, beta, fix_cov, zero)

    # Sample the states from the joint, predict each, and compare the spread.
    chol = np.linalg.cholesky(joint)
    samples = []
    for d in (chol @ rng.normal(0, 1, (11, 20000))).T * 0.05:  # small: the linear regime
        pose = state.pose().retract(d[:6])
        p = pim.predict(gtsam.NavState(pose, state.velocity() + d[6:9]), bias).pose()
        samples.append([p.x(), p.y(), yaw_of(p.rotation()), *(e + d[9:])])
    s = np.array(samples)
    z = np.column_stack([s[:, 0] + rho * s[:, 3], s[:, 1] + rho * s[:, 4], s[:, 2]])
    mean0 = pim.predict(state, bias).pose()
    assert out.mean[0] == pytest.approx(mean0.x() + rho * e[0], abs=1e-9)
    assert out.mean[2] == pytest.approx(yaw_of(mean0.rotation()), abs=1e-9)
    dz = z - out.mean
    dz[:, 2] = [wrap_angle(v) for v in dz[:, 2]]
    sampled = np.cov(dz.T) / 0.05**2
    assert np.allclose(sampled, out.cov, rtol=0.05, atol=0.01 * np.max(np.diag(out.cov)))
    # The fix's fresh error: (1 - beta rho^2) of its position covariance, its yaw unchanged.
    assert out.cov_fix[0, 0] == pytest.approx(0.5 * (1 - beta * rho**2))
    assert out.cov_fix[2, 2] == pytest.approx(0.01)


def test_position_only_fixes_get_a_2x2_prediction() -> None:
    pim = _pim()
    state = gtsam.NavState(gtsam.Pose3(), np.zeros(3))
    out = predicted_fix(
        pim,
        state,
        gtsam.imuBias.ConstantBias(),
        np.eye(11) * 0.01,
        np.zeros(2),
        0.5,
        0.9,
        np.eye(2),
        np.eye(3) * 1e-3,
    )
    assert out.mean.shape == (2,) and out.cov.shape == (2, 2) and out.cov_fix.shape == (2, 2)
    assert math.isfinite(float(out.cov.sum()))
