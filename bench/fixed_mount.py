"""A fixed-mount 1280 x 720 camera against the map's gimballed 320 x 160 camera, navigated.

For each seed, the same simulated flight over MAP (`geonav sim flight`: its trajectory,
IMU and lighting) is rendered twice: through the map's own camera, gimballed, and through
the 1280 x 720 radial-tangential camera of `bench/tilt.py` fixed to the body (a lever arm,
roll and pitch as the airframe flies them). Both are navigated online (`geonav nav`);
with `--without-tilt` the fixed flight is also navigated without the tilt from its image
(`NavigatorConfig.tilt_from_image`), with `--without-vo` without the visual odometry
(`NavigatorConfig.vo`). Prints one JSON object: per seed and camera the
online horizontal RMSE, NEES, frames with a pose, the tilt measurements taken and the
per-frame time; and the fixed camera's RMSE over the gimbal's, per seed and pooled.

    .venv/bin/python bench/fixed_mount.py --map bench_out/turku/map_ae [--seeds 7,8,9]
        [--start-m 5 --end-m 145] [--without-tilt] [--without-vo] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tilt import fixed_camera

from geonav.evaluate import json_safe
from geonav.nav.navigator_config import NavigatorConfig
from replay.runs.nav import nav_flight
from replay.sim.flight import SimConfig, simulate_flight
from replay.sim.trajectory import TrajectoryConfig

KEYS = ("frames", "frames_with_pose", "rmse_horizontal_m", "nees_mean", "rmse_yaw_deg",
        "localizer_success_rate", "localizer_rmse_horizontal_m", "per_frame_ms_median",
        "per_frame_ms_p95")  # fmt: skip


def _tilts(run: Path) -> int:
    n = 0
    with (run / "frames.jsonl").open() as f:
        for line in f:
            n += json.loads(line).get("tilt_up_body") is not None
    return n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--map", type=Path, required=True)
    p.add_argument("--seeds", default="7,8,9")
    p.add_argument("--condition", default="noon")
    p.add_argument("--start-m", type=float, default=5.0)
    p.add_argument("--end-m", type=float, default=145.0)
    p.add_argument("--without-tilt", action="store_true")
    p.add_argument("--without-vo", action="store_true")
    p.add_argument("--work", type=Path, default=None, help="keep flights and runs here")
    a = p.parse_args()
    if not (a.map / "manifest.json").is_file():
        raise SystemExit(f"{a.map}: not a map folder (no manifest.json)")
    work = Path(tempfile.mkdtemp()) if a.work is None else a.work
    out: dict[str, object] = {"map": str(a.map), "condition": a.condition,
                              "stations_m": [a.start_m, a.end_m], "runs": {}}  # fmt: skip
    ratios = []
    for seed in [int(s) for s in a.seeds.split(",") if s]:
        cfg = SimConfig(
            trajectory=TrajectoryConfig(start_station_m=a.start_m, end_station_m=a.end_m),
            condition=a.condition,
            seed=seed,
        )
        row: dict[str, object] = {}
        cams = {"gimbal_320x160": None, "fixed_1280x720": fixed_camera()}
        for name, cam in cams.items():
            flight = work / f"flight_{seed}_{name}"
            if not (flight / "mav0").is_dir():
                simulate_flight(a.map, flight, cfg, overwrite=True, camera=cam)
            variants = [("", NavigatorConfig())]
            if cam is not None and a.without_tilt:
                variants.append(("_without_tilt", NavigatorConfig(tilt_from_image=False)))
            if cam is not None and a.without_vo:
                variants.append(("_without_vo", NavigatorConfig(vo=False)))
            for suffix, nav_cfg in variants:
                run = nav_flight(a.map, flight, work / f"run_{seed}_{name}{suffix}",
                                 config=nav_cfg, overwrite=True)  # fmt: skip
                m = json.loads((run / "metrics.json").read_text())
                row[name + suffix] = {k: m.get(k) for k in KEYS} | {"tilts": _tilts(run)}
        g, f = row["gimbal_320x160"], row["fixed_1280x720"]
        ratio = f["rmse_horizontal_m"] / g["rmse_horizontal_m"]  # type: ignore[index]
        row["fixed_over_gimbal"] = round(ratio, 3)
        ratios.append(ratio)
        out["runs"][str(seed)] = row  # type: ignore[index]
        print(json.dumps(json_safe({str(seed): row})), file=sys.stderr)
    out["fixed_over_gimbal_median"] = round(float(np.median(ratios)), 3)
    out["fixed_over_gimbal_max"] = round(float(np.max(ratios)), 3)
    print(json.dumps(json_safe(out), indent=1))


if __name__ == "__main__":
    main()
