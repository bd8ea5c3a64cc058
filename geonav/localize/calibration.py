"""Calibrating the kernel localizer's covariance from rendered views (`calibrate_fix_covariance`).

The paper's covariance (eq. 4, from the raw weights over the whole window) describes the
spread of the weights, not the error of the fix: on our maps it is several times too
large and nearly constant. Fused as it is, it makes the estimate over-cautious and its
NEES far below the chi-square band. So after training, live views are rendered at random
poses between the grid points of the held-out stations, under the paper's six lighting
conditions with sensor effects, localized with the window centred on their true station
(`geonav.localize.calibration_views`), and the covariance scale that makes the mean NEES
of the accepted fixes equal to its expected value (2 for x, y; 1 for yaw) is stored in
the manifest under ``calibration`` (`geonav.localize.calibration_store`):

    cov_scale = mean(d^T P^-1 d) / 2,   yaw_var_scale = mean((dyaw / sigma_yaw)^2)

Fixes more than `GROSS_ERROR_M` (`geonav.localize.calibration_views`) off are left out of
the means (they are the gate's job, not the covariance's) and counted.

Consecutive fixes of a flight are not independent, so the calibration also renders
sequences as a flight sees them (consecutive views a fraction of a grid spacing apart,
the window on the truth, six conditions) in three sets (`SEQUENCE_SETS`: no, slow and
fast sideways motion), measures for each the correlations of the fixes' errors at every
lag out to `SEQUENCE_MAX_LAG_M`, and fits the white + coloured error model of
`geonav.localize.error_model` to them. Every view is taken as a flight takes it: from up
to `ALTITUDE_SPREAD_M` off the map's altitude, magnified back by a predicted altitude,
turned by a predicted heading.

For up to `VIEW_PAIRS` of the random views a second view is taken
`VIEW_PAIR_DISTANCES_M` away (another draw of the sensor noise and of the de-rotation
error), for the view part of the model; views headed up to `TURN_MAX_DEG` off the path
tangent measure how the error grows with the de-rotation
(`geonav.localize.error_model.turn_factor`).

The heading search reads a magnification error as a turn: a view magnified as if from
dz above (or below) its true altitude has its heading off by about k dz. On turku k is
0.7 deg/m at 40 m, against a heading error of 0.2 deg per fix, and a flight's altitude
errs slowly, so its headings err together. The random views' predicted altitudes err by
N(0, `ALTITUDE_PREDICTION_SIGMA_M`); k is fitted on them (`heading_scales`) and stored
with the heading variance scale given the altitude error, for the navigator to couple
each heading fix to the altitude state (`factors.kernel_pose.heading_with_altitude`).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import numpy.typing as npt

from geonav.evaluate import wrap
from geonav.geo.path import PathPolyline
from geonav.imaging.lighting import CONDITIONS
from geonav.localize.calibration_store import FixCalibration
from geonav.localize.calibration_views import (
    DEROTATE_SIGMA_DEG,
    accepted_fixes,
    live_renderer,
    sequence_poses,
    view_altitudes,
)
from geonav.localize.config import LocalizerConfig
from geonav.localize.error_model import (
    VIEW_PAIR_DISTANCES_M,
    fit_error_model,
    fit_view_model,
    heading_scales,
)
from geonav.localize.localizer import Localizer
from geonav.refmap.retrieval import random_live_poses
from geonav.refmap.store import ReferenceMap

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

CALIBRATION_VIEWS = 1000
"""Live views at random poses a map is calibrated with by default (the covariance scale's
sampling error is about 4% at 1,000, 7% at 300) [-]."""


ALTITUDE_SPREAD_M = 0.5
"""The calibration views are taken up to this far above or below the map's altitude
(uniformly; one offset per sequence, as a flight's altitude wanders slowly) and magnified
back to the map's scale as the navigator does [m]. The simulator's default altitude
wobble. The magnification decorrelates consecutive fixes."""


SEQUENCE_SETS = ((0.93, math.inf), (0.93, 200.0), (0.93, 40.0))
"""The sequence sets: (distance between consecutive views in grid spacings, wavelength
of the lateral wander in m; inf: a constant offset). The step is not a whole number of
spacings, so the views sweep the grid's phases as a flight does. More sets leave each
set fewer views to fit."""


SEQUENCE_MAX_LAG_M = 4.0
"""Sum the sequences' error correlations out to this distance [m]."""


TURN_MAX_DEG = 45.0
"""The turn views are headed up to this far off the path tangent [deg]."""


VIEW_PAIRS = 150
"""Second views per distance by default (at most) [-]."""


def calibrate_fix_covariance(
    refmap: ReferenceMap,
    n: int = CALIBRATION_VIEWS,
    seed: int = 11,
    station_ranges_m: list[tuple[float, float]] | None = None,
    config: LocalizerConfig | None = None,
    threads: int = 2,
    derotate: bool = True,
    sequence_views: int | None = None,
    turn_views: int | None = None,
    altitude_spread_m: float = ALTITUDE_SPREAD_M,
    view_pairs: int | None = None,
) -> FixCalibration:
    """Localize `n` rendered live views and fit the covariance scales (module docstring).

    With `derotate` (the default) each view is localized as the navigator does it, turned
    by its heading's offset from the path tangent as a prediction would give it (the true
    offset plus N(0, `DEROTATE_SIGMA_DEG`)) and, when `altitude_spread_m` > 0, taken from
    an altitude off the map's and magnified back by a predicted one (true plus
    N(0, `ALTITUDE_PREDICTION_SIGMA_M`)); otherwise as ``geonav localize`` does, unturned
    and at the map's altitude.

    Args:
        refmap: An opened map with codes.
        n: Live views (spread over the six conditions).
        seed: Seed of poses and sensor noise.
        station_ranges_m: Draw the views' stations in these ranges (held-out stations);
            default the whole path.
        config: Localizer settings (default: the localizer's defaults).
        threads: Encoder threads.
        derotate: Turn the live views by their predicted heading offset first.
        sequence_views: Views of the correlation sequences (default 3 `n`, at most 900; 0:
            none). They run over the whole path (the correlation is the kernel's and the
            grid's, not a matter of which stations trained the encoder).
        turn_views: Views headed up to `TURN_MAX_DEG` off the tangent, as in a turn, that
            measure how the error grows with the de-rotation (default `n` // 2, at most 300;
            0: none).
        altitude_spread_m: Take the views up to this far above or below the map's
            altitude (`ALTITUDE_SPREAD_M`; 0: at the map's altitude, not magnified) [m].
        view_pairs: Second views per distance of `VIEW_PAIR_DISTANCES_M` beside the
            random views, for the view part of the error model (default `n` // 4, at most
            `VIEW_PAIRS`; fewer than 10: none).
    """
    if not (math.isfinite(altitude_spread_m) and 0.0 <= altitude_spread_m < refmap.altitude_m):
        raise ValueError(
            f"altitude_spread_m must be in [0, {refmap.altitude_m:g}), got {altitude_spread_m!r}"
        )
    spread = altitude_spread_m if derotate else 0.0
    path = refmap.path
    lateral = min(4.0, refmap.grid.config.lateral_m)
    poses, stations = random_live_poses(
        path, n, seed, lateral_m=lateral, station_ranges_m=station_ranges_m
    )
    loc = Localizer(refmap, config=config, threads=threads)
    alt, alt_pred = view_altitudes(refmap, np.arange(n), spread, [seed, 8])
    live = live_renderer(refmap, seed, altitude_m=alt)(poses)
    d2, err2 = [], []
    yaw_err, yaw_std, yaw_dz = [], [], []
    base_err = np.full((n, 2), np.nan)
    accepted = gross = 0
    tangent = path.tangent_yaw_at(stations)
    rng = np.random.default_rng(seed + 7)
    offsets = wrap(poses[:, 2] - tangent) + np.radians(DEROTATE_SIGMA_DEG) * rng.normal(size=n)
    for i, fix, d, is_gross in accepted_fixes(
        loc, live, poses, stations, offsets if derotate else np.zeros(n), alt_pred
    ):
        accepted += 1
        if is_gross:
            gross += 1
            continue
        d2.append(float(d @ np.linalg.solve(fix.cov_xy_m2, d)))
        err2.append(float(d @ d))
        base_err[i] = d
        if fix.has_heading and fix.std_yaw_rad > 0:
            yaw_err.append(float(wrap(fix.yaw_rad - poses[i, 2])))
            yaw_std.append(float(fix.std_yaw_rad))
            yaw_dz.append(0.0 if alt is None or alt_pred is None else float(alt_pred[i] - alt[i]))
    nees = float(np.mean(d2)) if d2 else math.nan
    yaw_scale, yaw_per_z, yaw_scale_given = heading_scales(yaw_err, yaw_std, yaw_dz)
    n_turn = min(n // 2, 300) if turn_views is None else turn_views
    turn_scale = math.nan
    if derotate and n_turn > 0 and d2:
        turn_scale = _turn_scale(
            refmap, loc, path, n_turn, seed, lateral, station_ranges_m, nees / 2.0, spread
        )
    m = min(3 * n, 900) if sequence_views is None else sequence_views
    kappas, rho1, cross_steps, steps = [], [], [], []
    rhos: list[list[float]] = []
    runs: list[list[tuple[FloatArray, FloatArray]]] = []
    if m >= 2 * len(CONDITIONS) * len(SEQUENCE_SETS):
        for j, (frac, wavelength) in enumerate(SEQUENCE_SETS):
            step = frac * refmap.grid.config.spacing_m
            r, dc, set_runs = _sequence_correlations(
                refmap, loc, path, m // len(SEQUENCE_SETS), seed + j, lateral, step,
                wavelength, spread, nees / 2.0 if d2 else 1.0,
            )  # fmt: skip
            rhos.append(r)
            runs.append(set_runs)
            kappas.append(1.0 + 2.0 * float(np.sum(r)) if r else math.nan)
            rho1.append(r[0] if r else math.nan)
            cross_steps.append(dc)
            steps.append(step)
    beta, rate_a, rate_c = fit_error_model(rhos, steps, cross_steps, runs)
    n_pairs = min(n // 4, VIEW_PAIRS) if view_pairs is None else view_pairs
    view_corr: tuple[float, ...] = ()
    view_fraction = view_length = math.nan
    if derotate and n_pairs >= 10 and math.isfinite(beta):
        view_corr, coloured = _view_pairs(
            refmap, loc, path, poses, stations, base_err, n_pairs, seed, alt, alt_pred,
            (beta, rate_a, rate_c),
        )  # fmt: skip
        view_fraction, view_length = fit_view_model(view_corr, coloured, beta)
    cal = FixCalibration(
        cov_scale=nees / 2.0 if d2 else 1.0,
        yaw_var_scale=yaw_scale,
        nees_raw=nees,
        accepted=accepted,
        gross=gross,
        views=n,
        rmse_m=float(np.sqrt(np.mean(err2))) if err2 else math.nan,
        derotated=derotate,
        turn_scale_rad=turn_scale,
        decorrelation_along_per_m=rate_a,
        decorrelation_cross_per_m=rate_c,
        coloured_fraction=beta,
        sequence_rho1=tuple(rho1),
        sequence_kappa=tuple(kappas),
        sequence_cross_step_m=tuple(cross_steps),
        sequence_step_m=tuple(steps),
        sequence_views=m if kappas else 0,
        altitude_spread_m=spread,
        heading_angles_deg=tuple(float(a) for a in loc.config.heading_angles_deg),
        yaw_per_altitude_rad_per_m=yaw_per_z,
        yaw_var_scale_given_altitude=yaw_scale_given,
        view_fraction=view_fraction,
        view_length_m=view_length,
        view_pair_corr=view_corr,
    )
    logger.info(
        "calibration: %d/%d accepted, mean NEES %.3f -> covariance scale %.4f, yaw %.3f "
        "(%.3f given the altitude error, %.2f deg/m); sequences: rho_1 %s, kappa %s -> "
        "beta %.2f, decorrelation %.2f /m along, %.1f /m across",
        accepted,
        n,
        nees,
        cal.cov_scale,
        cal.yaw_var_scale,
        yaw_scale_given,
        math.degrees(yaw_per_z),
        ", ".join(f"{r:.2f}" for r in rho1),
        ", ".join(f"{k:.2f}" for k in kappas),
        beta,
        rate_a,
        rate_c,
    )
    return cal


def _view_pairs(
    refmap: ReferenceMap,
    loc: Localizer,
    path: PathPolyline,
    poses: FloatArray,
    stations: FloatArray,
    base_err: FloatArray,
    n_pairs: int,
    seed: int,
    alt: FloatArray | None,
    alt_pred: FloatArray | None,
    model: tuple[float, float, float],
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(error correlation, the coloured model's share of it) of view pairs per distance.

    The first `n_pairs` random views with a fix (not gross) each get a second view
    d away in a random direction (d in `VIEW_PAIR_DISTANCES_M`; d = 0 is the same pose),
    under the same condition and altitude but another draw of the sensor noise and of
    the de-rotation error, as the next frame of a flight at rest or creeping. The
    coloured share is beta exp(-(a |d_along| + c |d_cross|)) averaged over the pairs.
    """
    beta, rate_a, rate_c = model
    good = np.flatnonzero(np.all(np.isfinite(base_err), axis=1))[:n_pairs]
    if len(good) < 3:
        return (), ()
    rng = np.random.default_rng([seed, 12])
    tangent = path.tangent_yaw_at(stations[good])
    corr, coloured = [], []
    for j, d in enumerate(VIEW_PAIR_DISTANCES_M):
        phi = rng.uniform(0.0, 2.0 * math.pi, len(good))
        second = poses[good].copy()
        second[:, 0] += d * np.cos(phi)
        second[:, 1] += d * np.sin(phi)
        which = good % len(CONDITIONS)
        live = live_renderer(
            refmap, seed + 31 + j, condition_index=which,
            altitude_m=None if alt is None else alt[good],
        )(second)  # fmt: skip
        offsets = wrap(second[:, 2] - tangent) + np.radians(DEROTATE_SIGMA_DEG) * rng.normal(
            size=len(good)
        )
        pred = None if alt_pred is None else alt_pred[good]
        e1, e2 = [], []
        for i, _, err, is_gross in accepted_fixes(loc, live, second, stations[good], offsets, pred):
            if not is_gross:
                e1.append(base_err[good[i]])
                e2.append(err)
        if len(e1) < 3:
            return (), ()
        a, b = np.asarray(e1), np.asarray(e2)
        corr.append(float(np.sum(a * b) / (0.5 * np.sum(a * a + b * b))))
        rel = phi - tangent
        x = rate_a * d * np.abs(np.cos(rel)) + rate_c * d * np.abs(np.sin(rel))
        coloured.append(float(beta * np.mean(np.exp(-x))))
    return tuple(corr), tuple(coloured)


def _turn_scale(
    refmap: ReferenceMap,
    loc: Localizer,
    path: PathPolyline,
    n: int,
    seed: int,
    lateral_m: float,
    station_ranges_m: list[tuple[float, float]] | None,
    cov_scale: float,
    altitude_spread_m: float = 0.0,
) -> float:
    """The scale o of `turn_factor`, from views headed up to `TURN_MAX_DEG` off the tangent.

    Each view's NEES with the scaled covariance, halved, is its factor g_i; least squares
    on g_i - 1 = offset_i^2 / o^2 (inf when the error does not grow).
    """
    poses, stations = random_live_poses(
        path, n, seed + 5, lateral_m=lateral_m, yaw_sigma_deg=0.0,
        station_ranges_m=station_ranges_m,
    )  # fmt: skip
    rng = np.random.default_rng([seed, 5])
    off_true = np.radians(rng.uniform(-TURN_MAX_DEG, TURN_MAX_DEG, n))
    poses[:, 2] += off_true
    alt, alt_pred = view_altitudes(refmap, np.arange(n), altitude_spread_m, [seed, 6])
    live = live_renderer(refmap, seed + 5, altitude_m=alt)(poses)
    offsets = off_true + np.radians(DEROTATE_SIGMA_DEG) * rng.normal(size=n)
    g, o2 = [], []
    for i, fix, d, is_gross in accepted_fixes(loc, live, poses, stations, offsets, alt_pred):
        if is_gross:
            continue
        g.append(float(d @ np.linalg.solve(cov_scale * fix.cov_xy_m2, d)) / 2.0)
        o2.append(float(offsets[i]) ** 2)
    if len(g) < 3:
        return math.nan
    x, y = np.asarray(o2), np.asarray(g) - 1.0
    inv = float(np.sum(x * y) / np.sum(x * x))
    return math.inf if inv <= 0 else 1.0 / math.sqrt(inv)


def _sequence_correlations(
    refmap: ReferenceMap,
    loc: Localizer,
    path: PathPolyline,
    n: int,
    seed: int,
    lateral_m: float,
    step_m: float,
    wavelength_m: float,
    altitude_spread_m: float = 0.0,
    cov_scale: float = 1.0,
) -> tuple[list[float], float, list[tuple[FloatArray, FloatArray]]]:
    """(error correlations at lags 1, 2, ..., mean sideways step [m], runs) of one set.

    The lags run out to `SEQUENCE_MAX_LAG_M` (fewer where too few pairs); along and cross
    track are pooled. Each run is (errors (k, 2), their variances (k, 2) with the
    covariance scaled by `cov_scale`), along and cross track [m, m^2], NaN where the fix
    was not accepted.
    """
    poses, stations, run = sequence_poses(path, n, seed, lateral_m, step_m, wavelength_m)
    alt, alt_pred = view_altitudes(refmap, run, altitude_spread_m, [seed, 9])
    which = run % len(CONDITIONS)
    live = live_renderer(refmap, seed, condition_index=which, altitude_m=alt)(poses)
    tangent = path.tangent_yaw_at(stations)
    rng = np.random.default_rng([seed, 4])
    offsets = wrap(poses[:, 2] - tangent) + np.radians(DEROTATE_SIGMA_DEG) * rng.normal(size=n)
    err = np.full((n, 2), np.nan)
    var = np.full((n, 2), np.nan)
    for i, fix, d, is_gross in accepted_fixes(loc, live, poses, stations, offsets, alt_pred):
        if not is_gross:
            c, s = math.cos(tangent[i]), math.sin(tangent[i])
            rot = np.array([[c, s], [-s, c]])
            err[i] = rot @ d
            var[i] = np.diag(rot @ (cov_scale * np.asarray(fix.cov_xy_m2)) @ rot.T)
    runs = [(err[run == r], var[run == r]) for r in np.unique(run)]
    _, lateral = path.project(poses[:, :2])
    same1 = run[:-1] == run[1:]
    cross_step = float(np.mean(np.abs(np.diff(lateral))[same1])) if same1.any() else math.nan
    max_lag = max(1, int(SEQUENCE_MAX_LAG_M / step_m + 1e-9))
    rho = []
    for lag in range(1, max_lag + 1):
        same = run[:-lag] == run[lag:]
        a, b = err[:-lag][same], err[lag:][same]
        good = np.all(np.isfinite(a) & np.isfinite(b), axis=1)
        if good.sum() < 2:
            break
        a, b = a[good], b[good]
        rho.append(float(np.sum(a * b) / (0.5 * np.sum(a * a + b * b))))
    return rho, cross_step, runs
