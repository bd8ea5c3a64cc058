"""Visual odometry between consecutive frames against the truth: scale, per-step error, cost.

Two measurements, printed as one JSON object:

1. `--ortho ORTHO`: pairs of views rendered `--step-m` apart at random poses and
   headings (a small random turn between them) through the map camera at 40 m, bare
   and with each of the simulator's camera effects (`geonav.imaging.sensor`): the
   measured over the true forward motion (its mean is the odometry's scale), and the
   median time of one `FrameOdometry.measure`.
2. `--flights F,...`: simulated flights (with ground truth) through the map camera: the
   error of each pair of consecutive frames' motion, forward and left, RMS, mean and
   99th percentile, and its lag-one correlation.

Run: `.venv/bin/python bench/visual_odometry.py --ortho demo_out/world/world.tif
[--step-m 0.2] [--flights demo_out/flights/noon,...]` (after `make demo`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from geonav.evaluate import truth_at
from geonav.geo.ortho import Orthophoto
from geonav.imaging.camera import NadirCamera
from geonav.imaging.render import Renderer
from geonav.imaging.sensor import SensorEffects, apply_sensor, sensor_preset
from geonav.nav.visual_odometry import FrameOdometry
from replay.flight.reader import Flight

CAMERA = NadirCamera(320, 160, 90.0)
ALTITUDE_M = 40.0


def scale(ortho: Path, step_m: float, pairs: int, seed: int) -> dict[str, object]:
    """Measured over true forward motion of rendered pairs, per camera effect."""
    noon = sensor_preset("noon")
    variants: dict[str, SensorEffects | None] = {
        "bare": None,
        "all_effects": noon,
        "jpeg_only": SensorEffects(
            noise_read_dn=0, noise_shot_gain=0, blur_sigma_px=0, vignetting=0
        ),
        "noise_only": SensorEffects(blur_sigma_px=0, vignetting=0, jpeg_quality=None),
        "no_jpeg": replace(noon, jpeg_quality=None),
    }
    vo = FrameOdometry(CAMERA)
    out: dict[str, object] = {}
    times: list[float] = []
    with Orthophoto.open(ortho) as o:
        r = Renderer(o, CAMERA, ALTITUDE_M)
        half_w, half_h = 0.5 * o.width_px * o.gsd_m - 50.0, 0.5 * o.height_px * o.gsd_m - 50.0
        for name, eff in variants.items():
            rng = np.random.default_rng(seed)
            ratios = []
            for _ in range(pairs):
                x, y = rng.uniform(-half_w, half_w), rng.uniform(-half_h, half_h)
                yaw, turn = rng.uniform(-math.pi, math.pi), rng.normal(0.0, 0.02)
                th = yaw + rng.normal(0.0, 0.1)
                a = r.render((x, y, yaw), ALTITUDE_M)
                b = r.render((x + step_m * math.cos(th), y + step_m * math.sin(th), yaw + turn),
                             ALTITUDE_M)  # fmt: skip
                if eff is not None:
                    a, b = apply_sensor(a, eff, rng), apply_sensor(b, eff, rng)
                t0 = time.perf_counter()
                m = vo.measure(a, b, ALTITUDE_M, turn)
                times.append(time.perf_counter() - t0)
                if m is not None:
                    ratios.append(m.forward_m / (step_m * math.cos(th - yaw)))
            q = np.asarray(ratios)
            out[name] = {"pairs_measured": len(q), "scale_mean": round(float(q.mean()), 4),
                         "scale_std": round(float(q.std()), 4)}  # fmt: skip
    out["measure_ms_median"] = round(1e3 * float(np.median(times)), 3)
    return out


def flight_errors(flight_dir: Path) -> dict[str, object]:
    """The error of the odometry of each pair of consecutive frames of a flight."""
    fl = Flight.open(flight_dir)
    gt = fl.read_ground_truth()
    if gt is None:
        raise SystemExit(f"{flight_dir}: no ground truth")
    vo = FrameOdometry(CAMERA)
    t = fl.camera_t_ns
    tr = truth_at(gt, t)
    z = np.interp(t, gt.t_ns, gt.world_t_body[:, 2])
    errors, prev = [], None
    for k in range(len(t)):
        img = fl.frame(k).image_gray_u8
        if prev is not None:
            dyaw = math.remainder(float(tr.yaw[k] - tr.yaw[k - 1]), math.tau)
            m = vo.measure(prev, img, 0.5 * float(z[k] + z[k - 1]), dyaw)
            d = tr.world_xy[k] - tr.world_xy[k - 1]
            c, s = math.cos(tr.yaw[k - 1]), math.sin(tr.yaw[k - 1])
            true = (c * d[0] + s * d[1], -s * d[0] + c * d[1])
            if m is not None:
                errors.append((m.forward_m - true[0], m.left_m - true[1]))
        prev = img
    e = np.asarray(errors)
    lag1 = [float(np.corrcoef(e[:-1, i], e[1:, i])[0, 1]) for i in range(2)]
    return {
        "pairs": len(t) - 1,
        "measured": len(e),
        "rms_forward_left_m": np.sqrt(np.mean(e**2, axis=0)).round(4).tolist(),
        "mean_forward_left_m": e.mean(axis=0).round(4).tolist(),
        "p99_abs_forward_left_m": np.quantile(np.abs(e), 0.99, axis=0).round(4).tolist(),
        "lag1_correlation": [round(v, 3) for v in lag1],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ortho", type=Path, default=None, help="orthophoto for the rendered pairs")
    ap.add_argument("--step-m", type=float, default=0.2, help="motion between a pair, m")
    ap.add_argument("--pairs", type=int, default=40, help="pairs per camera effect")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--flights", default="", help="comma-separated flight folders")
    args = ap.parse_args()
    if args.ortho is None and not args.flights:
        ap.error("give --ortho, --flights or both")
    result: dict[str, object] = {"camera": "320 x 160, 90 deg, 0.25 m/px at 40 m"}
    if args.ortho is not None:
        pairs = scale(args.ortho, args.step_m, args.pairs, args.seed)
        result["rendered_pairs"] = {"ortho": str(args.ortho), "step_m": args.step_m, **pairs}
    if args.flights:
        result["flights"] = {f: flight_errors(Path(f)) for f in args.flights.split(",")}
    json.dump(result, sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
