"""geonav.localize.cross_date_model: the error model across dates, fitted on known errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geonav.localize.cross_date_model import (
    CrossDateModel,
    fit_cross_date_model,
    fit_map_bias,
    fit_null_margin,
    lag_correlations,
    null_score,
)


def coloured_runs(
    beta: float, rate_per_m: float, step_m: float, n: int, seed: int, sigma_m: float = 1.0
) -> list[tuple[np.ndarray, np.ndarray]]:
    """One run of n fixes: white + Gauss-Markov errors (beta of the variance correlated as
    exp(-rate |motion|)), along and cross independent, every 7th fix missing."""
    rng = np.random.default_rng(seed)
    rho = math.exp(-rate_per_m * step_m)
    col = np.empty((n, 2))
    col[0] = rng.normal(0, 1, 2)
    for i in range(1, n):
        col[i] = rho * col[i - 1] + math.sqrt(1 - rho**2) * rng.normal(0, 1, 2)
    err = sigma_m * (math.sqrt(beta) * col + math.sqrt(1 - beta) * rng.normal(0, 1, (n, 2)))
    err[::7] = np.nan
    var = np.full((n, 2), sigma_m**2)
    return [(err, var)]


def test_lag_correlations_of_a_gauss_markov_error() -> None:
    # beta 0.8, 20 m correlation length, 0.5 m steps: rho_k = 0.8 exp(-k / 40).
    runs = coloured_runs(0.8, 0.05, 0.5, 20_000, seed=1)
    r = lag_correlations(runs, 40)
    assert len(r) == 40
    expected = 0.8 * np.exp(-0.025 * np.arange(1, 41))
    assert np.allclose(r, expected, atol=0.06)


def test_fit_recovers_beta_and_the_decorrelation_from_places_flown_at_other_steps() -> None:
    steps = (0.3, 0.5, 1.2)
    places = [coloured_runs(0.8, 0.05, step, 2_000, seed=s) for s, step in enumerate(steps)]
    beta, rate = fit_cross_date_model(places, list(steps), cov_scale=1.0, max_lag_m=40.0)
    assert beta == pytest.approx(0.8, abs=0.1)
    assert rate == pytest.approx(0.05, rel=0.35)
    # White errors: whatever beta, consecutive fixes' errors hardly correlate.
    white = [coloured_runs(0.05, 5.0, 0.5, 3_000, seed=9)]
    beta_w, rate_w = fit_cross_date_model(white, [0.5], cov_scale=1.0, max_lag_m=10.0)
    assert beta_w * math.exp(-rate_w * 0.5) < 0.1


def test_too_few_fixes_fit_nothing_and_a_bad_scale_is_refused() -> None:
    few = [(np.full((5, 2), np.nan), np.ones((5, 2)))]
    assert all(math.isnan(v) for v in fit_cross_date_model([few], [0.5], 1.0))
    with pytest.raises(ValueError, match="cov_scale"):
        CrossDateModel(0.0)


def test_the_map_bias_is_the_spread_of_the_places_mean_errors() -> None:
    # 40 places, each offset by its own N(0, 0.5^2) per axis, with white errors of 1 m:
    # the fitted sigma is 0.5 m (plus the mean of 500 white errors, 1 / sqrt(500) m).
    rng = np.random.default_rng(3)
    runs = []
    for _ in range(40):
        err = rng.normal(0.0, 0.5, 2) + rng.normal(0.0, 1.0, (500, 2))
        err[::5] = np.nan  # frames without an accepted fix do not count
        runs.append((err, np.ones((500, 2))))
    expected = math.sqrt(0.5**2 + 1.0 / 400)
    assert fit_map_bias(runs) == pytest.approx(expected, rel=0.25)
    unbiased = [(rng.normal(0.0, 1.0, (500, 2)), np.ones((500, 2))) for _ in range(10)]
    assert fit_map_bias(unbiased) < 0.1
    few = [(np.full((5, 2), 3.0), np.ones((5, 2)))]
    assert math.isnan(fit_map_bias(few))
    with pytest.raises(ValueError, match="bias_sigma_m"):
        CrossDateModel(1.0, bias_sigma_m=-0.1)


def test_null_scores_and_the_margin_they_fit() -> None:
    # The localizer's bar is q + margin (q - median): a view at q + 2 (q - median) scores 2,
    # and passes with any margin below 2.
    q, med = 0.4, 0.3
    assert null_score([0.6, 0.4, 0.3], q, med) == pytest.approx([2.0, 0.0, -1.0])
    assert np.all(np.isnan(null_score([0.5], 0.3, 0.3)))  # no spread: no score
    rng = np.random.default_rng(0)
    scores = [rng.normal(0, 1, 5000), rng.normal(0.5, 1, 5000)]
    pooled = np.concatenate(scores)
    margin = fit_null_margin(scores)
    assert np.mean(pooled > margin) == pytest.approx(0.001, abs=0.0005)
    assert fit_null_margin([np.array([-3.0, -2.0])]) == 0.0  # never below the null's q
    assert math.isnan(fit_null_margin([np.array([np.nan])]))
    assert math.isnan(fit_null_margin([]))
    # Views of the right imagery well above the wrong ones: the margin goes halfway from the
    # wrong views' 99.9% to the right views' 5%, so a new place's wrong views, scoring a
    # little higher, are still refused. Overlapping ones leave it where the wrong set it.
    right = [rng.normal(6.0, 1.0, 5000)]
    raised = fit_null_margin(scores, true_scores=right)
    assert raised == pytest.approx(0.5 * (margin + np.quantile(right[0], 0.05)))
    assert margin + 0.5 < raised < np.quantile(right[0], 0.05)
    assert fit_null_margin(scores, true_scores=[rng.normal(1.0, 1.0, 5000)]) == margin
    assert fit_null_margin(scores, true_scores=[np.array([np.nan])]) == margin
