"""The fix error model of a map flown across dates, fitted on cross-date pairs of other places.

Across dates a fix errs mostly where the ground changed (a new building, a cut field, a
shadow of another season): all the views over such a stretch err alike, for tens of metres
of flight, and the same-date model (`geonav.localize.error_model`, fitted on the map's own
renders, whose errors decorrelate within a metre) takes such a stretch for white error:
averaged over a hundred fixes it claims a covariance a hundred times too small.

`CrossDateModel` is the same form of model, error = white + coloured with
corr(coloured, one step) = exp(-a |step|), fitted instead on the accepted fixes of
flights across dates over *other* places (`geonav eval --pairs`, leave one place out):

- `cov_scale` makes those fixes' pooled NEES 2 (`replay.runs.cross_date`);
- (beta, a) by `fit_cross_date_model`: the correlations of each place's fix errors at
  every lag out to `CROSS_DATE_MAX_LAG_M` times the map's scale, fitted as the
  calibration fits its rendered sequences (`fit_error_model`), beta chosen among the
  models that fit the correlations so that estimates from windows of
  `CROSS_DATE_WINDOWS` consecutive fixes are consistent;
- the map's registration error against the flight's world (`bias_sigma_m`) by
  `fit_map_bias`: the spread of the places' mean fix errors, one offset per flight
  that no averaging along it removes (the graph carries it beside its estimate:
  `geonav.nav.navigator_config.NavigatorConfig.map_bias_sigma_m`);
- the localizer's null margin (`LocalizerConfig.null_margin`) from flights of the
  other places over a *wrong* map (the next place's imagery under their path): the
  `NULL_MARGIN_QUANTILE` of their best weights over the whole map, each in units of that
  map's null spread (`null_score`), so that such a view is refused as its map's own far
  references would be.

The flights are straight, so motion across the path is not measured: c is taken equal to
a. Views from the same pose share no extra part (the coloured part carries it), and the
error state may correlate up to `CROSS_DATE_RHO_MAX` from one fix to the next
(`geonav.nav.fix_model.cross_date_settings` puts a model in the navigator's settings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.localize.error_model import fit_error_model

FloatArray = npt.NDArray[np.float64]
Run = tuple[FloatArray, FloatArray]
"""One flight's fix errors (k, 2) and variances (k, 2), along and cross track [m, m^2],
NaN where no fix was accepted, in the order flown; its lags are counted in frames at the
flight's median step (the hover and ramp frames at its ends, slower, are few)."""

CROSS_DATE_MAX_LAG_M = 40.0
"""Fit the correlations out to this lag, times the map's scale (`map_scale`) [m]."""
CROSS_DATE_WINDOWS = (4, 16, 64)
"""Lengths of the windows of consecutive fixes whose estimates must be consistent [-]:
the navigator averages tens of fixes between changes of the ground."""
CROSS_DATE_RHO_MAX = 0.999
"""Largest correlation of the error state from one fix to the next across dates [-]."""
NULL_MARGIN_QUANTILE = 0.999
"""The fitted null margin lets this share of views of the wrong imagery through [-]."""
TRUE_MARGIN_QUANTILE = 0.05
"""Where views of the right imagery are known, the share of them the margin, raised
toward them, may refuse (`fit_null_margin`) [-]."""


@dataclass(frozen=True)
class CrossDateModel:
    """The fix error model across dates (see the module docstring)."""

    cov_scale: float
    """Scale of a fix's position covariance [-]."""
    coloured_fraction: float = math.nan
    """beta: the correlated part of the error variance [-]; NaN: not fitted (the map's
    same-date correlation model then applies)."""
    decorrelation_per_m: float = math.nan
    """a: the correlated part correlates as exp(-a |motion|) [1/m]; NaN: not fitted."""
    places: tuple[str, ...] = ()
    """The places whose fixes fitted it (not this map's)."""
    null_margin: float = math.nan
    """The localizer's `null_margin` across dates: the `NULL_MARGIN_QUANTILE` of the
    scores (`null_score`) of views of other places' imagery under those places' maps
    [-]; NaN: not fitted (the localizer's default)."""
    bias_sigma_m: float = math.nan
    """The map's registration error against the world, per horizontal axis
    (`fit_map_bias`) [m]; NaN: not fitted (none carried)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cov_scale) and self.cov_scale > 0):
            raise ValueError(f"cov_scale must be > 0, got {self.cov_scale!r}")
        if math.isfinite(self.bias_sigma_m) and self.bias_sigma_m < 0:
            raise ValueError(f"bias_sigma_m must be >= 0, got {self.bias_sigma_m!r}")

    @property
    def correlated(self) -> bool:
        """Were beta and a fitted?"""
        b, a = self.coloured_fraction, self.decorrelation_per_m
        return math.isfinite(b) and 0.0 < b < 1.0 and math.isfinite(a) and a > 0.0

    def to_dict(self) -> dict[str, Any]:
        """The manifest's ``calibration.cross_date`` entry."""
        return {
            "cov_scale": self.cov_scale,
            "coloured_fraction": self.coloured_fraction,
            "decorrelation_per_m": self.decorrelation_per_m,
            "places": list(self.places),
            "null_margin": self.null_margin,
            "bias_sigma_m": self.bias_sigma_m,
            "method": (
                "on the places listed, none of them this map's: their pooled NEES of "
                "accepted fixes = 2; beta and a from their fix errors' correlations along "
                "the flight; the map bias from the spread of their mean errors; the null "
                "margin, where fitted, from their flights over the wrong map"
            ),
        }


def lag_correlations(runs: list[Run], max_lag: int) -> list[float]:
    """The runs' error correlations at lags 1 .. `max_lag` fixes, along and cross pooled.

    sum(e_i e_(i+k)) / (sum(e_i^2 + e_(i+k)^2) / 2) over the pairs k apart that both
    have a fix; the list stops before the first lag with fewer than 10 pairs.
    """
    out: list[float] = []
    for lag in range(1, max_lag + 1):
        num = den = 0.0
        pairs = 0
        for err, _ in runs:
            if len(err) <= lag:
                continue
            a, b = err[:-lag], err[lag:]
            good = np.all(np.isfinite(a) & np.isfinite(b), axis=1)
            pairs += int(good.sum())
            num += float(np.sum(a[good] * b[good]))
            den += 0.5 * float(np.sum(a[good] ** 2 + b[good] ** 2))
        if pairs < 10 or den <= 0:
            break
        out.append(num / den)
    return out


def fit_cross_date_model(
    runs_by_place: list[list[Run]],
    steps_m: list[float],
    cov_scale: float,
    max_lag_m: float = CROSS_DATE_MAX_LAG_M,
    windows: tuple[int, ...] = CROSS_DATE_WINDOWS,
) -> tuple[float, float]:
    """(beta, a [1/m]) of the fix error model from flights across dates.

    Args:
        runs_by_place: Each place's flights (`Run`, variances under the raw covariance).
        steps_m: Each place's step between consecutive frames [m].
        cov_scale: The covariance scale fitted on the same places (applied to the
            variances for the consistency of windowed estimates).
        max_lag_m: The longest lag whose correlation is fitted [m].
        windows: Window lengths for that consistency (`window_nees`) [fixes].

    Returns:
        (NaN, NaN) where no place has enough fixes in a row.
    """
    rhos, steps, runs = [], [], []
    for place_runs, step in zip(runs_by_place, steps_m, strict=True):
        if not (math.isfinite(step) and step > 0):
            continue
        r = lag_correlations(place_runs, max(1, int(max_lag_m / step)))
        if not r:
            continue
        rhos.append(r)
        steps.append(step)
        runs.append([(e, cov_scale * v) for e, v in place_runs])
    if not rhos:
        return math.nan, math.nan
    beta, a, _ = fit_error_model(rhos, steps, [0.0] * len(steps), runs, windows=windows)
    return beta, a


def fit_map_bias(runs: list[Run], min_fixes: int = 10) -> float:
    """The map's registration error per horizontal axis from flights of other places [m].

    Each flight's mean accepted fix error is one draw of its map's offset (plus what of
    its correlated error its length did not average away, which the navigator cannot
    average away over such a flight either): sigma^2 = mean over flights of |mean|^2 / 2.
    NaN without a flight of at least `min_fixes` accepted fixes.
    """
    means = []
    for err, _ in runs:
        e = np.asarray(err, dtype=np.float64)
        good = np.all(np.isfinite(e), axis=1)
        if int(good.sum()) >= min_fixes:
            means.append(e[good].mean(axis=0))
    if not means:
        return math.nan
    m = np.asarray(means)
    return math.sqrt(float(np.mean(np.sum(m * m, axis=1))) / 2.0)


def null_score(peak_weight: npt.ArrayLike, null_q: float, null_median: float) -> FloatArray:
    """Peak weights in units of a map's null: (w - q) / (q - median).

    The localizer refuses a peak at or below q + margin (q - median)
    (`geonav.localize.kernel.null_peak_weight`): a view passes with a margin below its score.
    """
    spread = null_q - null_median
    w = np.asarray(peak_weight, dtype=np.float64)
    if not (math.isfinite(spread) and spread > 0):
        return np.full(w.shape, math.nan)
    return (w - null_q) / spread


def fit_null_margin(
    scores: list[FloatArray],
    quantile: float = NULL_MARGIN_QUANTILE,
    true_scores: list[FloatArray] | None = None,
    true_quantile: float = TRUE_MARGIN_QUANTILE,
) -> float:
    """The margin that refuses all but `quantile` of the pooled wrong views' scores.

    With `true_scores` (views of the right imagery over their own maps, in the same
    units) whose `true_quantile` lies above that, the margin is raised halfway to it: the
    widest gap on both sides. A new place's wrong views can score above the few places'
    fitted (a wrong view that passes is a wrong fix; a true one refused, a fix fewer).
    NaN without any wrong score.
    """
    v = _pooled(scores)
    if not v.size:
        return math.nan
    margin = max(0.0, float(np.quantile(v, quantile)))
    t = _pooled(true_scores or [])
    if t.size:
        margin = max(margin, 0.5 * (margin + float(np.quantile(t, true_quantile))))
    return margin


def _pooled(scores: list[FloatArray]) -> FloatArray:
    parts = [np.asarray(s, dtype=np.float64).reshape(-1) for s in scores]
    v = np.concatenate(parts) if parts else np.zeros(0)
    return v[np.isfinite(v)]
