"""Benchmark of an area map: build and encode time and store size per km^2, and a flight off
its planned path.

On the real turku mosaic (../shared/data/turku, 588 m x 330 m): the largest rectangle whose
every 40 m-altitude view stays on the mosaic (inset `--inset` metres from its edges) is
covered with `geonav map build --area` (tracks along the mosaic's long axis, the default
0.5 m grid out to +-5 m, tracks 10.5 m apart) and encoded by `geonav map train` (PCA on
edges by default: `--encoder`). Then two flights of the same length and seed over it: one
along a line through the area's middle (the planned path), one that leaves it, drifting
`--off` metres to the side over its first half and flying on there. Both navigated online;
reported: their RMSE, frames with a pose, and the ratio.

Run: `.venv/bin/python bench/area_map.py [--work bench_out/area] [--inset 60] [--off 50]
[--encoder pca|ae] [--encoder-file MAP] [--workers N] [--reuse] [--max-frames N]`
(`--reuse`: the map of an earlier run, its training's timings from its manifest;
`--encoder-file`: encode with another map's encoder, e.g. the corridor autoencoder of
bench/turku_localize.py; `--workers N`: in tiles on an embedded Ray). Prints one JSON
object.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from geonav.geo.ortho import Orthophoto
from geonav.map_train import train_map
from geonav.refmap.store import ReferenceMap, build_map
from replay.cluster import RayTileEncoder
from replay.runs.nav import nav_flight
from replay.sim.flight import SimConfig, simulate_flight
from replay.sim.trajectory import TrajectoryConfig

ROOT = Path(__file__).resolve().parents[1]
MOSAIC = ROOT.parent / "shared" / "data" / "turku" / "turku_mosaic.tif"


def _csv(path: Path, xy: np.ndarray) -> Path:
    path.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in xy.tolist()))
    return path


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _ratio(nav: dict) -> float | None:
    rmse = [nav.get(k, {}).get("rmse_horizontal_m") for k in ("off_path", "on_path")]
    return rmse[0] / rmse[1] if all(rmse) else None


def window_query_us(map_dir: Path, n: int = 20000) -> float:
    """Median time of one window query and the read of its codes, at random stations [us]."""
    refmap = ReferenceMap.open(map_dir)
    try:
        st = refmap.grid.station_m
        times = []
        for s in np.random.default_rng(0).uniform(st.min(), st.max(), n):
            t0 = time.perf_counter_ns()
            refmap.codes(refmap.window(float(s), 4.0))
            times.append(time.perf_counter_ns() - t0)
    finally:
        refmap.close()
    return float(np.median(times)) / 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=ROOT / "bench_out" / "area")
    ap.add_argument("--ortho", type=Path, default=MOSAIC)
    ap.add_argument("--inset", type=float, default=60.0, help="metres in from every edge")
    ap.add_argument("--off", type=float, default=50.0, help="how far the flight leaves [m]")
    ap.add_argument("--encoder", default="pca", choices=("pca", "ae"))
    ap.add_argument(
        "--encoder-file",
        type=Path,
        default=None,
        help="encode with this map's (or file's) encoder instead of fitting one",
    )
    ap.add_argument(
        "--workers",
        type=int,
        default=1,
        help="encode in tiles on an embedded Ray of this many workers",
    )
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--reuse", action="store_true", help="keep WORK/map (built and trained)")
    ap.add_argument("--max-frames", type=int, default=None, help="navigate only these")
    ap.add_argument("--skip-flights", action="store_true", help="the map's figures only")
    args = ap.parse_args()
    if not args.ortho.is_file():
        raise SystemExit(f"{args.ortho}: missing (the shared data)")
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    with Orthophoto.open(args.ortho) as o:
        w, h = o.width_px, o.height_px
        px = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
        corners = o.georef.world_from_px(px)
        lo, hi = corners.min(axis=0) + args.inset, corners.max(axis=0) - args.inset
        ring = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        area = _csv(work / "area.csv", o.world.crs_from_world(ring))
        # the planned path along the middle, and one that drifts `off` to the side (left)
        mid_y, length = 0.5 * (lo[1] + hi[1]), hi[0] - lo[0] - 10.0
        x = lo[0] + 5.0 + np.linspace(0.0, length, 40)
        drift = np.clip((x - x[0]) / (0.5 * length), 0.0, 1.0)
        side = -1.0 if mid_y + args.off > hi[1] - 5.0 else 1.0
        planned = np.column_stack([x, np.full_like(x, mid_y)])
        leaving = np.column_stack([x, mid_y + side * args.off * (3 - 2 * drift) * drift**2])
        on = _csv(work / "on_path.csv", o.world.crs_from_world(planned))
        off = _csv(work / "off_path.csv", o.world.crs_from_world(leaving))
    t0 = time.perf_counter()
    scratch = work / ("map" if not args.reuse else "map_rebuilt")
    map_dir = build_map(args.ortho, None, scratch, area_file=area, overwrite=True,
                        progress=True)  # fmt: skip
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    if args.reuse:  # the map of an earlier run: its training's own timings
        map_dir = work / "map"
        enc = json.loads((map_dir / "manifest.json").read_text())["encoder"]
        train_s = math.nan
    else:
        tiles = RayTileEncoder(args.workers, progress=True) if args.workers > 1 else None
        train_map(map_dir, encoder_kind=args.encoder, workdir=work / "train", progress=True,
                  encoder_file=args.encoder_file, tiles=tiles)  # fmt: skip
        train_s = time.perf_counter() - t0
        enc = json.loads((map_dir / "manifest.json").read_text())["encoder"]
    refmap = ReferenceMap.open(map_dir)
    try:
        n_refs, area_km2 = len(refmap), float(refmap.manifest["area"]["area_km2"])
        tracks = int(refmap.manifest["area"]["tracks"])
    finally:
        refmap.close()
    store = _size(map_dir)
    nav = {}
    windows = {"area_us": round(window_query_us(map_dir), 1)}
    if args.encoder_file is not None and args.encoder_file.is_dir():  # the corridor map
        windows["corridor_us"] = round(window_query_us(args.encoder_file), 1)
    for name, path in () if args.skip_flights else (("on_path", on), ("off_path", off)):
        cfg = SimConfig(trajectory=TrajectoryConfig(cruise_speed_mps=5.0), seed=args.seed)
        f = simulate_flight(map_dir, work / f"flight_{name}", cfg, overwrite=True,
                            flight_path=path)  # fmt: skip
        run = nav_flight(map_dir, f, work / f"nav_{name}", overwrite=True,
                         max_frames=args.max_frames)  # fmt: skip
        m = json.loads((run / "metrics.json").read_text())
        nav[name] = {k: m.get(k) for k in ("frames", "frames_with_pose", "fixes_used",
                     "rmse_horizontal_m", "max_horizontal_error_m", "nees_mean",
                     "per_frame_ms_median", "per_frame_ms_p95")}  # fmt: skip
    print(
        json.dumps(
            {
                "ortho": str(args.ortho.name),
                "area_km2": area_km2,
                "tracks": tracks,
                "references": n_refs,
                "encoder": enc["kind"],
                "encoder_from": enc.get("encoder_from"),
                "tiles_workers": args.workers if enc.get("encoded_in_tiles") else None,
                "build_s": round(build_s, 1),
                "train_encode_calibrate_s": round(train_s, 1),
                "fit_s": round(enc["fit_s"], 1),
                "encode_s": round(enc["encode_s"], 1),
                "codes_per_s": round(enc["codes_per_s"], 1),
                "build_encode_s_per_km2": round(
                    (build_s + enc["fit_s"] + enc["encode_s"]) / area_km2, 1
                ),
                "store_bytes": store,
                "store_mb_per_km2": round(store / 1e6 / area_km2, 1),
                "window_and_codes_median": windows,
                "off_m": args.off,
                "nav": nav,
                "rmse_ratio_off_on": _ratio(nav),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
