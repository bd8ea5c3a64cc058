"""A flight over the wrong map: another place's imagery under a map's path, navigated online.

The live views come from another procedural world (`geonav.world.build.write_world`, seed
11 unless told otherwise) rendered along the map's path (`replay.sim.flight.simulate_flight`
with `live_ortho`); the navigator starts from a given pose (the truth's first position
moved by (1, -1) m, sigma 2 m, its heading by 1.7 deg, sigma 3 deg). An honest navigator
takes none of the fixes, says it is coasting or lost, and its IMU-only covariance covers
its error. Printed is one JSON object with the run's metrics (RMSE, NEES and its band,
3-sigma coverage, fixes used, the status counts).

Run `.venv/bin/python bench/wrong_map.py --map DEMO/map [--out DIR] [--seed N]` after
`make demo` (`DEMO` = `demo_out`); about 3 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from geonav.evaluate import truth_at
from geonav.nav.navigator_config import NavigatorConfig, StartPose
from geonav.refmap.store import ReferenceMap
from geonav.world.build import write_world
from replay.flight.reader import Flight
from replay.runs.nav import nav_flight
from replay.sim.flight import SimConfig, simulate_flight

KEYS = (
    "frames",
    "frames_with_pose",
    "fixes_used",
    "localizer_success_rate",
    "rmse_horizontal_m",
    "max_horizontal_error_m",
    "nees_mean",
    "nees_band_95_effective",
    "coverage_3sigma",
    "status_frames",
    "status_time_s",
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", type=Path, required=True, help="a trained map (geonav map train)")
    ap.add_argument("--out", type=Path, default=Path("bench_out/wrong_map"), help="work folder")
    ap.add_argument("--seed", type=int, default=11, help="seed of the other world")
    ap.add_argument("--no-vo", action="store_true", help="without the visual odometry")
    args = ap.parse_args(argv)
    m = ReferenceMap.open(args.map)
    try:
        o = m.ortho
        size_m = (float(round(o.width_px * o.gsd_m)), float(round(o.height_px * o.gsd_m)))
    finally:
        m.close()
    args.out.mkdir(parents=True, exist_ok=True)
    other = write_world(args.out / "other.tif", size_m=size_m, seed=args.seed)
    flight = simulate_flight(
        args.map, args.out / "flight", SimConfig(condition="noon", seed=0),
        live_ortho=other.ortho, overwrite=True,
    )  # fmt: skip
    gt = Flight.open(flight).read_ground_truth()
    assert gt is not None  # noqa: S101
    tr = truth_at(gt, gt.t_ns[:1])
    x, y = (float(v) for v in tr.world_xy[0])
    start = StartPose((x + 1.0, y - 1.0), 2.0, float(tr.yaw[0]) + 0.03, math.radians(3.0))
    cfg = NavigatorConfig(vo=not args.no_vo)
    run = nav_flight(args.map, flight, args.out / "run", config=cfg, start=start, overwrite=True)
    metrics = json.loads((run / "metrics.json").read_text())
    json.dump({k: metrics.get(k) for k in KEYS}, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
