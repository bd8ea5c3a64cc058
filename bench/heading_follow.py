"""How much a fix follows the error of the heading its image was de-rotated by.

For each place of a kept `bench/integrity.py` run (``OUT/SET/PLACE`` with ``map_ENC``,
``flight_B`` and ``nav_ENC_B``), about 25 frames of the flight over B are localized at
the true station, de-rotated by the true heading offset plus each of -2, -1, 0, 1, 2 deg,
under the localizer settings the cross-date navigation ran with, once per number of
heading passes asked for (`LocalizerConfig.heading_passes`). Printed is one JSON object:
per place and passes, the frames localized at every offset, the slope of the fix's
heading error on the de-rotation error (0: the fix ignores it, 1: it keeps it), and the
RMS heading and position errors at each offset.

    .venv/bin/python bench/heading_follow.py bench_out/integrity_levir/levir [--passes 1,3]
        [--encoder pca] [--frames 25]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from geonav.evaluate import json_safe, truth_at
from geonav.localize.config import LocalizerConfig
from geonav.localize.fixes import FixStatus
from geonav.localize.localizer import Localizer
from geonav.refmap.store import ReferenceMap
from replay.flight.reader import Flight

OFFSETS_DEG = (-2.0, -1.0, 0.0, 1.0, 2.0)


def _place(work: Path, enc: str, passes: list[int], n_frames: int) -> dict[str, object]:
    run = json.loads((work / f"nav_{enc}_B" / "run.json").read_text())
    settings = run["config"]["localizer"]
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()}
    flight = Flight.open(work / "flight_B")
    gt = flight.read_ground_truth()
    if gt is None:
        raise SystemExit(f"{work / 'flight_B'}: no ground truth")
    frames = list(flight.frames())
    pick = frames[5 :: max(1, len(frames) // n_frames)]
    truth = truth_at(gt, np.array([f.t_ns for f in pick], dtype=np.int64))
    refmap = ReferenceMap.open(work / f"map_{enc}")
    out: dict[str, object] = {}
    try:
        for p in passes:
            loc = Localizer(refmap, config=LocalizerConfig(**(given | {"heading_passes": p})))
            if loc.path is None:
                raise SystemExit(f"{work / f'map_{enc}'}: the map stores no path")
            yaw_err = np.full((len(pick), len(OFFSETS_DEG)), np.nan)
            pos_err = np.full_like(yaw_err, np.nan)
            for i, f in enumerate(pick):
                xy, yaw = truth.world_xy[i], float(truth.yaw[i])
                station = float(loc.path.project(xy)[0][0])
                tangent = float(loc.path.tangent_yaw_at(station)[0])
                for j, d in enumerate(OFFSETS_DEG):
                    fix = loc.localize(f.image_gray_u8, station, f.t_ns, None,
                                       yaw - tangent + math.radians(d))  # fmt: skip
                    if fix.status is not FixStatus.OK:
                        continue
                    e = math.atan2(math.sin(fix.yaw_rad - yaw), math.cos(fix.yaw_rad - yaw))
                    yaw_err[i, j] = math.degrees(e)
                    pos_err[i, j] = float(np.linalg.norm(fix.world_xy - xy))
            ok = np.all(np.isfinite(yaw_err), axis=1)
            d = np.array(OFFSETS_DEG)
            rel = yaw_err[ok] - yaw_err[ok][:, [OFFSETS_DEG.index(0.0)]]
            slope = float(np.sum(rel * d) / (ok.sum() * np.sum(d**2))) if ok.any() else math.nan
            out[str(p)] = {
                "frames": int(ok.sum()),
                "slope": round(slope, 3),
                "rms_yaw_deg": np.sqrt(np.nanmean(yaw_err**2, axis=0)).round(3).tolist(),
                "rms_position_m": np.sqrt(np.nanmean(pos_err**2, axis=0)).round(3).tolist(),
            }
    finally:
        refmap.close()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("set_dir", type=Path, help="OUT/SET of a kept bench/integrity.py run")
    p.add_argument("--passes", default="1,3", help="heading passes to compare (default 1,3)")
    p.add_argument("--encoder", default="pca", help="the run's encoder (default pca)")
    p.add_argument("--frames", type=int, default=25, help="frames per place (default 25)")
    a = p.parse_args()
    places = sorted(d for d in a.set_dir.iterdir() if (d / f"nav_{a.encoder}_B").is_dir())
    if not places:
        raise SystemExit(f"{a.set_dir}: no kept places (run bench/integrity.py with --keep)")
    passes = [int(s) for s in a.passes.split(",") if s]
    out: dict[str, object] = {"set": str(a.set_dir), "offsets_deg": list(OFFSETS_DEG)}
    for d in places:
        out[d.name] = _place(d, a.encoder, passes, a.frames)
        print(json.dumps({d.name: out[d.name]}), file=sys.stderr)
    print(json.dumps(json_safe(out), indent=1))


if __name__ == "__main__":
    main()
