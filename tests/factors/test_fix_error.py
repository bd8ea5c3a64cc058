"""factors.fix_error: fixes with a Gauss-Markov error state, against numerical Jacobians
and the generalised-least-squares variance of a mean under AR(1) noise."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import E, X
from gtsam.utils.numerical_derivative import numericalDerivative11

from factors.fix_error import error_chain, error_prior, fix_with_error

COV = np.array([[0.04, 0.01], [0.01, 0.02]])  # m^2


def test_fix_jacobians_match_numerical_derivatives() -> None:
    rng = np.random.default_rng(3)
    for _ in range(5):
        pose = gtsam.Pose3(
            gtsam.Rot3.Ypr(*rng.uniform(-3, 3, 1), *rng.uniform(-0.4, 0.4, 2)),
            rng.normal(0, 30, 3),
        )
        e = rng.normal(0, 0.2, 2)
        f = fix_with_error(X(0), E(0), 1.5, -2.0, COV)
        v = gtsam.Values()
        v.insert(X(0), pose)
        v.insert(E(0), e)
        lin = f.linearize(v)
        whiten = gtsam.noiseModel.Gaussian.Covariance(COV)

        def of_pose(p: gtsam.Pose3, f: gtsam.CustomFactor = f, e: np.ndarray = e) -> np.ndarray:
            w = gtsam.Values()
            w.insert(X(0), p)
            w.insert(E(0), e)
            return np.asarray(f.unwhitenedError(w))

        assert np.allclose(
            whiten.Whiten(numericalDerivative11(of_pose, pose)), lin.jacobian()[0][:, :6], atol=1e-6
        )
        assert np.allclose(whiten.Whiten(np.eye(2)), lin.jacobian()[0][:, 6:], atol=1e-9)
        t = pose.translation()
        assert np.allclose(f.unwhitenedError(v), t[:2] + e - [1.5, -2.0])


def _static_fixes_variance(n: int, rho: float, beta: float, sigma: float) -> float:
    """Marginal x variance of a pose seen by n fixes of error white + AR(1)(rho)."""
    cov = sigma**2 * np.eye(2)
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    pose = gtsam.Pose3(gtsam.Rot3(), np.array([3.0, 4.0, 50.0]))
    # rotation and z known; x, y only from the fixes
    g.add(
        gtsam.PriorFactorPose3(
            X(0), pose, gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-6] * 3 + [1e3, 1e3, 1e-6]))
        )
    )
    v.insert(X(0), pose)
    for k in range(n):
        if k == 0:
            g.add(error_prior(E(k), beta * cov))
        else:
            g.add(error_chain(E(k), E(k - 1), rho, beta * cov))
        g.add(fix_with_error(X(0), E(k), 3.0, 4.0, (1 - beta) * cov))
        v.insert(E(k), np.zeros(2))
    est = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    return float(gtsam.Marginals(g, est).marginalCovariance(X(0))[3, 3])


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.9, 1.0])
def test_the_graph_averages_correlated_fixes_as_gls_does(rho: float) -> None:
    """The mean of n fixes with error covariance S has variance 1 / (1^T S^-1 1)."""
    n, beta, sigma = 12, 0.8, 0.1
    lag = np.abs(np.subtract.outer(np.arange(n), np.arange(n)))
    s = sigma**2 * ((1 - beta) * np.eye(n) + beta * rho**lag)
    gls = 1.0 / float(np.ones(n) @ np.linalg.solve(s, np.ones(n)))
    assert _static_fixes_variance(n, rho, beta, sigma) == pytest.approx(gls, rel=1e-3)
    if rho == 1.0:  # the same error every time: the white part averages, the rest not
        assert gls > beta * sigma**2


def test_rho_outside_zero_one_is_refused() -> None:
    with pytest.raises(ValueError, match="rho"):
        error_chain(E(1), E(0), 1.2, COV)
