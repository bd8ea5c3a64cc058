"""factors.fix_error: fixes with a Gauss-Markov error state, against numerical Jacobians
and the generalised-least-squares variance of a mean under AR(1) noise."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import E, W, X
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


def _pinned_pose() -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """A graph with one pose at (3, 4, 50) m: rotation and z known, x and y free."""
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    pose = gtsam.Pose3(gtsam.Rot3(), np.array([3.0, 4.0, 50.0]))
    g.add(
        gtsam.PriorFactorPose3(
            X(0), pose, gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-6] * 3 + [1e3, 1e3, 1e-6]))
        )
    )
    v.insert(X(0), pose)
    return g, v


def _static_fixes_variance(n: int, rho: float, beta: float, sigma: float) -> float:
    """Marginal x variance of a pose seen by n fixes of error white + AR(1)(rho)."""
    cov = sigma**2 * np.eye(2)
    g, v = _pinned_pose()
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


def test_two_error_states_add_and_average_as_gls_does() -> None:
    """z = t + e + w + white, e and w chained with their own rho: the graph's variance of
    the position is generalised least squares under the summed covariance."""
    n, sigma = 10, 0.1
    parts = {"e": (0.5, 0.6), "w": (0.3, 0.99)}  # fraction, rho
    lag = np.abs(np.subtract.outer(np.arange(n), np.arange(n)))
    white = 1.0 - sum(f for f, _ in parts.values())
    s = sigma**2 * (white * np.eye(n) + sum(f * r**lag for f, r in parts.values()))
    gls = 1.0 / float(np.ones(n) @ np.linalg.solve(s, np.ones(n)))
    cov = sigma**2 * np.eye(2)
    g, v = _pinned_pose()
    for k in range(n):
        for sym, (frac, rho) in zip((E, W), parts.values(), strict=True):
            if k == 0:
                g.add(error_prior(sym(k), frac * cov))
            else:
                g.add(error_chain(sym(k), sym(k - 1), rho, frac * cov))
            v.insert(sym(k), np.zeros(2))
        g.add(fix_with_error(X(0), [E(k), W(k)], 3.0, 4.0, white * cov))
    est = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    var = float(gtsam.Marginals(g, est).marginalCovariance(X(0))[3, 3])
    assert var == pytest.approx(gls, rel=1e-3)
    # the error is the sum of both states
    f = fix_with_error(X(0), [E(0), W(0)], 1.0, 2.0, cov)
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose3(gtsam.Rot3(), np.array([3.0, 4.0, 50.0])))
    vals.insert(E(0), np.array([0.1, -0.2]))
    vals.insert(W(0), np.array([0.05, 0.3]))
    assert np.allclose(f.unwhitenedError(vals), [3.0 + 0.15 - 1.0, 4.0 + 0.1 - 2.0])
    lin = f.linearize(vals)
    assert np.allclose(lin.jacobian()[0][:, 6:8], lin.jacobian()[0][:, 8:10])
    with pytest.raises(ValueError, match="error key"):
        fix_with_error(X(0), [], 1.0, 2.0, cov)


def test_rho_outside_zero_one_is_refused() -> None:
    with pytest.raises(ValueError, match="rho"):
        error_chain(E(1), E(0), 1.2, COV)
