"""Cost of warping a live camera's image into the map's reference camera.

A 1280 x 720 live image (radial-tangential distortion, or equidistant), warped into the
320 x 160, 90 deg reference camera at 40 m by `geonav.imaging.live_camera`: the remap
alone (a gimbal: its maps depend on the altitude only and are kept), and the maps
computed for each frame's pose and then the remap (a fixed mount: roll and pitch change
every frame). One core (`cv2.setNumThreads(1)`, one BLAS thread). Printed as one JSON
object of medians over `--frames` frames.

Run: `.venv/bin/python bench/live_camera.py [--frames 200]`.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core: set before numpy loads its BLAS

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from geonav.imaging.camera import NadirCamera  # noqa: E402
from geonav.imaging.live_camera import LiveCamera, ReferenceWarp  # noqa: E402

REF = NadirCamera(320, 160, 90.0)
CAMERAS = {
    "radial-tangential": LiveCamera(
        1280,
        720,
        (300.0, 302.0, 641.3, 358.2),
        "radial-tangential",
        (-0.12, 0.01, 1e-3, -5e-4),
        mount="fixed",
    ),
    "equidistant": LiveCamera(
        1280,
        720,
        (350.0, 350.0, 637.0, 362.5),
        "equidistant",
        (0.05, -0.01, 2e-3, -5e-4),
        mount="fixed",
    ),
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=200, help="frames timed (default: 200)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (720, 1280), dtype=np.uint8)
    out: dict[str, object] = {"bench": "live_camera", "frames": args.frames}
    for name, cam in CAMERAS.items():
        remap_ms, maps_ms = [], []
        warp = ReferenceWarp(cam, REF)
        for i in range(args.frames):
            pitch, roll = 0.1 * np.sin(0.1 * i), 0.1 * np.cos(0.13 * i)
            t0 = time.perf_counter()
            warp(image, 40.0 + 0.01 * i, pitch, roll)  # new maps, then the remap
            t1 = time.perf_counter()
            warp(image, 40.0 + 0.01 * i, pitch, roll)  # the maps kept: the remap alone
            t2 = time.perf_counter()
            maps_ms.append(1e3 * (t1 - t0))
            remap_ms.append(1e3 * (t2 - t1))
        out[name] = {
            "remap_only_ms_median": float(np.median(remap_ms)),
            "maps_and_remap_ms_median": float(np.median(maps_ms)),
        }
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
