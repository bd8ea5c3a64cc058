"""Calibrating the kernel localizer's covariance from data, stored with the map.

The paper's covariance (eq. 4, from the raw weights over the whole window) describes the
spread of the weights, not the error of the fix: on our maps it is several times too
large and nearly constant. Fused as it is, it makes the estimate over-cautious and its
NEES far below the chi-square band. So after training, live views are rendered at random
poses between the grid points of the held-out stations, under the paper's six lighting
conditions with sensor effects, localized with the window centred on their true station,
and the covariance scale that makes the mean NEES of the accepted fixes equal to its
expected value (2 for x, y; 1 for yaw) is stored in the manifest under ``calibration``:

    cov_scale = mean(d^T P^-1 d) / 2,   yaw_var_scale = mean((dyaw / sigma_yaw)^2)

Fixes more than `GROSS_ERROR_M` off are left out of the means (they are the gate's job,
not the covariance's) and counted.

Consecutive fixes of a flight are not independent: views a few decimetres apart see
nearly the same image at nearly the same phase of the reference grid, and their errors
are alike, the more so the less the view moves sideways (the grid's lateral phase is
what the error depends on most). So the calibration also renders sequences as a flight
sees them (consecutive views a fraction of a grid spacing apart, the window on the
truth, six conditions) in three sets (`SEQUENCE_SETS`: no, slow and fast sideways
motion), measures for each the correlations of the fixes' errors at every lag out to
`SEQUENCE_MAX_LAG_M`, and fits the model (`fit_error_model`)

    error = white + coloured,  var(coloured) = beta var(error),
    corr(coloured, one step) = exp(-x),  x = a |da| + c |dc|,

da, dc the step along and across the path: (a, c) to the correlations, beta so that
estimates from windows of consecutive fixes are consistent (`window_nees`). The
navigator carries the coloured part as a state in the graph (`factors.fix_error`) with
rho = exp(-x) to the previous used fix.

Every view is taken as a flight takes it: from up to `ALTITUDE_SPREAD_M` off the map's
altitude, magnified back by a predicted altitude, turned by a predicted heading.

Views from nearly the same pose may share more of their error than that model says (at
rest a flight sees the same view again and again): for up to `VIEW_PAIRS` of the random
views a second view is taken `VIEW_PAIR_DISTANCES_M` away (another draw of the sensor
noise and of the de-rotation error), and what the coloured part leaves of the pairs'
correlation is fitted as a view part v exp(-d / l) (`fit_view_model`), which the
navigator carries as a second error state.

The heading search reads a magnification error as a turn: a view magnified as if from
dz above (or below) its true altitude has its heading off by about k dz. On turku k is
0.7 deg/m at 40 m, against a heading error of 0.2 deg per fix, and a flight's altitude
errs slowly, so its headings err together. The random views' predicted altitudes err by
N(0, `ALTITUDE_PREDICTION_SIGMA_M`); k is fitted on them (`heading_scales`) and stored
with the heading variance scale given the altitude error, for the navigator to couple
each heading fix to the altitude state (`factors.kernel_pose.heading_with_altitude`).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.evaluate import json_safe, wrap
from geonav.files import atomic_file
from geonav.geo.path import PathPolyline
from geonav.imaging.appearance import CONDITIONS, apply_sensor, condition_lighting, sensor_preset
from geonav.imaging.render import Renderer
from geonav.localize.fixes import LocalizerFix
from geonav.localize.localizer import Localizer, LocalizerConfig
from geonav.refmap.retrieval import random_live_poses
from geonav.refmap.store import MANIFEST, ReferenceMap

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

DEROTATE_SIGMA_DEG = 0.3
"""Heading error of the prediction the calibration views are turned by [deg] (the fused
heading's RMSE on the demo and turku flights is 0.1-0.2 deg)."""
CALIBRATION_VIEWS = 1000
"""Live views at random poses a map is calibrated with by default (the covariance scale's
sampling error is about 4% at 1,000, 7% at 300) [-]."""
ALTITUDE_SPREAD_M = 0.5
"""The calibration views are taken up to this far above or below the map's altitude
(uniformly; one offset per sequence, as a flight's altitude wanders slowly) and magnified
back to the map's scale as the navigator does [m]. The simulator's default altitude
wobble. The magnification decorrelates consecutive fixes: on turku the sequences' lag-one
correlation fell from 0.75 / 0.52 / 0.11 at the map's altitude to 0.48 / 0.25 / 0.18."""
ALTITUDE_PREDICTION_SIGMA_M = 0.2
"""Error of the altitude the calibration views are magnified by (the navigator's
predicted altitude errs about this much) [m]."""
GROSS_ERROR_M = 3.0
"""Fixes further than this from the truth do not enter the calibration [m]."""
SEQUENCE_SETS = ((0.93, math.inf), (0.93, 200.0), (0.93, 40.0))
"""The sequence sets: (distance between consecutive views in grid spacings, wavelength
of the lateral wander in m; inf: a constant offset). The step is not a whole number of
spacings, so the views sweep the grid's phases as a flight does. (A fourth set at 0.41
spacings, to tell the along-track rate at another step, left each set too few views to
fit: on turku the online NEES went from 1.9-2.1 to 3.1-3.5.)"""
SEQUENCE_MAX_LAG_M = 4.0
"""Sum the sequences' error correlations out to this distance [m]."""
TURN_MAX_DEG = 45.0
"""The turn views are headed up to this far off the path tangent [deg]."""
BETA_MAX = 0.95
"""Largest correlated fraction of the fix error fitted (some of it is always white) [-]."""
SEQUENCE_X_MAX = 6.0
"""x for uncorrelated errors (kappa <= 1) in the fit [-] (coth(3) = 1.005)."""


@dataclass(frozen=True)
class FixCalibration:
    """Scales for the localizer's covariances, and the evidence for them."""

    cov_scale: float
    """Multiply the kernel's position covariance by this [-]."""
    yaw_var_scale: float
    """Multiply the heading variance by this [-] (NaN without heading)."""
    nees_raw: float
    """Mean NEES (2 dof) of the accepted fixes with the paper's covariance [-]."""
    accepted: int
    """Accepted fixes among the live views [-]."""
    gross: int
    """Accepted fixes left out for being more than GROSS_ERROR_M off [-]."""
    views: int
    """Live views rendered [-]."""
    rmse_m: float
    """Horizontal RMSE of the accepted fixes used [m]."""
    conditions: tuple[str, ...] = CONDITIONS
    derotated: bool = False
    """The views were turned by their predicted heading offset (as the navigator does)."""
    turn_scale_rad: float = math.nan
    """o of the fix covariance's growth with the de-rotation angle: the covariance is
    multiplied by 1 + (offset / o)^2 (inf: no growth; NaN: not measured) [rad]."""
    decorrelation_along_per_m: float = math.nan
    """a of the fix error correlation model (module docstring) [1/m]; NaN: not measured
    (a map calibrated before sequences were)."""
    decorrelation_cross_per_m: float = math.nan
    """c of the same model [1/m]."""
    coloured_fraction: float = math.nan
    """beta of the same model: the correlated part of the fix error variance [-]."""
    sequence_rho1: tuple[float, ...] = ()
    """Lag-one error correlation of each sequence set [-]."""
    sequence_kappa: tuple[float, ...] = ()
    """kappa of each sequence set (`SEQUENCE_SETS`) [-]."""
    sequence_cross_step_m: tuple[float, ...] = ()
    """Mean sideways step of each sequence set [m]."""
    sequence_step_m: tuple[float, ...] = ()
    """Distance between consecutive views of each set along the path [m]."""
    sequence_views: int = 0
    """Sequence views rendered [-]."""
    altitude_spread_m: float = 0.0
    """The views were taken up to this far off the map's altitude and magnified back
    (`ALTITUDE_SPREAD_M`) [m]."""
    heading_angles_deg: tuple[float, ...] = ()
    """The heading search the yaw scale was measured with (empty: not recorded) [deg]."""
    yaw_per_altitude_rad_per_m: float = math.nan
    """k: a fix's heading errs by k (z_ref - z) when its image was magnified as if from
    z_ref and taken from z (`heading_scales`) [rad/m]; NaN: not measured."""
    yaw_var_scale_given_altitude: float = math.nan
    """The heading variance scale once k (z_ref - z) is taken out (what the navigator
    uses with the coupling) [-]."""
    view_fraction: float = math.nan
    """The part of the fix error variance beyond the coloured one that views from nearly
    the same pose share (`fit_view_model`) [-]; NaN: not measured."""
    view_length_m: float = math.nan
    """Motion over which that part decorrelates, exp(-d / this) [m]."""
    view_pair_corr: tuple[float, ...] = ()
    """Error correlation of the view pairs at each of `VIEW_PAIR_DISTANCES_M` [-]."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN -> None)."""
        d = asdict(self)
        d["conditions"] = list(self.conditions)
        d["heading_angles_deg"] = list(self.heading_angles_deg)
        d["view_pair_corr"] = list(self.view_pair_corr)
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()
        }


def live_renderer(
    refmap: ReferenceMap,
    seed: int,
    condition_index: npt.ArrayLike | None = None,
    altitude_m: npt.ArrayLike | None = None,
) -> Callable[[npt.NDArray[np.float64]], npt.NDArray[np.uint8]]:
    """A renderer of poses as a flight would see them.

    The k-th pose is rendered under the k-th of the six lighting conditions (cyclically:
    relit orthophoto, shadows where heights exist) with that condition's sensor effects,
    or under `CONDITIONS[condition_index[k]]` when that is given; from `altitude_m[k]`
    above the ground when that is given, else from the map's altitude.
    """
    alts = None if altitude_m is None else np.asarray(altitude_m, dtype=np.float64)

    def render(poses: npt.NDArray[np.float64]) -> npt.NDArray[np.uint8]:
        rng = np.random.default_rng([seed, 2])
        out = np.empty((len(poses), refmap.camera.height_px, refmap.camera.width_px), np.uint8)
        which = (
            np.arange(len(poses)) % len(CONDITIONS)
            if condition_index is None
            else np.asarray(condition_index, dtype=np.int64)
        )
        for c, cond in enumerate(CONDITIONS):
            idx = np.flatnonzero(which == c)
            if not len(idx):
                continue
            r = Renderer(refmap.ortho, refmap.camera, refmap.altitude_m, condition_lighting(cond))
            fx = sensor_preset(cond)
            for i in idx:
                alt = None if alts is None else float(alts[i])
                out[i] = apply_sensor(r.render(poses[i], altitude_m=alt), fx, rng)
        return out

    return render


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
    path = PathPolyline.from_world_xy(np.asarray(refmap.manifest["path"]["world_xy"]))
    lateral = min(4.0, refmap.grid.config.lateral_m)
    poses, stations = random_live_poses(
        path, n, seed, lateral_m=lateral, station_ranges_m=station_ranges_m
    )
    loc = Localizer(refmap, config=config, threads=threads)
    alt, alt_pred = _altitudes(refmap, np.arange(n), spread, [seed, 8])
    live = live_renderer(refmap, seed, altitude_m=alt)(poses)
    d2, err2 = [], []
    yaw_err, yaw_std, yaw_dz = [], [], []
    base_err = np.full((n, 2), np.nan)
    accepted = gross = 0
    tangent = path.tangent_yaw_at(stations)
    rng = np.random.default_rng(seed + 7)
    offsets = wrap(poses[:, 2] - tangent) + np.radians(DEROTATE_SIGMA_DEG) * rng.normal(size=n)
    for i, fix, d, is_gross in _accepted_fixes(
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


VIEW_PAIR_DISTANCES_M = (0.0, 0.05, 0.1, 0.2, 0.4)
"""Distances of the second views from random views (`_view_pairs`) [m]."""
VIEW_PAIRS = 150
"""Second views per distance by default (at most) [-]."""
VIEW_SHARED_MAX = 0.8
"""Most of a fix's error variance the coloured and view parts may carry together [-].
What is left is white, and bounds how well the graph takes the difference of two
consecutive fixes to measure the motion between them. On the PCA test world (pairs
correlated 0.98 at the same pose, beta 0.81) a view part up to 0.98 let fix errors that
changed along the path read as motion: the velocity erred, and once the gate refused
the fixes the estimate drifted 5.4 m (with 20% wrong fixes: RMSE 0.79 m, against 0.44 m
without the view part)."""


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
        for i, _, err, is_gross in _accepted_fixes(
            loc, live, second, stations[good], offsets, pred
        ):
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


def _altitudes(
    refmap: ReferenceMap, group: npt.NDArray[np.int64], spread_m: float, seed: list[int]
) -> tuple[FloatArray | None, FloatArray | None]:
    """(altitude taken from, altitude magnified by) of each view [m]; (None, None) at 0.

    One uniform offset within +-`spread_m` per group of views (a view, or a sequence).
    """
    if spread_m <= 0.0:
        return None, None
    rng = np.random.default_rng(seed)
    k = int(group.max()) + 1 if len(group) else 0
    offset = rng.uniform(-spread_m, spread_m, k)
    pred_err = ALTITUDE_PREDICTION_SIGMA_M * rng.normal(size=k)
    alt = refmap.altitude_m + offset[group]
    return alt, alt + pred_err[group]


def _accepted_fixes(
    loc: Localizer,
    live: npt.NDArray[np.uint8],
    poses: FloatArray,
    stations: FloatArray,
    offsets_rad: FloatArray,
    altitudes_m: FloatArray | None = None,
) -> Iterator[tuple[int, LocalizerFix, FloatArray, bool]]:
    """Localize each view: window on its true station, turned by its offset.

    Magnified by its predicted altitude when `altitudes_m` is given. Yields, for each
    accepted fix: (view, fix, its world xy error [m], whether it is more than
    `GROSS_ERROR_M` off).
    """
    for i in range(len(poses)):
        alt = None if altitudes_m is None else float(altitudes_m[i])
        fix = loc.localize(
            live[i], float(stations[i]), yaw_offset_rad=float(offsets_rad[i]), altitude_m=alt
        )
        if fix.accepted:
            d = np.asarray(fix.world_xy, dtype=np.float64) - poses[i, :2]
            yield i, fix, d, math.hypot(*d) > GROSS_ERROR_M


def turn_factor(offset_rad: float, turn_scale_rad: float) -> float:
    """1 + (offset / o)^2: the fix covariance's growth with the de-rotation angle."""
    if not math.isfinite(turn_scale_rad) or turn_scale_rad <= 0:
        return 1.0
    return 1.0 + (offset_rad / turn_scale_rad) ** 2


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
    alt, alt_pred = _altitudes(refmap, np.arange(n), altitude_spread_m, [seed, 6])
    live = live_renderer(refmap, seed + 5, altitude_m=alt)(poses)
    offsets = off_true + np.radians(DEROTATE_SIGMA_DEG) * rng.normal(size=n)
    g, o2 = [], []
    for i, fix, d, is_gross in _accepted_fixes(loc, live, poses, stations, offsets, alt_pred):
        if is_gross:
            continue
        g.append(float(d @ np.linalg.solve(cov_scale * fix.cov_xy_m2, d)) / 2.0)
        o2.append(float(offsets[i]) ** 2)
    if len(g) < 3:
        return math.nan
    x, y = np.asarray(o2), np.asarray(g) - 1.0
    inv = float(np.sum(x * y) / np.sum(x * x))
    return math.inf if inv <= 0 else 1.0 / math.sqrt(inv)


def fit_error_model(
    rhos: list[list[float]],
    steps_m: list[float],
    cross_steps_m: list[float],
    runs: list[list[tuple[FloatArray, FloatArray]]] | None = None,
) -> tuple[float, float, float]:
    """(beta, a [1/m], c [1/m]) of the fix error model from the sequence sets.

    The error is white plus a Gauss-Markov part of fraction beta of the variance, whose
    correlation over one step is exp(-x_j), x_j = a step_j + c dc_j; so set j's error
    correlation at lag k is beta exp(-k x_j). `rhos[j]` holds set j's measured
    correlations at lags 1, 2, ... For a given beta, each set's x_j is the one that fits
    its correlations best (least squares over every lag) and (a, c) >= 0 come from the
    x_j by least squares.

    beta itself is chosen by what the navigator needs of the model: with `runs` (each
    set's sequences of errors and variances, `_sequence_correlations`), among the betas
    whose model fits the correlations nearly as well as the best (a sum of squares within
    `LAG_FIT_SLACK` times the least), the one that makes estimates from windows of
    consecutive fixes consistent (`window_nees` = 1, with the covariance scale fitted on
    the random views: beta also absorbs any difference between the sequences' single
    fixes and those views); without, the best fit. The
    correlations alone pin beta poorly (on turku it swung between 0.16 and 0.76 with the
    seed: a few hundred views give each correlation a standard error of about 0.1), and
    the navigator's NEES follows beta (0.4: 2.08, 0.62: 1.75, 0.85: 1.57 over 18 turku
    flights). (NaN, NaN, NaN) without sets.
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
            nees = window_nees(sets, float(b), design @ rates)
            score.append(abs(math.log(nees)) if nees > 0 and math.isfinite(nees) else math.inf)
        k = int(np.argmin(score))
    rates = fits[k][0]
    return float(betas[k]), float(rates[0]), float(rates[1])


LAG_FIT_SLACK = 2.0
"""How much worse than the best fit of the correlations a model may fit them and still be
chosen for its consistency (`fit_error_model`) [-]."""
WINDOW_FIXES = (4, 8, 16)
"""Lengths of the windows of consecutive fixes `window_nees` averages over [-]: the
fused estimate averages a few to a few tens of fixes."""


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


def sequence_poses(
    path: PathPolyline,
    n: int,
    seed: int,
    lateral_m: float,
    step_m: float,
    wavelength_m: float = 40.0,
    runs: int = len(CONDITIONS),
    margin_m: float = 4.0,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """`n` poses in `runs` sequences of consecutive views `step_m` apart along the path.

    Each sequence starts at a random station and wanders sideways as a sinusoid of
    wavelength `wavelength_m` (inf: a constant offset) and random amplitude (30-80% of
    `lateral_m`) and phase; the heading is the tangent plus a smooth wobble of up to 1 deg.

    Returns:
        poses (n, 3) world x, y, yaw; stations (n,); the sequence of each pose (n,).

    Raises:
        ValueError: The path is too short for a sequence.
    """
    rng = np.random.default_rng([seed, 3])
    per = np.full(runs, n // runs)
    per[: n % runs] += 1
    poses, stations, which = [], [], []
    for r, k in enumerate(per.tolist()):
        if k == 0:
            continue
        lo, hi = margin_m, path.length_m - margin_m - (k - 1) * step_m
        if hi < lo:
            raise ValueError(
                f"path of {path.length_m:.1f} m is too short for a {(k - 1) * step_m:.1f} m "
                "calibration sequence"
            )
        s = rng.uniform(lo, hi) + step_m * np.arange(k)
        phase = rng.uniform(0, 2 * math.pi, 2)[:, None]
        arg = 2 * math.pi * (s - s[0]) / np.array([[wavelength_m], [40.0]]) + phase
        lat = rng.uniform(0.3, 0.8) * lateral_m * np.sin(arg[0])
        tangent = path.tangent_yaw_at(s)
        left = np.column_stack([-np.sin(tangent), np.cos(tangent)])
        xy = path.point_at(s) + lat[:, None] * left
        yaw = tangent + math.radians(1.0) * np.sin(arg[1])
        poses.append(np.column_stack([xy, yaw]))
        stations.append(s)
        which.append(np.full(k, r))
    return np.concatenate(poses), np.concatenate(stations), np.concatenate(which)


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
    alt, alt_pred = _altitudes(refmap, run, altitude_spread_m, [seed, 9])
    which = run % len(CONDITIONS)
    live = live_renderer(refmap, seed, condition_index=which, altitude_m=alt)(poses)
    tangent = path.tangent_yaw_at(stations)
    rng = np.random.default_rng([seed, 4])
    offsets = wrap(poses[:, 2] - tangent) + np.radians(DEROTATE_SIGMA_DEG) * rng.normal(size=n)
    err = np.full((n, 2), np.nan)
    var = np.full((n, 2), np.nan)
    for i, fix, d, is_gross in _accepted_fixes(loc, live, poses, stations, offsets, alt_pred):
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


def store_calibration(root: Path | str, calibration: FixCalibration) -> Path:
    """Write the calibration into the map's manifest (atomically), keeping its cross-date scale."""
    path = Path(root) / MANIFEST
    manifest = json.loads(path.read_text())
    cross_date = (manifest.get("calibration") or {}).get("cross_date")
    manifest["calibration"] = calibration.to_dict()
    if cross_date is not None:
        manifest["calibration"]["cross_date"] = cross_date
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def stored_calibration(refmap: ReferenceMap) -> FixCalibration | None:
    """The map's calibration, or None when it has none (a cross-date scale alone is none)."""
    d = refmap.manifest.get("calibration")
    if not d or "cov_scale" not in d:
        return None
    nan = float("nan")

    def num(key: str) -> float:
        v = d.get(key)
        return nan if v is None else float(v)

    return FixCalibration(
        cov_scale=float(d["cov_scale"]),
        yaw_var_scale=nan if d.get("yaw_var_scale") is None else float(d["yaw_var_scale"]),
        nees_raw=nan if d.get("nees_raw") is None else float(d["nees_raw"]),
        accepted=int(d.get("accepted", 0)),
        gross=int(d.get("gross", 0)),
        views=int(d.get("views", 0)),
        rmse_m=nan if d.get("rmse_m") is None else float(d["rmse_m"]),
        conditions=tuple(d.get("conditions", CONDITIONS)),
        derotated=bool(d.get("derotated", False)),
        turn_scale_rad=num("turn_scale_rad"),
        decorrelation_along_per_m=num("decorrelation_along_per_m"),
        decorrelation_cross_per_m=num("decorrelation_cross_per_m"),
        coloured_fraction=num("coloured_fraction"),
        sequence_rho1=tuple(float(v) for v in d.get("sequence_rho1") or ()),
        sequence_kappa=tuple(float(v) for v in d.get("sequence_kappa") or ()),
        sequence_cross_step_m=tuple(float(v) for v in d.get("sequence_cross_step_m") or ()),
        sequence_step_m=tuple(float(v) for v in d.get("sequence_step_m") or ()),
        sequence_views=int(d.get("sequence_views", 0)),
        altitude_spread_m=float(d.get("altitude_spread_m") or 0.0),
        heading_angles_deg=tuple(float(v) for v in d.get("heading_angles_deg") or ()),
        yaw_per_altitude_rad_per_m=num("yaw_per_altitude_rad_per_m"),
        yaw_var_scale_given_altitude=num("yaw_var_scale_given_altitude"),
        view_fraction=num("view_fraction"),
        view_length_m=num("view_length_m"),
        view_pair_corr=tuple(float(v) for v in d.get("view_pair_corr") or ()),
    )


def store_cross_date_scale(root: Path | str, cov_scale: float, places: list[str]) -> Path:
    """Write a cross-date fix covariance scale into the map's manifest (atomically).

    It goes under ``calibration.cross_date`` beside the same-date calibration, which it
    leaves as it is; `geonav nav --calibration cross-date` uses it.

    Args:
        root: The map folder.
        cov_scale: The scale (NaN: none could be fitted).
        places: The places whose accepted fixes fitted it (not this map's).
    """
    path = Path(root) / MANIFEST
    manifest = json.loads(path.read_text())
    manifest.setdefault("calibration", {})["cross_date"] = {
        "cov_scale": cov_scale,
        "method": "leave one place out: the other places' pooled NEES of accepted fixes = 2",
        "places": list(places),
    }
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(json_safe(manifest), indent=2) + "\n")
    return path


def cross_date_cov_scale(root: Path | str) -> float:
    """The cross-date fix covariance scale stored with a map (``calibration.cross_date``).

    Raises:
        InputError: The map has none (`geonav eval --pairs` writes it).
    """
    path = Path(root) / MANIFEST
    try:
        d = json.loads(path.read_text())["calibration"]["cross_date"]
        scale = float(d["cov_scale"])
    except (OSError, ValueError, KeyError, TypeError):
        raise InputError(
            f"{path}: no cross-date calibration (calibration.cross_date.cov_scale); "
            "geonav eval --pairs stores one"
        ) from None
    if not (math.isfinite(scale) and scale > 0):
        raise InputError(f"{path}: calibration.cross_date.cov_scale must be positive, got {scale}")
    return scale
