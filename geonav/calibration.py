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
sees them (consecutive views `SEQUENCE_STEP` grid spacings apart, the window on the
truth, six conditions) at three rates of sideways motion (`SEQUENCE_WANDERS_M`: none,
slow, fast), measures for each the sum of the correlations of the fixes' errors out to
`SEQUENCE_MAX_LAG_M`, kappa = 1 + 2 sum_k rho_k, and fits the model

    rho(one step) = exp(-x),  x = a |da| + c |dc|,   kappa = coth(x / 2),

da, dc the step along and across the path, a and c >= 0 the decorrelation rates, by
least squares on x = 2 atanh(1 / kappa).
The navigator discounts each fix by the kappa of its own step since the previous one.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.appearance import CONDITIONS, apply_sensor, condition_lighting, sensor_preset
from geonav.evaluate import wrap
from geonav.files import atomic_file
from geonav.localizer import Localizer, LocalizerConfig
from geonav.path import PathPolyline
from geonav.refmap import MANIFEST, ReferenceMap
from geonav.render import Renderer
from geonav.retrieval import random_live_poses

logger = logging.getLogger(__name__)

DEROTATE_SIGMA_DEG = 0.3
"""Heading error of the prediction the calibration views are turned by [deg] (the fused
heading's RMSE on the demo and turku flights is 0.1-0.2 deg)."""
GROSS_ERROR_M = 3.0
"""Fixes further than this from the truth do not enter the calibration [m]."""
SEQUENCE_STEP = 0.93
"""Distance between consecutive sequence views, in grid spacings [-] (not a whole number,
so that the views sweep every phase of the grid as a flight does)."""
SEQUENCE_MAX_LAG_M = 4.0
"""Sum the sequences' error correlations out to this distance [m]."""
SEQUENCE_WANDERS_M = (math.inf, 200.0, 40.0)
"""Wavelengths of the three sequence sets' lateral wander [m] (inf: a constant offset)."""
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
    decorrelation_along_per_m: float = math.nan
    """a of the fix error correlation model (module docstring) [1/m]; NaN: not measured
    (a map calibrated before sequences were)."""
    decorrelation_cross_per_m: float = math.nan
    """c of the same model [1/m]."""
    sequence_kappa: tuple[float, ...] = ()
    """kappa of each sequence set (`SEQUENCE_WANDERS_M`) [-]."""
    sequence_cross_step_m: tuple[float, ...] = ()
    """Mean sideways step of each sequence set [m]."""
    sequence_step_m: float = math.nan
    """Distance between consecutive sequence views along the path [m]."""
    sequence_views: int = 0
    """Sequence views rendered [-]."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN -> None)."""
        d = asdict(self)
        d["conditions"] = list(self.conditions)
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()
        }


def live_renderer(
    refmap: ReferenceMap, seed: int, condition_index: npt.ArrayLike | None = None
) -> Callable[[npt.NDArray[np.float64]], npt.NDArray[np.uint8]]:
    """A renderer of poses as a flight would see them.

    The k-th pose is rendered under the k-th of the six lighting conditions (cyclically:
    relit orthophoto, shadows where heights exist) with that condition's sensor effects,
    or under `CONDITIONS[condition_index[k]]` when that is given.
    """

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
                out[i] = apply_sensor(r.render(poses[i]), fx, rng)
        return out

    return render


def calibrate_fix_covariance(
    refmap: ReferenceMap,
    n: int = 300,
    seed: int = 11,
    station_ranges_m: list[tuple[float, float]] | None = None,
    config: LocalizerConfig | None = None,
    threads: int = 2,
    derotate: bool = True,
    sequence_views: int | None = None,
) -> FixCalibration:
    """Localize `n` rendered live views and fit the covariance scales (module docstring).

    With `derotate` (the default) each view is localized as the navigator does it, turned
    by its heading's offset from the path tangent as a prediction would give it (the true
    offset plus N(0, `DEROTATE_SIGMA_DEG`)); otherwise as ``geonav localize`` does,
    unturned.

    Args:
        refmap: An opened map with codes.
        n: Live views (spread over the six conditions).
        seed: Seed of poses and sensor noise.
        station_ranges_m: Draw the views' stations in these ranges (held-out stations);
            default the whole path.
        config: Localizer settings (default: the localizer's defaults).
        threads: Encoder threads.
        derotate: Turn the live views by their predicted heading offset first.
        sequence_views: Views of the correlation sequences (default `n`; 0: none). They
            run over the whole path (the correlation is the kernel's and the grid's, not
            a matter of which stations trained the encoder).
    """
    path = PathPolyline.from_world_xy(np.asarray(refmap.manifest["path"]["world_xy"]))
    lateral = min(4.0, refmap.grid.config.lateral_m)
    poses, stations = random_live_poses(
        path, n, seed, lateral_m=lateral, station_ranges_m=station_ranges_m
    )
    loc = Localizer(refmap, config=config, threads=threads)
    live = live_renderer(refmap, seed)(poses)
    d2, yaw_z2, err2 = [], [], []
    accepted = gross = 0
    tangent = path.tangent_yaw_at(stations)
    rng = np.random.default_rng(seed + 7)
    offsets = wrap(poses[:, 2] - tangent) + np.radians(DEROTATE_SIGMA_DEG) * rng.normal(size=n)
    for i in range(n):
        fix = loc.localize(
            live[i], float(stations[i]), yaw_offset_rad=float(offsets[i]) if derotate else 0.0
        )
        if not fix.accepted:
            continue
        accepted += 1
        d = fix.world_xy - poses[i, :2]
        if math.hypot(*d) > GROSS_ERROR_M:
            gross += 1
            continue
        d2.append(float(d @ np.linalg.solve(fix.cov_xy_m2, d)))
        err2.append(float(d @ d))
        if fix.has_heading and fix.std_yaw_rad > 0:
            yaw_z2.append(float(wrap(fix.yaw_rad - poses[i, 2]) / fix.std_yaw_rad) ** 2)
    nees = float(np.mean(d2)) if d2 else math.nan
    m = n if sequence_views is None else sequence_views
    step = SEQUENCE_STEP * refmap.grid.config.spacing_m
    kappas, cross_steps = [], []
    if m >= 2 * len(CONDITIONS) * len(SEQUENCE_WANDERS_M):
        for j, wavelength in enumerate(SEQUENCE_WANDERS_M):
            k, dc = _sequence_kappa(
                refmap, loc, path, m // len(SEQUENCE_WANDERS_M), seed + j, lateral, step,
                wavelength,
            )  # fmt: skip
            kappas.append(k)
            cross_steps.append(dc)
    rate_a, rate_c = fit_decorrelation(kappas, step, cross_steps)
    cal = FixCalibration(
        cov_scale=nees / 2.0 if d2 else 1.0,
        yaw_var_scale=float(np.mean(yaw_z2)) if yaw_z2 else math.nan,
        nees_raw=nees,
        accepted=accepted,
        gross=gross,
        views=n,
        rmse_m=float(np.sqrt(np.mean(err2))) if err2 else math.nan,
        derotated=derotate,
        decorrelation_along_per_m=rate_a,
        decorrelation_cross_per_m=rate_c,
        sequence_kappa=tuple(kappas),
        sequence_cross_step_m=tuple(cross_steps),
        sequence_step_m=step if kappas else math.nan,
        sequence_views=m if kappas else 0,
    )
    logger.info(
        "calibration: %d/%d accepted, mean NEES %.3f -> covariance scale %.4f, yaw %.3f; "
        "sequences: kappa %s -> decorrelation %.2f /m along, %.1f /m across",
        accepted,
        n,
        nees,
        cal.cov_scale,
        cal.yaw_var_scale,
        ", ".join(f"{k:.2f}" for k in kappas),
        rate_a,
        rate_c,
    )
    return cal


def fit_decorrelation(
    kappas: list[float], step_m: float, cross_steps_m: list[float]
) -> tuple[float, float]:
    """(a, c) [1/m] of the model in the module docstring from the sets' kappas.

    Least squares on x_j = a step + c dc_j with a, c >= 0; (NaN, NaN) without sets.
    """
    ok = [j for j, k in enumerate(kappas) if math.isfinite(k) and math.isfinite(cross_steps_m[j])]
    if not ok:
        return math.nan, math.nan
    x = np.array([
        SEQUENCE_X_MAX if kappas[j] <= 1.0 / math.tanh(SEQUENCE_X_MAX / 2)
        else 2.0 * math.atanh(1.0 / kappas[j])
        for j in ok
    ])  # fmt: skip
    a = np.column_stack([np.full(len(ok), step_m), np.asarray(cross_steps_m)[ok]])
    best: tuple[float, npt.NDArray[np.float64]] | None = None
    for cols in ([0, 1], [0], [1]):  # non-negative least squares on two unknowns
        sol, *_ = np.linalg.lstsq(a[:, cols], x, rcond=None)
        if np.any(sol < 0):
            continue
        inv = np.zeros(2)
        inv[cols] = sol
        cost = float(np.sum((a @ inv - x) ** 2))
        if best is None or cost < best[0]:
            best = (cost, inv)
    inv = best[1] if best is not None else np.zeros(2)
    return float(inv[0]), float(inv[1])


def step_kappa(da_m: float, dc_m: float, rate_along_per_m: float, rate_cross_per_m: float) -> float:
    """The discount of a fix one step (da, dc) on: coth(x / 2), x = a |da| + c |dc|."""
    x = rate_along_per_m * abs(da_m) + rate_cross_per_m * abs(dc_m)
    return math.inf if x <= 0 else 1.0 / math.tanh(x / 2)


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


def _sequence_kappa(
    refmap: ReferenceMap,
    loc: Localizer,
    path: PathPolyline,
    n: int,
    seed: int,
    lateral_m: float,
    step_m: float,
    wavelength_m: float,
) -> tuple[float, float]:
    """One sequence set's kappa and mean sideways step [m].

    kappa = 1 + 2 sum_k rho_k of consecutive fixes' errors, along and cross track pooled.
    """
    poses, stations, run = sequence_poses(path, n, seed, lateral_m, step_m, wavelength_m)
    live = live_renderer(refmap, seed, condition_index=run % len(CONDITIONS))(poses)
    tangent = path.tangent_yaw_at(stations)
    rng = np.random.default_rng([seed, 4])
    offsets = wrap(poses[:, 2] - tangent) + np.radians(DEROTATE_SIGMA_DEG) * rng.normal(size=n)
    err = np.full((n, 2), np.nan)
    for i in range(n):
        fix = loc.localize(live[i], float(stations[i]), yaw_offset_rad=float(offsets[i]))
        d = fix.world_xy - poses[i, :2]
        if fix.accepted and math.hypot(*d) <= GROSS_ERROR_M:
            c, s = math.cos(tangent[i]), math.sin(tangent[i])
            err[i] = (c * d[0] + s * d[1], -s * d[0] + c * d[1])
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
    return (1.0 + 2.0 * float(np.sum(rho)) if rho else math.nan), cross_step


def store_calibration(root: Path | str, calibration: FixCalibration) -> Path:
    """Write the calibration into the map's manifest (atomically)."""
    path = Path(root) / MANIFEST
    manifest = json.loads(path.read_text())
    manifest["calibration"] = calibration.to_dict()
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def stored_calibration(refmap: ReferenceMap) -> FixCalibration | None:
    """The map's calibration, or None when it has none."""
    d = refmap.manifest.get("calibration")
    if not d:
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
        decorrelation_along_per_m=num("decorrelation_along_per_m"),
        decorrelation_cross_per_m=num("decorrelation_cross_per_m"),
        sequence_kappa=tuple(float(v) for v in d.get("sequence_kappa") or ()),
        sequence_cross_step_m=tuple(float(v) for v in d.get("sequence_cross_step_m") or ()),
        sequence_step_m=num("sequence_step_m"),
        sequence_views=int(d.get("sequence_views", 0)),
    )
