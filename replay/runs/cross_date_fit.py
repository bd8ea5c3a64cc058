"""The cross-date fix error model of each place, fitted on the other places' flights.

`geonav eval --pairs` localizes a flight across dates over every place (windows on the
truth); `place_runs` reads one such run back as the fix errors and variances along and
across the track (`geonav.localize.cross_date_model.Run`), and `leave_one_out_models` fits,
for each place, a `CrossDateModel` on the *other* places: the covariance scale that makes
their pooled NEES 2, the correlation of their errors along the flight, and, from their
flights over the wrong map (`wrong_map_scores`) and over their own (`true_map_scores`),
the localizer's null margin, and from their mean errors the maps' registration error.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.evaluate import truth_at
from geonav.localize.config import LocalizerConfig, map_scale
from geonav.localize.cross_date_model import (
    CROSS_DATE_MAX_LAG_M,
    CrossDateModel,
    Run,
    fit_cross_date_model,
    fit_map_bias,
    fit_null_margin,
    null_score,
)
from geonav.localize.fixes import read_fixes_jsonl
from geonav.refmap.store import ReferenceMap
from replay.flight.reader import Flight, FlightLogError


def leave_one_out_scales(nees_raw: list[float], accepted: list[int]) -> list[float]:
    """Per place, the covariance scale that makes the other places' pooled NEES 2.

    Args:
        nees_raw: Each place's mean NEES of its accepted fixes under the raw covariance.
        accepted: Each place's number of accepted fixes.

    Returns:
        One scale per place (NaN where the other places have no accepted fix).
    """
    out = []
    for i in range(len(nees_raw)):
        num = sum(a * e for j, (e, a) in enumerate(zip(nees_raw, accepted, strict=True)) if j != i)
        den = sum(a for j, a in enumerate(accepted) if j != i)
        out.append(num / den / 2.0 if den and math.isfinite(num) else math.nan)
    return out


def place_runs(run_dir: Path, flight_dir: Path) -> tuple[Run, float]:
    """(errors and variances along and cross track, step between frames [m]) of a run.

    Args:
        run_dir: A `geonav localize` run folder (its ``frames.jsonl``).
        flight_dir: The flight it localized, with ground truth.

    Raises:
        InputError: A missing or unreadable run, or a flight without ground truth.
    """
    frames = run_dir / "frames.jsonl"
    try:
        fixes = list(read_fixes_jsonl(frames))
    except (OSError, ValueError) as exc:
        raise InputError(f"{frames}: not a readable localizer run ({exc})") from None
    try:
        gt = Flight.open(flight_dir, tolerant=True).read_ground_truth()
    except FlightLogError as exc:
        raise InputError(str(exc)) from None
    if gt is None:
        raise InputError(f"{flight_dir}: no ground truth to fit the error model on")
    t_ns = np.array([f.t_ns for f in fixes], dtype=np.int64)
    truth = truth_at(gt, t_ns).world_xy
    err = np.full((len(fixes), 2), np.nan)
    var = np.full((len(fixes), 2), np.nan)
    for i, f in enumerate(fixes):
        if not f.accepted:
            continue
        c, s = math.cos(f.tangent_yaw_rad), math.sin(f.tangent_yaw_rad)
        rot = np.array([[c, s], [-s, c]])
        err[i] = rot @ (np.asarray(f.world_xy, dtype=np.float64) - truth[i])
        var[i] = np.diag(rot @ np.asarray(f.cov_xy_m2, dtype=np.float64) @ rot.T)
    steps = np.hypot(*np.diff(truth, axis=0).T)
    step = float(np.median(steps)) if len(steps) else math.nan
    return (err, var), step


def _map_null(refmap: ReferenceMap) -> tuple[float, float] | None:
    """The map's null (q, median) as the localizer computes it; None: none."""
    from geonav.localize.kernel import null_quantiles

    quantile = LocalizerConfig().null_quantile
    if quantile is None or not refmap.has_codes:
        return None
    far = refmap.camera.footprint_m(refmap.altitude_m)[1]
    return null_quantiles(refmap.codes(), refmap.null_positions, far, quantile)


def wrong_map_scores(map_dir: Path, flight_dir: Path, every: int = 1) -> npt.NDArray[np.float64]:
    """The best weight over the whole map of every `every`-th frame of a flight.

    For a flight over other imagery; as a `null_score` of the map's null (the one the
    localizer computes when it opens the map): the margin such a view would pass with.
    """
    from geonav.localize.localizer import Localizer

    refmap = ReferenceMap.open(map_dir)
    try:
        null = _map_null(refmap)
        if null is None:
            return np.zeros(0)
        loc = Localizer(refmap, config=LocalizerConfig(heading=False, null_quantile=None))
        whole = slice(0, len(refmap))
        peaks = []
        flight = Flight.open(flight_dir, tolerant=True)
        for i in range(0, len(flight.camera_t_ns), max(1, every)):
            frame = flight.frame(i)
            if frame.image_gray_u8 is not None:
                fix = loc.localize_window(frame.image_gray_u8, whole, frame.t_ns)
                if len(fix.top_weight):
                    peaks.append(float(fix.top_weight[0]))
    finally:
        refmap.close()
    return null_score(peaks, *null)


def true_map_scores(map_dir: Path, run_dir: Path) -> npt.NDArray[np.float64]:
    """The peak weights of a `geonav localize` run over its own map, as `null_score`s.

    For the right imagery (windows on the truth): the margin its views pass with.
    """
    frames = run_dir / "frames.jsonl"
    try:
        peaks = [float(f.top_weight[0]) for f in read_fixes_jsonl(frames) if len(f.top_weight)]
    except (OSError, ValueError) as exc:
        raise InputError(f"{frames}: not a readable localizer run ({exc})") from None
    refmap = ReferenceMap.open(map_dir)
    try:
        null = _map_null(refmap)
    finally:
        refmap.close()
    return np.zeros(0) if null is None else null_score(peaks, *null)


def leave_one_out_models(
    runs: list[tuple[Run, float]],
    scales: list[float],
    names: list[str],
    altitude_m: float,
    spacing_m: float,
    wrong_scores: list[npt.NDArray[np.float64]] | None = None,
    true_scores: list[npt.NDArray[np.float64]] | None = None,
) -> list[CrossDateModel | None]:
    """Each place's model, fitted on the other places (None where its scale is NaN).

    Args:
        runs: Each place's run and step (`place_runs`).
        scales: Each place's leave-one-out covariance scale (`leave_one_out_scales`).
        names: The places' names (recorded as the places that fitted each model).
        altitude_m: The maps' altitude [m] and ...
        spacing_m: ... grid spacing [m], which scale the longest lag fitted (`map_scale`).
        wrong_scores: Each place's `wrong_map_scores`; None: no null margin is fitted.
        true_scores: Each place's `true_map_scores`, which the margin may be raised
            toward (`fit_null_margin`); None: the wrong views' alone.
    """
    max_lag_m = CROSS_DATE_MAX_LAG_M * map_scale(altitude_m, spacing_m)
    out: list[CrossDateModel | None] = []
    for i, scale in enumerate(scales):
        if not (math.isfinite(scale) and scale > 0):
            out.append(None)
            continue
        others = [j for j in range(len(runs)) if j != i]
        beta, rate = fit_cross_date_model(
            [[runs[j][0]] for j in others], [runs[j][1] for j in others], scale, max_lag_m
        )
        margin = math.nan
        if wrong_scores is not None:
            true = None if true_scores is None else [true_scores[j] for j in others]
            margin = fit_null_margin([wrong_scores[j] for j in others], true_scores=true)
        bias = fit_map_bias([runs[j][0] for j in others])
        places = tuple(names[j] for j in others)
        out.append(CrossDateModel(scale, beta, rate, places, margin, bias))
    return out
