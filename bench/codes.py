"""Do the codes discriminate? Best-match accuracy on real maps, quantisation, storage.

For each encoder (the autoencoder of `--preset`, `cpu` by default, and PCA), trained on
a map's own reference views: live views rendered at random poses between the grid points
(lateral within +-4 m, yaw jitter 0.5 deg), encoded, and matched against the
+-4 m window around the true station; reported is the fraction whose best
match lies within 0.5 m of the truth, with the codes stored as float32,
float16 and int8. Maps: the first 150 m of turku (live views from the same
orthophoto), and each LEVIR-CD pair (map from image A, live views from image B,
another year). Prints one JSON object. Slow (trains several models): run
`.venv/bin/python bench/codes.py [--encoders ae,pca] [--preset cpu-dates]
[--input-norm grad] [--levir-epochs 4]`.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.imaging.render import Renderer
from geonav.map_train import train_map
from geonav.refmap.codestore import dequantise, quantise
from geonav.refmap.retrieval import best_match, random_live_poses
from geonav.refmap.store import ReferenceMap, build_map

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def live_poses(m: ReferenceMap, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random poses between grid points; returns (n, 3) poses and their stations."""
    path = PathPolyline.from_world_xy(np.asarray(m.manifest["path"]["world_xy"]))
    return random_live_poses(path, n, seed)


def best_match_rates(
    m: ReferenceMap, live: np.ndarray, poses: np.ndarray, stations: np.ndarray
) -> dict[str, float]:
    enc = m.encoder(threads=2)
    y = enc.encode(live)
    ref32 = _encode_refs(m, enc)  # the references at full precision, for the float32 figure
    out: dict[str, float] = {}
    for name in ("float32", "float16", "int8"):
        ref = ref32 if name == "float32" else dequantise(quantise(ref32, name))
        r = best_match(ref, m.grid, y, poses, stations)
        out[f"within_0.5m_{name}"] = r.hit_rate
        out[f"median_error_m_{name}"] = r.median_error_m
    return out


def _encode_refs(m: ReferenceMap, enc: object) -> np.ndarray:
    from geonav.map_encode import encode_all

    return encode_all(enc, m.views(np.arange(len(m))))  # type: ignore[arg-type]


def run_case(
    name: str,
    ortho: Path,
    path: Path,
    live_ortho: Path,
    encoders: list[str],
    epochs: int | None,
    n_live: int,
    work: Path,
    preset: str = "cpu",
    input_norm: str | None = None,
) -> dict[str, object]:
    res: dict[str, object] = {}
    for kind in encoders:
        map_dir = build_map(ortho, path, work / f"{name}_{kind}", overwrite=True)
        t0 = time.perf_counter()
        train_map(
            map_dir,
            encoder_kind=kind,
            preset=preset,
            epochs=epochs,
            # PCA left to its own input is the raw-pixel baseline here, as it was measured
            input_norm=input_norm or ("unit" if kind == "pca" else None),
            workdir=work / f"{name}_{kind}.train",
        )
        train_s = time.perf_counter() - t0
        m = ReferenceMap.open(map_dir)
        try:
            poses, stations = live_poses(m, n_live, seed=1)
            with Orthophoto.open(live_ortho, world=m.ortho.world) as lo:
                live = Renderer(lo, m.camera, m.altitude_m).render_batch(poses)
            r = best_match_rates(m, live, poses, stations)
            r["train_s"] = round(train_s, 1)
            r["references"] = len(m)
            enc = m.manifest["encoder"]
            if "seconds_per_epoch" in enc:
                r["seconds_per_epoch"] = round(enc["seconds_per_epoch"], 1)
                r["epochs"] = len(enc.get("history", []))
                r["selected_by"] = enc.get("selected_by")
                r["best_epoch"] = enc.get("best_epoch")
                r["held_out_scores"] = [
                    (int(e["step"]), round(e["score"], 4)) for e in enc.get("held_out_scores", [])
                ]
                r["best_step"] = enc.get("best_step")
            res[kind] = r
        finally:
            m.close()
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--encoders", default="ae,pca")
    ap.add_argument("--turku-epochs", type=int, default=None, help="default: the preset's")
    ap.add_argument("--levir-epochs", type=int, default=None, help="default: the preset's")
    ap.add_argument("--live", type=int, default=400, help="live views per case")
    ap.add_argument("--skip-levir", action="store_true")
    ap.add_argument("--preset", default="cpu", help="autoencoder preset (default: cpu)")
    ap.add_argument("--input-norm", default=None, help="every encoder's input (default: own)")
    ap.add_argument("--skip-turku", action="store_true")
    args = ap.parse_args()
    encoders = args.encoders.split(",")
    work = Path(tempfile.mkdtemp())
    result: dict[str, object] = {
        "bench": "codes",
        "live_views": args.live,
        "preset": args.preset,
        "input_norm": args.input_norm,
    }
    try:
        if not args.skip_turku:
            turku = DATA / "turku"
            from geonav.geo.waypoints import read_waypoints

            with Orthophoto.open(turku / "turku_mosaic.tif") as o:
                p = PathPolyline.from_waypoints(
                    read_waypoints(turku / "turku_loop.geojson"), o.world
                )
                ends = o.world.crs_from_world(p.point_at([0.0, 150.0]))
            (work / "turku150.csv").write_text(
                "x,y\n" + "\n".join(f"{float(x)!r},{float(y)!r}" for x, y in ends) + "\n"
            )
            result["turku_first_150m"] = run_case(
                "turku",
                turku / "turku_mosaic.tif",
                work / "turku150.csv",
                turku / "turku_mosaic.tif",
                encoders,
                args.turku_epochs,
                args.live,
                work,
                args.preset,
                args.input_norm,
            )
        if not args.skip_levir:
            levir: dict[str, object] = {}
            for a in sorted((DATA / "levir_cd" / "A").glob("*.png")):
                case = a.stem
                for side in ("A", "B"):
                    dst = work / f"{case}_{side}.png"
                    shutil.copyfile(DATA / "levir_cd" / side / a.name, dst)
                    # 0.5 m pixels, origin at the bottom-left corner, y north.
                    h = cv2.imread(str(dst)).shape[0]
                    dst.with_suffix(".pgw").write_text(f"0.5\n0\n0\n-0.5\n0.25\n{h * 0.5 - 0.25}\n")
                (work / f"{case}.csv").write_text("x,y\n64,28\n64,100\n")
                levir[case] = run_case(
                    case,
                    work / f"{case}_A.png",
                    work / f"{case}.csv",
                    work / f"{case}_B.png",
                    encoders,
                    args.levir_epochs,
                    args.live,
                    work,
                    args.preset,
                    args.input_norm,
                )
            result["levir_cd_A_to_B"] = levir
    finally:
        shutil.rmtree(work, ignore_errors=True)
    json.dump(
        result,
        sys.stdout,
        indent=2,
        default=lambda o: None if isinstance(o, float) and math.isnan(o) else str(o),
    )
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
