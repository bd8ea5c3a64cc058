"""The localizer alone on turku, one simulated flight per lighting condition (paper Table I/II).

Builds (or reuses, in --work) a reference map of the first 150 m of the real turku path,
trains the `cpu` autoencoder on it (or, with `--encoder pca`, PCA on edges), simulates one
flight per condition (stations 5..145 m, ADIS16448 IMU, sensor effects on), localizes every
frame with the window centred on the true station, and evaluates all runs into one report
(WORK/report.md). The NID baseline runs on every 10th frame of the noon flight. Prints one
JSON object with the metrics.

    .venv/bin/python bench/turku_localize.py [--work bench_out/turku] [--conditions noon,...]
        [--encoder ae|pca]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from geonav.evaluate import json_safe
from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.imaging.lighting import CONDITIONS
from geonav.localize.config import LocalizerConfig
from geonav.map_train import train_map
from geonav.refmap.store import ReferenceMap, build_map
from replay.runs.localize import localize_flight
from replay.runs.report import evaluate_runs
from replay.sim.flight import SimConfig, simulate_flight
from replay.sim.trajectory import TrajectoryConfig

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "turku"
KEYS = (
    "localizer_success_rate",
    "localizer_rmse_along_m",
    "localizer_rmse_cross_m",
    "localizer_rmse_yaw_deg",
    "localizer_nees_mean",
    "rmse_along_m",
    "rmse_cross_m",
    "rmse_yaw_deg",
    "max_horizontal_error_m",
    "per_frame_ms_median",
    "per_frame_ms_p95",
    "status_counts",
)


def turku_map(work: Path, length_m: float, encoder: str) -> Path:
    map_dir = work / f"map_{encoder}"
    if (map_dir / "manifest.json").is_file():
        m = ReferenceMap.open(map_dir)
        trained = m.has_codes
        m.close()
        if trained:
            return map_dir
    with Orthophoto.open(DATA / "turku_mosaic.tif") as o:
        p = PathPolyline.from_waypoints(read_waypoints(DATA / "turku_loop.geojson"), o.world)
        import numpy as np

        crs_xy = o.world.crs_from_world(p.point_at(np.linspace(0.0, length_m, 61)))
    csv = work / "path.csv"
    csv.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in crs_xy.tolist()))
    build_map(DATA / "turku_mosaic.tif", csv, map_dir, overwrite=True, progress=True)
    t0 = time.perf_counter()
    train_map(map_dir, encoder_kind=encoder, preset="cpu", progress=True)
    print(f"trained {encoder} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return map_dir


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--work", type=Path, default=Path("bench_out/turku"))
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    ap.add_argument("--encoder", default="ae", choices=("ae", "pca"))
    ap.add_argument("--length-m", type=float, default=150.0)
    ap.add_argument("--nid-every", type=int, default=10, help="0: no NID run")
    ap.add_argument(
        "--angles", default="", help="heading rotations, deg, comma-separated (default: 11)"
    )
    args = ap.parse_args()
    if not DATA.is_dir():
        print(json.dumps({"skipped": f"{DATA} not found"}))
        return 0
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    map_dir = turku_map(work, args.length_m, args.encoder)
    angles = tuple(float(a) for a in args.angles.split(",")) if args.angles else ()
    runs = []
    for cond in args.conditions.split(","):
        flight = work / f"flight_{cond}"
        if not (flight / "mav0").is_dir():
            cfg = SimConfig(
                trajectory=TrajectoryConfig(start_station_m=5.0, end_station_m=args.length_m - 5.0),
                condition=cond,
                seed=7,
            )
            simulate_flight(map_dir, flight, cfg, overwrite=True, progress=True)
        tag = f"_a{len(angles)}" if angles else ""
        run = work / f"{args.encoder}_{cond}{tag}"
        cfg = LocalizerConfig(heading_angles_deg=angles) if angles else None
        localize_flight(map_dir, flight, run, config=cfg, overwrite=True, progress=True)
        runs.append(run)
    if args.nid_every and "noon" in args.conditions.split(","):
        run = work / "nid_noon"
        localize_flight(
            map_dir,
            work / "flight_noon",
            run,
            method="nid",
            every=args.nid_every,
            overwrite=True,
            progress=True,
        )
        runs.append(run)
    metrics = evaluate_runs(runs, work)
    out = {
        "bench": "turku_localize",
        "map": str(map_dir),
        "report": str(work / "report.md"),
        "runs": {r.name: {k: m.get(k) for k in KEYS} for r, m in zip(runs, metrics, strict=True)},
    }
    json.dump(json_safe(out), sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
