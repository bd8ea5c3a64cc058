"""The fix error model the calibration fits, and the factors the navigator takes from it.

Consecutive fixes of a flight are not independent: views a few decimetres apart see nearly
the same image at nearly the same phase of the reference grid, and their errors are alike,
the more so the less the view moves sideways (the grid's lateral phase is what the error
depends on most). The model (`fit_error_model`) is

    error = white + coloured,  var(coloured) = beta var(error),
    corr(coloured, one step) = exp(-x),  x = a |da| + c |dc|,

da, dc the step along and across the path [m]: (a, c) [1/m] fitted to the correlations of
sequences of fixes at every lag, beta [-] so that estimates from windows of consecutive
fixes are consistent (`window_nees`). The navigator carries the coloured part as a state in
the graph (`factors.fix_error`) with rho = exp(-x) to the previous used fix; `fix_kappa` is
the factor on a fix's covariance when the graph takes fixes as independent.

Views from nearly the same pose may share more of their error than that (at rest a flight
sees the same view again and again): what the coloured part leaves of the correlation of
view pairs `VIEW_PAIR_DISTANCES_M` apart is the view part v exp(-d / l) (`fit_view_model`),
a second error state of the navigator.

The heading search reads a magnification error as a turn: a view magnified as if from dz
above (or below) its true altitude has its heading off by about k dz [rad/m]; k and the
heading variance scales are fitted by `heading_scales`. The fix covariance grows with the
de-rotation angle by `turn_factor`.

Everything here is arithmetic on measured errors and correlations: no rendering, no maps.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

BETA_MAX = 0.95
"""Largest correlated fraction of the fix error fitted (some of it is always white) [-]."""


SEQUENCE_X_MAX = 6.0
"""x for uncorrelated errors (kappa <= 1) in the fit [-] (coth(3) = 1.005)."""


LAG_FIT_SLACK = 2.0
"""How much worse than the best fit of the correlations a model may fit them and still be
chosen for its consistency (`fit_error_model`) [-]."""


WINDOW_FIXES = (4, 8, 16)
"""Lengths of the windows of consecutive fixes `window_nees` averages over [-]: the
fused estimate averages a few to a few tens of fixes."""


def fit_error_model(
    rhos: list[list[float]],
    steps_m: list[float],
    cross_steps_m: list[float],
    runs: list[list[tuple[FloatArray, FloatArray]]] | None = None,
    windows: tuple[int, ...] = WINDOW_FIXES,
) -> tuple[float, float, float]:
    """(beta, a [1/m], c [1/m]) of the fix error model from the sequence sets.

    The error is white plus a Gauss-Markov part of fraction beta of the variance, whose
    correlation over one step is exp(-x_j), x_j = a step_j + c dc_j; so set j's error
    correlation at lag k is beta exp(-k x_j). `rhos[j]` holds set j's measured
    correlations at lags 1, 2, ... For a given beta, each set's x_j is the one that fits
    its correlations best (least squares over every lag) and (a, c) >= 0 come from the
    x_j by least squares.

    beta itself is chosen by what the navigator needs of the model: with `runs` (each
    set's sequences of errors and variances, as `geonav.localize.calibration` measures
    them), among the betas whose model fits the correlations nearly as well as the best
    (a sum of squares within `LAG_FIT_SLACK` times the least), the one that makes
    estimates from windows of `windows` consecutive fixes consistent (`window_nees` = 1, with the
    covariance scale fitted on the random views: beta also absorbs any difference between
    the sequences' single fixes and those views); without, the best fit. The correlations
    alone pin beta poorly (a few hundred views give each correlation a standard error of
    about 0.1, so beta swings with the seed), and the navigator's NEES follows beta.
    (NaN, NaN, NaN) without sets.
    """
    ok = [
        j
        for j in range(len(rhos))
        if len(rhos[j]) and np.all(np.isfinite(rhos[j])) and math.isfinite(cross_steps_m[j])
    ]
    if not ok:
        return math.nan, math.nan, math.nan
    design = np.column_stack([np.asarray(steps_m)[ok], np.asarray(cross_steps_m)[ok]])
    measured = [np.asarray(rhos[j], dtype=np.float64) for j in ok]
    x_grid = np.geomspace(1e-3, SEQUENCE_X_MAX, 600)

    def rates_for(beta: float) -> tuple[FloatArray, float]:
        x_best = []
        for r in measured:
            pred = beta * np.exp(-np.outer(x_grid, np.arange(1, len(r) + 1)))
            x_best.append(float(x_grid[np.argmin(np.sum((pred - r) ** 2, axis=1))]))
        rates = _nonnegative_lstsq(design, np.asarray(x_best))
        xs = design @ rates
        cost = sum(
            float(np.sum((beta * np.exp(-x * np.arange(1, len(r) + 1)) - r) ** 2))
            for x, r in zip(xs, measured, strict=True)
        )
        return rates, cost

    betas = np.round(np.arange(0.05, BETA_MAX + 1e-9, 0.01), 2)
    fits = [rates_for(float(b)) for b in betas]
    sets = [runs[j] for j in ok] if runs is not None else []
    if not any(sets):
        k = int(np.argmin([c for _, c in fits]))
    else:
        floor = min(c for _, c in fits)
        score = []
        for b, (rates, c) in zip(betas, fits, strict=True):
            if c > LAG_FIT_SLACK * floor + 1e-9:  # does not describe the correlations
                score.append(math.inf)
                continue
            nees = window_nees(sets, float(b), design @ rates, windows)
            score.append(abs(math.log(nees)) if nees > 0 and math.isfinite(nees) else math.inf)
        k = int(np.argmin(score))
    rates = fits[k][0]
    return float(betas[k]), float(rates[0]), float(rates[1])


def window_nees(
    runs: list[list[tuple[FloatArray, FloatArray]]],
    beta: float,
    x: npt.ArrayLike,
    lengths: tuple[int, ...] = WINDOW_FIXES,
) -> float:
    """Mean NEES (per axis, expected 1) of windowed estimates under the error model.

    In each window of m consecutive fixes of a run (half overlapping), along and cross
    track separately, the generalised least squares estimate of a common offset under
    the model's covariance (variances v_i, correlation (1 - beta) delta_ik + beta
    exp(-x |i - k|)) and the variance it claims: the offset's truth is 0 (the errors are
    fixes minus truth), so mu^2 / var is one NEES. `runs[j]` are set j's runs, `x[j]` its
    decorrelation per step. Windows with a missing fix are skipped; NaN without any.
    """
    xs = np.asarray(x, dtype=np.float64).reshape(-1)
    vals: list[float] = []
    for runs_j, xj in zip(runs, xs, strict=True):
        for m in lengths:
            lag = np.abs(np.subtract.outer(np.arange(m), np.arange(m)))
            corr = (1.0 - beta) * np.eye(m) + beta * np.exp(-xj * lag)
            for err, var in runs_j:
                for start in range(0, len(err) - m + 1, max(1, m // 2)):
                    e, v = err[start : start + m], var[start : start + m]
                    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(v))):
                        continue
                    for axis in (0, 1):
                        sd = np.sqrt(v[:, axis])
                        w = np.linalg.solve(corr * np.outer(sd, sd), np.ones(m))
                        claimed = 1.0 / float(np.sum(w))
                        mu = claimed * float(w @ e[:, axis])
                        vals.append(mu * mu / claimed)
    return float(np.mean(vals)) if vals else math.nan


def _nonnegative_lstsq(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> FloatArray:
    """The u >= 0 that minimises |a u - b|, two unknowns (every active set tried)."""
    best: tuple[float, FloatArray] | None = None
    for cols in ([0, 1], [0], [1]):
        sol, *_ = np.linalg.lstsq(a[:, cols], b, rcond=None)
        if np.any(sol < 0):
            continue
        u = np.zeros(2)
        u[cols] = sol
        cost = float(np.sum((a @ u - b) ** 2))
        if best is None or cost < best[0]:
            best = (cost, u)
    return best[1] if best is not None else np.zeros(2)


def fix_kappa(x: float, beta: float) -> float:
    """Sum of a fix's error correlations with all its predecessors (inf when x = 0).

    1 + 2 beta rho / (1 - rho) with rho = exp(-x) (coth(x / 2) for beta = 1): the factor
    on its covariance when the graph takes fixes as independent.
    """
    if x <= 0:
        return math.inf
    rho = math.exp(-x)
    return 1.0 + 2.0 * beta * rho / (1.0 - rho)


VIEW_PAIR_DISTANCES_M = (0.0, 0.05, 0.1, 0.2, 0.4)
"""Distances of the second views from random views (`geonav.localize.calibration`) [m]."""


VIEW_SHARED_MAX = 0.8
"""Most of a fix's error variance the coloured and view parts may carry together [-].
What is left is white, and bounds how well the graph takes the difference of two
consecutive fixes to measure the motion between them: with a view part near 1, fix errors
that change along the path read as motion, the velocity errs, and once the gate refuses
the fixes the estimate drifts."""


def fit_view_model(
    corr: tuple[float, ...] | list[float], coloured: tuple[float, ...] | list[float], beta: float
) -> tuple[float, float]:
    """(v, l [m]): the view part of the fix error from the pairs' correlations.

    r(d) = corr(d) - coloured(d) is what the coloured model leaves; v = r(0) (clipped to
    [0, `VIEW_SHARED_MAX` - beta]) and l the length that fits r(d) = v exp(-d / l) at
    the other distances by least squares. (0, NaN) when the coloured model already
    explains the pairs (v < 0.05); (NaN, NaN) without pairs.
    """
    if not len(corr) or len(corr) != len(coloured) or not math.isfinite(beta):
        return math.nan, math.nan
    d = np.asarray(VIEW_PAIR_DISTANCES_M[: len(corr)], dtype=np.float64)
    r = np.asarray(corr, dtype=np.float64) - np.asarray(coloured, dtype=np.float64)
    v = float(np.clip(r[0], 0.0, max(0.0, VIEW_SHARED_MAX - beta)))
    if v < 0.05 or len(d) < 2:
        return 0.0, math.nan
    grid = np.geomspace(0.005, 2.0, 400)
    cost = [float(np.sum((r[1:] - v * np.exp(-d[1:] / ell)) ** 2)) for ell in grid]
    return v, float(grid[int(np.argmin(cost))])


HEADING_MIN_FIXES = 20
"""Fewest heading fixes that fit the heading's altitude coefficient (`heading_scales`)."""


def heading_scales(
    errors_rad: list[float], std_rad: list[float], dz_m: list[float]
) -> tuple[float, float, float]:
    """(yaw variance scale, k [rad/m], yaw variance scale given the altitude error).

    The heading search reads a magnification error as a turn, so a fix's heading error
    e_i = k dz_i + n_i, dz_i = (altitude the view was magnified to) - (its true altitude).
    k is the weighted least squares fit of e on dz (weights 1 / sigma_i^2, through the
    origin); the scales are mean((e / sigma)^2) and mean(((e - k dz) / sigma)^2). NaN
    for what cannot be fitted (no headings; k and the second scale also without
    `HEADING_MIN_FIXES` fixes or without altitude errors).
    """
    e, sd, dz = (np.asarray(v, dtype=np.float64) for v in (errors_rad, std_rad, dz_m))
    if not len(e):
        return math.nan, math.nan, math.nan
    w = 1.0 / sd**2
    scale = float(np.mean(w * e**2))
    sxx = float(np.sum(w * dz**2))
    if len(e) < HEADING_MIN_FIXES or sxx <= 0.0:
        return scale, math.nan, math.nan
    k = float(np.sum(w * e * dz)) / sxx
    return scale, k, float(np.mean(w * (e - k * dz) ** 2))


def turn_factor(offset_rad: float, turn_scale_rad: float) -> float:
    """1 + (offset / o)^2: the fix covariance's growth with the de-rotation angle."""
    if not math.isfinite(turn_scale_rad) or turn_scale_rad <= 0:
        return 1.0
    return 1.0 + (offset_rad / turn_scale_rad) ** 2
