"""Kernel localizer costs and accuracy, and the NID baseline beside it.

Builds a map on the procedural world (the first 60 m of its path, the paper's
0.5 m grid out to +-5 m) with a PCA encoder fitted on the map's own views, or
takes --map (its own encoder and codes). Live views: random poses inside the
grid (station 5..55 m, lateral +-4 m, yaw = tangent +-4 deg), rendered under a
lighting condition with sensor effects, from the map's orthophoto or from
another date of the same place (--live-epoch, --live-ortho); the predicted
station is the true one +-1 m. Reports, as one JSON object:

- per-frame time split (window, rotate, encode, codes, kernel, heading, rest,
  total; median and p95 ms) for the single-batch localizer and for the paper's
  order (live, kernel, then the rotations), with the ratio of the frame time to
  one bare batched encoder call (batch of 12, and the batch the localizer really
  sends) measured in the same run;
- the time per comparison: one kernel inner product (amortised over a window)
  vs one NID between two views (ours: 320 x 160; also 560 x 315 = the paper's
  176,400 px), the paper's 0.26 ms vs 109 ms;
- heading-search variants (11 angles, 5 angles, off; the paper's estimator and
  the parabola) with position and heading RMSE, acceptance and frame time;
- the NID localizer on the first --nid-frames frames: accuracy and time.

Threads: BLAS and OpenCV are pinned to --threads (default 1) before numpy loads,
so that the numbers do not depend on what else the machine runs.
Run: `.venv/bin/python bench/localizer.py [--map MAP] [--frames 60] [--nid-frames 6]`.
"""

from __future__ import annotations

import argparse
import os
import sys


def _pin_threads(argv: list[str]) -> int:
    n = 1
    for i, a in enumerate(argv):
        if a == "--threads" and i + 1 < len(argv):
            n = int(argv[i + 1])
        elif a.startswith("--threads="):
            n = int(a.split("=", 1)[1])
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)
    return n


THREADS = _pin_threads(sys.argv)

import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from geonav.codes.encoder import Encoder, PcaEncoder  # noqa: E402
from geonav.geo.ortho import Orthophoto  # noqa: E402
from geonav.geo.path import PathPolyline  # noqa: E402
from geonav.geo.waypoints import write_waypoints_csv  # noqa: E402
from geonav.imaging.lighting import condition_lighting  # noqa: E402
from geonav.imaging.render import Renderer  # noqa: E402
from geonav.imaging.sensor import apply_sensor, sensor_preset  # noqa: E402
from geonav.localize.config import LocalizerConfig  # noqa: E402
from geonav.localize.fixes import LocalizerFix  # noqa: E402
from geonav.localize.kernel import kernel_weights  # noqa: E402
from geonav.localize.localizer import Localizer  # noqa: E402
from geonav.localize.nid import NidLocalizer, nid, nid_many  # noqa: E402
from geonav.refmap.codestore import write_codes  # noqa: E402
from geonav.refmap.store import ReferenceMap, build_map  # noqa: E402
from geonav.world.build import write_world  # noqa: E402

PATH_M = 60.0


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    return {
        "median": round(float(np.median(a)), 4),
        "p95": round(float(np.percentile(a, 95)), 4),
    }


def _time_ms(fn: Any, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


WORLD_SIZE_M = (300.0, 220.0)


def _build_map(tmp: Path, seed: int) -> Path:
    world = write_world(tmp / "world.tif", size_m=WORLD_SIZE_M, seed=seed)
    xy = np.loadtxt(world.path, delimiter=",", skiprows=1)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.searchsorted(cum, PATH_M))
    end = xy[k - 1] + (xy[k] - xy[k - 1]) * (PATH_M - cum[k - 1]) / seg[k - 1]
    path = write_waypoints_csv(tmp / "path60.csv", np.vstack([xy[:k], end]))
    return build_map(world.ortho, path, tmp / "map")


def _fit_pca(root: Path, tmp: Path) -> dict[str, Any]:
    m = ReferenceMap.open(root)
    try:
        t0 = time.perf_counter()
        views = m.views(np.arange(len(m)))
        render_s = time.perf_counter() - t0
    finally:
        m.close()
    t0 = time.perf_counter()
    pca = PcaEncoder.fit(views[::3], code_dim=256)
    fit_s = time.perf_counter() - t0
    codes = np.concatenate([pca.encode(views[i : i + 256]) for i in range(0, len(views), 256)])
    write_codes(root, pca.save(tmp / "pca.npz"), "pca", codes)
    return {
        "encoder": "pca",
        "code_dim": pca.code_dim,
        "render_s": round(render_s, 2),
        "fit_s": round(fit_s, 2),
    }


def _live_frames(
    refmap: ReferenceMap, ortho: Orthophoto, n: int, condition: str, seed: int
) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
    """(image, true pose (x, y, yaw), true station, predicted station) per frame."""
    rng = np.random.default_rng(seed)
    path = PathPolyline.from_world_xy(refmap.manifest["path"]["world_xy"])
    renderer = Renderer(
        ortho, refmap.camera, refmap.altitude_m, lighting=condition_lighting(condition)
    )
    effects = sensor_preset(condition)
    lo, hi = 5.0, min(path.length_m - 5.0, 55.0)
    out = []
    for _ in range(n):
        s = float(rng.uniform(lo, hi))
        lat = float(rng.uniform(-4.0, 4.0))
        c, t = path.point_at([s])[0], float(path.tangent_yaw_at([s])[0])
        pose = np.array(
            [
                c[0] - math.sin(t) * lat,
                c[1] + math.cos(t) * lat,
                t + math.radians(rng.uniform(-4.0, 4.0)),
            ]
        )
        img = apply_sensor(renderer.render(pose), effects, rng)
        out.append((img, pose, s, s + float(rng.uniform(-1.0, 1.0))))
    return out


def _errors(fixes: list[LocalizerFix], frames: list[Any]) -> dict[str, Any]:
    pos, yaw, std_yaw, accepted_pos = [], [], [], []
    for fix, (_, pose, _, _) in zip(fixes, frames, strict=True):
        if np.all(np.isfinite(fix.world_xy)):
            e = float(np.linalg.norm(fix.world_xy - pose[:2]))
            pos.append(e)
            if fix.accepted:
                accepted_pos.append(e)
        if fix.has_heading:
            yaw.append(math.degrees(math.remainder(fix.yaw_rad - pose[2], math.tau)))
            std_yaw.append(math.degrees(fix.std_yaw_rad))

    def rmse(v: list[float]) -> float | None:
        return round(math.sqrt(float(np.mean(np.square(v)))), 3) if v else None

    return {
        "position_rmse_m": rmse(pos),
        "position_p95_m": round(float(np.percentile(pos, 95)), 3) if pos else None,
        "accepted_position_rmse_m": rmse(accepted_pos),
        "accepted_fraction": round(sum(f.accepted for f in fixes) / len(fixes), 3),
        "heading_rmse_deg": rmse(yaw),
        "heading_p95_abs_deg": round(float(np.percentile(np.abs(yaw), 95)), 3) if yaw else None,
        "std_yaw_median_deg": round(statistics.median(std_yaw), 3) if std_yaw else None,
        "statuses": dict(Counter(f.status.value for f in fixes)),
    }


def _run_kernel(
    refmap: ReferenceMap, encoder: Encoder, cfg: LocalizerConfig, frames: list[Any]
) -> tuple[list[LocalizerFix], dict[str, Any]]:
    loc = Localizer(refmap, encoder=encoder, config=cfg)
    loc.localize(frames[0][0], frames[0][3])  # warm-up
    fixes = [loc.localize(img, pred, t_ns=i) for i, (img, _, _, pred) in enumerate(frames)]
    stages = list(fixes[0].timings_ms)
    timing = {k: _stats([f.timings_ms[k] for f in fixes]) for k in stages}
    return fixes, {"timings_ms": timing, **_errors(fixes, frames)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--map", type=Path, default=None, help="a map with codes (default: build one)")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--nid-frames", type=int, default=6)
    ap.add_argument("--condition", default="noon")
    ap.add_argument(
        "--live-epoch",
        type=int,
        default=0,
        help="render the live views from this date of the built world (0: the map's own)",
    )
    ap.add_argument("--live-ortho", type=Path, default=None, help="live views from this ortho")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="BLAS/OpenCV/onnxruntime threads")
    args = ap.parse_args()
    cv2.setNumThreads(THREADS)
    out: dict[str, Any] = {"bench": "localizer", "threads": THREADS, "condition": args.condition}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        if args.map is None:
            t0 = time.perf_counter()
            root = _build_map(tmp, args.seed)
            if args.live_epoch:
                live = write_world(
                    tmp / "live.tif", size_m=WORLD_SIZE_M, seed=args.seed, epoch=args.live_epoch
                )
                args.live_ortho = live.ortho
            out["map"] = {"source": f"procedural world seed {args.seed}, first {PATH_M:.0f} m"}
            out["map"]["build_s"] = round(time.perf_counter() - t0, 2)
            out["map"].update(_fit_pca(root, tmp))
        else:
            root = args.map
            out["map"] = {"source": str(root)}
        refmap = ReferenceMap.open(root)
        try:
            _bench(refmap, args, out)
        finally:
            refmap.close()
    print(json.dumps(out, indent=2))
    return 0


def _bench(refmap: ReferenceMap, args: argparse.Namespace, out: dict[str, Any]) -> None:
    encoder = refmap.encoder(threads=THREADS)
    out["map"].update(
        {
            "num_references": len(refmap),
            "encoder_kind": refmap.manifest["encoder"]["kind"],
            "code_dim": int(encoder.code_dim),
        }
    )
    if args.live_ortho is not None:
        with Orthophoto.open(args.live_ortho, world=refmap.ortho.world) as live_ortho:
            frames = _live_frames(refmap, live_ortho, args.frames, args.condition, args.seed + 1)
        out["live"] = f"epoch {args.live_epoch}" if args.live_epoch else str(args.live_ortho)
    else:
        frames = _live_frames(refmap, refmap.ortho, args.frames, args.condition, args.seed + 1)
        out["live"] = "the map's orthophoto"
    out["frames"] = len(frames)
    sl = refmap.window(frames[0][3], 4.0)
    out["window_size"] = sl.stop - sl.start

    # Bare encoder calls, same run.
    img = frames[0][0]
    bare: dict[str, Any] = {}
    for b in (1, 5, 11, 12):
        batch = np.repeat(img[None], b, axis=0)
        encoder.encode(batch)
        bare[f"batch{b}_ms"] = _stats(_time_ms(lambda batch=batch: encoder.encode(batch), 40))
    # The halves the localizer calls: one normalisation, then the network on 11 images.
    normed = encoder.normalise(img[None])
    bare["normalise1_ms"] = _stats(_time_ms(lambda: encoder.normalise(img[None]), 40))
    batch11 = np.repeat(normed, 11, axis=0)
    bare["network11_ms"] = _stats(_time_ms(lambda: encoder.encode_normalised(batch11), 40))
    out["bare_encoder"] = bare

    base = LocalizerConfig()
    variants = {
        "paper_11_angles_single_batch": base,
        "paper_11_angles_sequential": replace(base, single_batch=False),
        "paper_5_angles": replace(base, heading_angles_deg=(-4.0, -2.0, 0.0, 2.0, 4.0)),
        "parabola_11_angles": replace(base, heading_estimator="parabola"),
        "parabola_5_angles": replace(
            base, heading_estimator="parabola", heading_angles_deg=(-4.0, -2.0, 0.0, 2.0, 4.0)
        ),
        "heading_off": replace(base, heading=False),
        "paper_11_angles_constant_border": replace(base, heading_border="constant"),
    }
    kernel: dict[str, Any] = {}
    fixes_default: list[LocalizerFix] = []
    for name, cfg in variants.items():
        fixes, rep = _run_kernel(refmap, encoder, cfg, frames)
        rep["angles_deg"] = list(cfg.heading_angles_deg) if cfg.heading else []
        kernel[name] = rep
        if name == "paper_11_angles_single_batch":
            fixes_default = fixes
    out["kernel"] = kernel
    total = kernel["paper_11_angles_single_batch"]["timings_ms"]["total"]["median"]
    seq = kernel["paper_11_angles_sequential"]["timings_ms"]["total"]["median"]
    out["frame_vs_bare_encoder"] = {
        "frame_total_median_ms": total,
        "sequential_total_median_ms": seq,
        "ratio_to_bare_batch12": round(total / bare["batch12_ms"]["median"], 3),
        "ratio_to_bare_batch11": round(total / bare["batch11_ms"]["median"], 3),
        "sequential_ratio_to_bare_batch12": round(seq / bare["batch12_ms"]["median"], 3),
    }
    acc = [f for f in fixes_default if f.accepted]
    if acc:
        sig = np.array([np.sqrt(np.diag(f.cov_along_cross_m2)) for f in acc])
        out["kernel_sigma_along_cross_median_m"] = [round(float(v), 3) for v in np.median(sig, 0)]

    # Per comparison: kernel vs NID.
    Y = refmap.codes(sl)
    y = encoder.encode(img[None])[0]
    k = len(Y)
    kern_ms = _time_ms(lambda: kernel_weights(Y, y), 200)
    one_ms = _time_ms(lambda: float(np.dot(Y[0], y)), 2000)
    views = refmap.views(np.arange(sl.start, sl.stop))
    pair_ms = _time_ms(lambda: nid(img, views[0]), 30)
    many_ms = _time_ms(lambda: nid_many(img, views), 3)
    big_a = cv2.resize(img, (560, 315), interpolation=cv2.INTER_LINEAR)
    big_b = cv2.resize(views[0], (560, 315), interpolation=cv2.INTER_LINEAR)
    big_ms = _time_ms(lambda: nid(big_a, big_b), 20)
    out["per_comparison"] = {
        "window_references": k,
        "kernel_window_ms": _stats(kern_ms),
        "kernel_per_comparison_ms": round(statistics.median(kern_ms) / k, 5),
        "kernel_single_dot_ms": round(statistics.median(one_ms), 5),
        "nid_pair_320x160_ms": round(statistics.median(pair_ms), 3),
        "nid_batched_per_comparison_ms": round(statistics.median(many_ms) / k, 3),
        "nid_pair_560x315_ms": round(statistics.median(big_ms), 3),
        "paper_kernel_ms": 0.26,
        "paper_mi_ms": 109.0,
    }

    # NID localizer on a few frames.
    n = min(args.nid_frames, len(frames))
    if n:
        nl = NidLocalizer(refmap)
        nfix = [nl.localize(im, pred, t_ns=i) for i, (im, _, _, pred) in enumerate(frames[:n])]
        rep = _errors(nfix, frames[:n])
        rep["timings_ms"] = {t: _stats([f.timings_ms[t] for f in nfix]) for t in nfix[0].timings_ms}
        rep["kernel_same_frames"] = _errors(fixes_default[:n], frames[:n])
        out["nid"] = rep


if __name__ == "__main__":
    sys.exit(main())
