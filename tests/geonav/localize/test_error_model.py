"""The fix error model fitted back from errors of a known model."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from geonav.localize.error_model import (
    VIEW_PAIR_DISTANCES_M,
    fit_error_model,
    fit_view_model,
    fix_kappa,
    heading_scales,
    turn_factor,
    window_nees,
)


def test_view_model_fit_recovers_the_view_part() -> None:
    """Pair correlations made from a known (v, l) beside a coloured share come back."""
    d = np.asarray(VIEW_PAIR_DISTANCES_M)
    coloured = 0.2 * np.exp(-2.0 * d)
    corr = coloured + 0.5 * np.exp(-d / 0.15)
    v, ell = fit_view_model(list(corr), list(coloured), 0.2)
    assert v == pytest.approx(0.5, abs=1e-9) and ell == pytest.approx(0.15, rel=0.03)
    # explained by the coloured part already (turku: the pairs correlate less than beta)
    v0, ell0 = fit_view_model(list(coloured - 0.1), list(coloured), 0.6)
    assert v0 == 0.0 and np.isnan(ell0)
    # never more than VIEW_SHARED_MAX with the coloured part
    assert fit_view_model([1.0] * len(d), [0.0] * len(d), 0.3)[0] == pytest.approx(0.5)
    assert fit_view_model([1.0] * len(d), [0.0] * len(d), 0.85)[0] == 0.0
    assert all(np.isnan(fit_view_model([], [], 0.3)))


def test_heading_scales_recover_the_altitude_coefficient() -> None:
    """Heading errors k dz + n with known k and sigmas: k and both scales come back."""
    rng = np.random.default_rng(2)
    n, k = 4000, math.radians(0.7)
    dz = rng.normal(0, 0.2, n)
    sd = rng.uniform(0.002, 0.006, n)  # the fixes' own sigmas, twice the true errors
    e = k * dz + 0.5 * sd * rng.normal(size=n)
    scale, k_fit, given = heading_scales(list(e), list(sd), list(dz))
    assert k_fit == pytest.approx(k, rel=0.05)
    assert given == pytest.approx(0.25, rel=0.06)
    expected = 0.25 + float(np.mean((k * dz / sd) ** 2))
    assert scale == pytest.approx(expected, rel=0.06)
    # at the map's altitude (dz = 0) and with too few fixes there is no k
    assert np.isnan(heading_scales(list(e), list(sd), [0.0] * n)[1])
    assert np.isnan(heading_scales(list(e[:5]), list(sd[:5]), list(dz[:5]))[1])
    assert all(np.isnan(heading_scales([], [], [])))


def _model_runs(
    beta: float, rho: float, runs: int, length: int, rng: np.random.Generator
) -> list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]]:
    """Runs of white + AR(1) errors (along, cross) of unit variance, and their variances."""
    out = []
    for _ in range(runs):
        col = np.zeros((length, 2))
        col[0] = rng.normal(size=2)
        for i in range(1, length):
            col[i] = rho * col[i - 1] + math.sqrt(1 - rho**2) * rng.normal(size=2)
        e = math.sqrt(beta) * col + math.sqrt(1 - beta) * rng.normal(size=(length, 2))
        out.append((e, np.ones((length, 2))))
    return out


def test_error_model_fit_recovers_beta_and_the_rates() -> None:
    """Sequences of white + AR(1) errors with known (beta, a, c): the fit finds them
    again from each set's correlations at every lag, as the calibration measures them."""
    rng = np.random.default_rng(0)
    beta_true, a_true, c_true, step, lags = 0.7, 1.5, 12.0, 0.465, 8
    rhos, cross, steps = [], [], []
    for st, dc in ((step, 0.0), (step, 0.02), (step, 0.08), (0.4 * step, 0.02)):
        rho = math.exp(-(a_true * st + c_true * dc))
        n = 400_000
        w = rng.normal(size=n) * math.sqrt(1 - rho**2)
        col = np.zeros(n)
        for i in range(1, n):
            col[i] = rho * col[i - 1] + w[i]
        e = math.sqrt(beta_true) * col + math.sqrt(1 - beta_true) * rng.normal(size=n)
        rhos.append([float(np.mean(e[:-k] * e[k:]) / np.mean(e * e)) for k in range(1, lags + 1)])
        cross.append(dc)
        steps.append(st)
    beta, a, c = fit_error_model(rhos, steps, cross)
    assert beta == pytest.approx(beta_true, abs=0.05)
    assert a == pytest.approx(a_true, rel=0.15)
    assert c == pytest.approx(c_true, rel=0.15)
    assert all(math.isnan(v) for v in fit_error_model([], [], []))


def test_window_nees_is_one_under_the_true_model_and_picks_beta() -> None:
    """Windowed estimates from errors of a known model: NEES about 1 under that model,
    above 1 under one that believes the errors less correlated (overconfident), below
    under a more correlated one; and the fit with runs chooses a model that is
    consistent on them."""
    rng = np.random.default_rng(1)
    beta_true, x_true = 0.6, 0.5
    runs = _model_runs(beta_true, math.exp(-x_true), 300, 48, rng)
    assert window_nees([runs], beta_true, [x_true]) == pytest.approx(1.0, abs=0.08)
    assert window_nees([runs], 0.2, [x_true]) > 1.3
    assert window_nees([runs], 0.9, [0.1]) < 0.8
    # Lag correlations of these runs, then the fit with the runs.
    e = np.concatenate([r[0] for r in runs])
    rho = [float(np.mean(e[:-k] * e[k:]) / np.mean(e * e)) for k in range(1, 9)]
    beta, a, c = fit_error_model([rho], [1.0], [0.0], [runs])
    # The model chosen makes the windows consistent and keeps the lag-one correlation
    # (beta and x trade against each other: several pairs describe these runs alike).
    assert window_nees([runs], beta, [a]) == pytest.approx(1.0, abs=0.05)
    assert beta * math.exp(-a) == pytest.approx(beta_true * math.exp(-x_true), abs=0.08)
    assert 0.4 < beta < 0.9 and c == 0.0
    assert math.isnan(window_nees([[]], 0.5, [0.5]))


def test_fix_kappa_and_turn_factor() -> None:
    # The sum over all predecessors: coth(x / 2) when everything is correlated.
    assert fix_kappa(0.8, 1.0) == pytest.approx(1 / math.tanh(0.4))
    assert fix_kappa(0.8, 0.0) == 1.0
    assert fix_kappa(0.0, 0.5) == math.inf  # hovering: the same error again
    assert turn_factor(0.5, 0.5) == pytest.approx(2.0)
    assert turn_factor(0.5, math.inf) == turn_factor(0.5, math.nan) == 1.0
