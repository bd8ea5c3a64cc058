"""A fixed camera's tilt from its image (`geonav.imaging.tilt.TiltMeter`) against the truth.

Views of an orthophoto through a fixed-mount 1280 x 720 radial-tangential camera (98 deg
across) at 40 m (the simulator's renderer, lighting and sensor effects of a condition), at
random poses inside the orthophoto with random roll and pitch, are levelled under an
attitude off the truth by a random rotation (sigma `--level-error-deg`) and measured. Per
world it prints, as JSON: the share of views measured, the error of the measured up
direction (RMS, median, 95th percentile), its squared z-score against the meter's sigma
(mean, and the share inside the 2-D 3-sigma bound; consistent: a mean of 2, 99.7%), the
fit's NCC, and the time per measurement (median, one core). `--sigma-scale` sets the
meter's factor on the Gauss-Newton sigma; the default is the one calibrated on the
procedural world of seed 5 (the test world) and reported on the others.

    .venv/bin/python bench/tilt.py [--worlds 5,0,11] [--ortho turku.tif ...] [--views 60]
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from geonav.geo.ortho import Orthophoto
from geonav.imaging.camera import rot_zyx
from geonav.imaging.lighting import condition_lighting
from geonav.imaging.live_camera import LiveCamera
from geonav.imaging.live_render import LiveRenderer
from geonav.imaging.sensor import apply_sensor, sensor_preset
from geonav.imaging.tilt import TiltMeter
from geonav.world.build import write_world

ALTITUDE_M = 40.0
CHI2_2DOF_3SIGMA = 11.83
"""The 99.73% quantile of chi-square with 2 dof: a consistent 2-D error is inside it as often
as a 1-D one is inside 3 sigma (its mean is 2)."""


def fixed_camera() -> LiveCamera:
    """The 1280 x 720 radial-tangential camera fixed to the body, 98 deg across.

    A little wider than the map's 90 deg camera, so that the map's view stays inside it
    under up to 4 deg of roll and 6 deg of pitch (a 90 deg camera loses it whenever the
    body rolls); wider ones see past the edges of the turku mosaic and the demo world.
    """
    body_T_cam = np.array(
        [[0.0, -1.0, 0.0, 0.1], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.05], [0, 0, 0, 1.0]]
    )
    return LiveCamera(1280, 720, (560.0, 561.0, 641.3, 358.2), "radial-tangential",
                      (-0.1, 0.008, 5e-4, -3e-4), body_T_cam, "fixed")  # fmt: skip


def _poses(ortho: Orthophoto, n: int, rng: np.random.Generator) -> np.ndarray:
    """n poses (x, y, yaw) at least 35 m inside the raster's edges."""
    corners = ortho.georef.world_from_px(np.array([[0.0, 0.0], [ortho.width_px, ortho.height_px]]))
    lo, hi = corners.min(axis=0) + 35.0, corners.max(axis=0) - 35.0
    xy = rng.uniform(lo, hi, (n, 2))
    return np.column_stack([xy, rng.uniform(-math.pi, math.pi, n)])


def run_world(ortho_path: Path, args: argparse.Namespace, seed: int) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    live = fixed_camera()
    cv2.setNumThreads(1)
    with Orthophoto.open(ortho_path) as ortho:
        render = LiveRenderer(ortho, live, ALTITUDE_M, condition_lighting(args.condition))
        meter = TiltMeter(ortho, live, ALTITUDE_M, sigma_scale=args.sigma_scale)
        effects = sensor_preset(args.condition)
        errs, zs, nccs, ms, tried = [], [], [], [], 0
        for x, y, yaw in _poses(ortho, args.views, rng):
            pitch, roll = rng.normal(0.0, math.radians(5.0), 2)
            view, on_map = render.render_masked((x, y, yaw), ALTITUDE_M, pitch, roll)
            if not on_map.all():
                continue
            tried += 1
            image = apply_sensor(view, effects, rng)
            d = rng.normal(0.0, math.radians(args.level_error_deg), 2)
            lev = (float(yaw), float(pitch + d[0]), float(roll + d[1]))
            xy = np.array([x, y]) + rng.normal(0.0, args.position_error_m, 2)
            t0 = time.perf_counter()
            m = meter.measure(image, xy, ALTITUDE_M, lev)
            ms.append((time.perf_counter() - t0) * 1e3)
            if m is None:
                continue
            up = rot_zyx(yaw, pitch, roll).T @ np.array([0.0, 0.0, 1.0])
            err = math.acos(min(1.0, float(up @ m.body_up)))
            errs.append(err)
            zs.append(err / m.sigma_rad)
            nccs.append(m.fit.ncc)
    e, z = np.degrees(np.asarray(errs)), np.asarray(zs)
    return {
        "views": tried,
        "measured": len(errs),
        "measured_share": round(len(errs) / max(tried, 1), 3),
        "error_deg_rms": round(float(np.sqrt(np.mean(e**2))), 4) if len(e) else None,
        "error_deg_median": round(float(np.median(e)), 4) if len(e) else None,
        "error_deg_p95": round(float(np.percentile(e, 95)), 4) if len(e) else None,
        "nees_mean_2dof": round(float(np.mean(z**2)), 3) if len(z) else None,
        "inside_3_sigma": round(float(np.mean(z**2 <= CHI2_2DOF_3SIGMA)), 3) if len(z) else None,
        "ncc_median": round(float(np.median(nccs)), 3) if nccs else None,
        "ms_median": round(float(np.median(ms)), 1) if ms else None,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worlds", default="5,0,11", help="procedural world seeds (300 x 200 m)")
    p.add_argument("--ortho", type=Path, nargs="*", default=[], help="real orthophotos too")
    p.add_argument("--views", type=int, default=60)
    p.add_argument("--condition", default="noon")
    p.add_argument("--level-error-deg", type=float, default=0.5)
    p.add_argument("--position-error-m", type=float, default=0.3)
    p.add_argument("--sigma-scale", type=float, default=TiltMeter.SIGMA_SCALE)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    out: dict[str, object] = {"camera": "1280x720 radial-tangential, fixed, 40 m",
                              "condition": a.condition, "sigma_scale": a.sigma_scale}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for s in [int(v) for v in a.worlds.split(",") if v]:
            files = write_world(Path(tmp) / f"w{s}.tif", size_m=(300.0, 200.0), seed=s)
            out[f"world_seed_{s}"] = run_world(files.ortho, a, a.seed)
        for path in a.ortho:
            out[path.name] = run_world(path, a, a.seed)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
