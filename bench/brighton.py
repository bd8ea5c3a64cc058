"""Six real DJI photos localized on the orthophoto of the same place (Brighton Beach).

Real data: `../shared/data/brighton_beach/` (six DJI Phantom 3 nadir photos at 40 m,
1600 x 900 px without EXIF, their EXIF and XMP in `photo_metadata.csv`, and a
0.5 m/px orthophoto made from the same flight). Nothing here was fitted to them:

1. `geonav import photos --metadata photo_metadata.csv` (the intrinsics from the EXIF
   35 mm equivalent, no calibration file);
2. `geonav map build` along the straight line from the first photo's GPS to the last's,
   6 m longer at the start, ended where the first view would leave the orthophoto,
   with a 320 x 160 reference camera of `--hfov` degrees at 40 m, +-2 m laterally;
3. `geonav map train --encoder pca` (PCA on edges; or `ae`), with its calibration;
4. `geonav localize --prior gnss --prior-sigma 2`.

Printed as one JSON object: per photo its status, the offset of the localizer's best
match from its GPS (east, north) and of its heading from the gimbal yaw (what the image's
up direction points at, clockwise from north), the kernel's peak and the map's
threshold for it (`LocalizerConfig.null_quantile` and `null_margin`), whether the fix
was accepted or not; and the accepted photos' summary.

Run: `.venv/bin/python bench/brighton.py [--hfov 40] [--encoder pca|ae] [--input-norm unit]
[--keep DIR]`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from geonav.errors import InputError
from geonav.geo.ortho import Orthophoto
from geonav.imaging.camera import NadirCamera
from geonav.localize.fixes import read_fixes_jsonl
from geonav.localize.localizer import Localizer
from geonav.map_train import train_map
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from replay.flight.photos import import_photos, read_photo_table
from replay.runs.photos import bearing_deg, localize_photos

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "brighton_beach"
ALTITUDE_M = 40.0
LATERAL_M = 2.0
PRIOR_SIGMA_M = 2.0


def _path_csv(
    out: Path, meta: Path, ortho: Path, hfov_deg: float, lateral_m: float, lead_m: float = 6.0
) -> Path:
    """The photo line, `lead_m` longer at the start, ended where the map would leave `ortho`."""
    with meta.open() as f:
        rows = list(csv.DictReader(f))
    a = np.array([float(rows[0]["lat"]), float(rows[0]["lon"])])
    b = np.array([float(rows[-1]["lat"]), float(rows[-1]["lon"])])
    with Orthophoto.open(ortho) as o:
        ea, eb = (o.world.world_from_lonlat(p[1], p[0])[0] for p in (a, b))
    length = float(np.linalg.norm(eb - ea))
    start = a - (b - a) * lead_m / length
    for end_m in np.arange(length, 10.0, -0.5):
        end = a + (b - a) * end_m / length
        out.write_text(f"lat,lon\n{start[0]:.10f},{start[1]:.10f}\n{end[0]:.10f},{end[1]:.10f}\n")
        try:
            probe = out.parent / "probe_map"
            build_map(ortho, out, probe, ALTITUDE_M, GridConfig(0.5, lateral_m),
                      NadirCamera(320, 160, hfov_deg), overwrite=True)  # fmt: skip
            shutil.rmtree(probe)
            return out
        except InputError as e:
            if "leaves the map" not in str(e):
                raise
            continue
    raise SystemExit(f"no path along the photos fits {ortho.name} at {hfov_deg} deg")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hfov", type=float, default=40.0, help="reference camera hfov, deg")
    ap.add_argument("--encoder", choices=("pca", "ae"), default="pca")
    ap.add_argument(
        "--input-norm",
        choices=("unit", "lcn", "grad"),
        default=None,
        help="the encoder's input preprocessing (default: the encoder's, edges for pca; "
        "unit: raw pixels)",
    )
    ap.add_argument("--lateral", type=float, default=LATERAL_M, help="map's +- lateral, m")
    ap.add_argument("--prior-sigma", type=float, default=PRIOR_SIGMA_M, help="GPS sigma, m")
    ap.add_argument("--keep", type=Path, default=None, help="keep the map, flight and run here")
    args = ap.parse_args()
    if not DATA.is_dir():
        print(json.dumps({"skipped": f"real data not found at {DATA}"}))
        return 0
    work = Path(tempfile.mkdtemp()) if args.keep is None else args.keep
    work.mkdir(parents=True, exist_ok=True)
    meta, ortho = DATA / "photo_metadata.csv", DATA / "orthophoto.tif"
    flight = import_photos(DATA, work / "flight", metadata_csv=meta, overwrite=True)
    path = _path_csv(work / "path.csv", meta, ortho, args.hfov, args.lateral)
    map_dir = build_map(ortho, path, work / "map", ALTITUDE_M, GridConfig(0.5, args.lateral),
                        NadirCamera(320, 160, args.hfov), overwrite=True)  # fmt: skip
    train_map(map_dir, encoder_kind=args.encoder, input_norm=args.input_norm)
    norm = json.loads((map_dir / "manifest.json").read_text())["encoder"].get("input_norm")
    run = localize_photos(map_dir, flight, work / "run", args.prior_sigma, overwrite=True)
    with (run / "photos.csv").open() as f:
        rows = {r["file"]: r for r in csv.DictReader(f)}
    feats = json.loads((run / "photos.geojson").read_text())["features"]
    props = {p["properties"]["file"]: p["properties"] for p in feats}
    table = read_photo_table(flight)
    assert table is not None  # noqa: S101
    fixes = {f.t_ns: f for f in read_fixes_jsonl(run / "frames.jsonl")}
    refmap = ReferenceMap.open(map_dir)
    world = refmap.ortho.world
    threshold = Localizer(refmap).null_peak_weight
    length_m = float(refmap.manifest["path"]["length_m"])
    refmap.close()
    photos = []
    for k, name in enumerate(table.source_file):
        p, fix = props[name], fixes.get(int(table.t_ns[k]))
        out = {"file": name, "status": rows[name]["status"]}
        if fix is not None and "gnss_lat_deg" in p:
            gnss = world.world_from_lonlat(p["gnss_lon_deg"], p["gnss_lat_deg"])[0]
            d = np.asarray(fix.world_xy) - gnss
            turn = float(p.get("image_turn_deg", 0.0))
            yaw = bearing_deg(fix.yaw_rad + math.radians(turn)) if fix.has_heading else math.nan
            dyaw = (yaw - p["gimbal_yaw_deg"] + 180.0) % 360.0 - 180.0
            out |= {
                "best_match_offset_east_north_m": [round(float(v), 2) for v in d],
                "heading_minus_gimbal_yaw_deg": round(dyaw, 1),
                "image_turn_deg": turn,
                "view_offset_forward_left_m": [
                    round(float(p.get(f"view_offset_{a}_m", 0.0)), 2) for a in ("forward", "left")
                ],
                "peak": round(float(fix.top_weight[0]), 3),
                "accepted": fix.accepted,
            }
            if fix.accepted:
                out["std_east_north_m"] = [round(float(p["std_east_m"]), 2),
                                           round(float(p["std_north_m"]), 2)]  # fmt: skip
        photos.append(out)
    ok = [p for p in photos if p["status"] == "ok"]
    off = [math.hypot(*p["best_match_offset_east_north_m"]) for p in ok]
    result = {
        "data": "real: shared/data/brighton_beach (6 DJI FC300S photos, 0.5 m/px orthophoto)",
        "encoder": args.encoder,
        "input_norm": norm,
        "reference_camera": {"size_px": [320, 160], "hfov_deg": args.hfov,
                             "footprint_m": [round(v, 1) for v in
                                             NadirCamera(320, 160, args.hfov).footprint_m(40.0)]},
        "path_length_m": round(length_m, 1),
        "prior_sigma_m": args.prior_sigma,
        "lateral_m": args.lateral,
        "peak_threshold": round(threshold, 3),
        "photos": photos,
        "localized": f"{len(ok)} of {len(photos)}",
        "median_offset_from_gps_m": round(float(np.median(off)), 2) if off else None,
    }  # fmt: skip
    print(json.dumps(result, indent=1))
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
