"""Rendering and localizing live views as a flight takes them, for the calibration.

Every calibration view is taken as a flight takes it: rendered under one of the paper's six
lighting conditions with that condition's sensor effects (`live_renderer`), from up to
`ALTITUDE_SPREAD_M` (`geonav.localize.calibration`) off the map's altitude, then localized
with the window centred on its true station, turned by a predicted heading (the truth plus
N(0, `DEROTATE_SIGMA_DEG`)) and magnified back by a predicted altitude (the truth plus
N(0, `ALTITUDE_PREDICTION_SIGMA_M`)) as the navigator does (`accepted_fixes`).
`sequence_poses` lays out consecutive views as a flight sees them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator

import numpy as np
import numpy.typing as npt

from geonav.geo.path import PathPolyline
from geonav.imaging.lighting import CONDITIONS, condition_lighting
from geonav.imaging.render import Renderer
from geonav.imaging.sensor import apply_sensor, sensor_preset
from geonav.localize.fixes import LocalizerFix
from geonav.localize.localizer import Localizer
from geonav.refmap.store import ReferenceMap

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

DEROTATE_SIGMA_DEG = 0.3
"""Heading error of the prediction the calibration views are turned by [deg] (the fused
heading's RMSE on the demo and turku flights is 0.1-0.2 deg)."""


ALTITUDE_PREDICTION_SIGMA_M = 0.2
"""Error of the altitude the calibration views are magnified by (the navigator's
predicted altitude errs about this much) [m]."""


GROSS_ERROR_M = 3.0
"""Fixes further than this from the truth do not enter the calibration [m]."""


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


def view_altitudes(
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


def accepted_fixes(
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
