"""Rendering speed: views per second on one core, and the whole turku grid.

Prints one JSON object. Uses ../shared/data/turku when present, else the
procedural world. Run: `.venv/bin/python bench/render.py [--views 4000]`.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import numpy as np

from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.imaging.render import Renderer
from geonav.refmap.grid import ReferenceGrid

TURKU = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "turku"


def _world() -> tuple[Path, Path, str]:
    if (TURKU / "turku_mosaic.tif").is_file():
        return TURKU / "turku_mosaic.tif", TURKU / "turku_loop.geojson", "turku"
    from geonav.world.build import write_world

    files = write_world(Path(tempfile.mkdtemp()) / "world.tif")
    return files.ortho, files.path, "procedural"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--views", type=int, default=4000, help="views per timed batch")
    ap.add_argument("--repeats", type=int, default=5, help="timed batches")
    ap.add_argument(
        "--full",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also render the whole grid once",
    )
    args = ap.parse_args()
    cv2.setNumThreads(1)
    ortho_path, path_path, name = _world()
    ortho = Orthophoto.open(ortho_path)
    grid = ReferenceGrid.along(PathPolyline.from_waypoints(read_waypoints(path_path), ortho.world))
    renderer = Renderer(ortho)
    buf = np.empty((1024, 160, 320), np.uint8)

    def render_range(lo: int, hi: int) -> None:
        for s in range(lo, hi, len(buf)):
            e = min(s + len(buf), hi)
            renderer.render_batch(grid.world_xyyaw[s:e], out=buf[: e - s])

    render_range(0, 1024)  # warm-up: first chunks, page faults
    rng = np.random.default_rng(0)
    rates = []
    for _ in range(args.repeats):
        lo = int(rng.integers(0, len(grid) - args.views))
        t0 = time.perf_counter()
        render_range(lo, lo + args.views)
        rates.append(args.views / (time.perf_counter() - t0))

    # Floor: the bare warp of one view from an already-resampled chunk.
    H, corners = renderer._level_homographies(grid.world_xyyaw[:1], None)
    level, _ = renderer._level_for(corners[0])
    M = (level.level_A_px @ H[0])[:2]
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    t0 = time.perf_counter()
    for _ in range(2000):
        cv2.warpAffine(level.gray, M, (320, 160), flags=flags)
    floor_ms = (time.perf_counter() - t0) / 2000 * 1e3

    result: dict[str, object] = {
        "bench": "render",
        "world": name,
        "threads": 1,
        "view_px": [320, 160],
        "grid_views": len(grid),
        "views_per_s_median": round(statistics.median(rates), 1),
        "views_per_s_runs": [round(r, 1) for r in rates],
        "ms_per_view_median": round(1e3 / statistics.median(rates), 4),
        "bare_warp_ms": round(floor_ms, 4),
        "overhead_ratio_vs_bare_warp": round(1e3 / statistics.median(rates) / floor_ms, 3),
    }
    if args.full:
        t0 = time.perf_counter()
        render_range(0, len(grid))
        result["full_grid_s"] = round(time.perf_counter() - t0, 2)
    ortho.close()
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
