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

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN -> None)."""
        d = asdict(self)
        d["conditions"] = list(self.conditions)
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()
        }


def live_renderer(
    refmap: ReferenceMap, seed: int
) -> Callable[[npt.NDArray[np.float64]], npt.NDArray[np.uint8]]:
    """A renderer of poses as a flight would see them.

    The k-th pose is rendered under the k-th of the six lighting conditions (cyclically:
    relit orthophoto, shadows where heights exist) with that condition's sensor effects.
    """

    def render(poses: npt.NDArray[np.float64]) -> npt.NDArray[np.uint8]:
        rng = np.random.default_rng([seed, 2])
        out = np.empty((len(poses), refmap.camera.height_px, refmap.camera.width_px), np.uint8)
        for c, cond in enumerate(CONDITIONS):
            idx = np.arange(c, len(poses), len(CONDITIONS))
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
    cal = FixCalibration(
        cov_scale=nees / 2.0 if d2 else 1.0,
        yaw_var_scale=float(np.mean(yaw_z2)) if yaw_z2 else math.nan,
        nees_raw=nees,
        accepted=accepted,
        gross=gross,
        views=n,
        rmse_m=float(np.sqrt(np.mean(err2))) if err2 else math.nan,
        derotated=derotate,
    )
    logger.info(
        "calibration: %d/%d accepted, mean NEES %.3f -> covariance scale %.4f, yaw %.3f",
        accepted,
        n,
        nees,
        cal.cov_scale,
        cal.yaw_var_scale,
    )
    return cal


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
    )
