"""Flight folder I/O: write a long flight, re-read it lazily, report peak memory.

Prints one JSON object. The reader runs in a fresh interpreter so that its
peak RSS is its own. Run: `.venv/bin/python bench/flight_io.py [--minutes 60]`.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

READER = """
import json, resource, sys, time
from replay.flight.reader import Flight
t0 = time.perf_counter()
fl = Flight.open(sys.argv[1])
t_open = time.perf_counter() - t0
n_imu = sum(len(b) for b in fl.iter_imu())
n_frames = 0
checksum = 0
for f in fl.frames():
    n_frames += 1
    checksum += int(f.image_gray_u8[0, 0])
t_read = time.perf_counter() - t0
rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
if sys.argv[2] == "full":
    imu = fl.read_imu()
rss_full_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"open_s": t_open, "read_s": t_read, "imu_rows": n_imu, "frames": n_frames,
                  "peak_rss_mb": rss_mb, "peak_rss_after_read_imu_mb": rss_full_mb}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--minutes", type=float, default=60.0, help="flight length")
    ap.add_argument("--keep", type=Path, default=None, help="write the flight here and keep it")
    args = ap.parse_args()
    from replay.flight.format import CameraInfo, FlightWriter, ImuInfo

    root = args.keep or Path(tempfile.mkdtemp()) / "flight"
    seconds = args.minutes * 60
    rng = np.random.default_rng(0)
    cam = CameraInfo(
        rate_hz=10.0, width_px=320, height_px=160, intrinsics=(160.0, 160.0, 159.5, 79.5)
    )
    frame = np.tile(np.arange(320, dtype=np.uint8), (160, 1))
    t0 = time.perf_counter()
    with FlightWriter(root, imu=ImuInfo(rate_hz=200.0), camera=cam, overwrite=True) as w:
        for chunk in range(int(seconds)):  # one second at a time
            t = (chunk * 200 + np.arange(200, dtype=np.int64)) * 5_000_000
            w.append_imu(t, rng.normal(size=(200, 3)), rng.normal(size=(200, 3)))
            for k in range(10):
                w.add_frame(int(t[0] + k * 100_000_000 + 2_500_000), frame)
    write_s = time.perf_counter() - t0
    size_mb = sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 2**20
    res = {}
    for mode in ("lazy", "full"):
        out = subprocess.run(
            [sys.executable, "-c", READER, str(root), mode],
            capture_output=True,
            text=True,
            check=True,
        )
        res[mode] = json.loads(out.stdout)
    result = {
        "bench": "flight_io",
        "minutes": args.minutes,
        "imu_rows": res["lazy"]["imu_rows"],
        "frames": res["lazy"]["frames"],
        "folder_mb": round(size_mb, 1),
        "write_s": round(write_s, 1),
        "open_and_validate_s": round(res["lazy"]["open_s"], 1),
        "lazy_read_all_s": round(res["lazy"]["read_s"], 1),
        "peak_rss_lazy_read_mb": round(res["lazy"]["peak_rss_mb"], 1),
        "peak_rss_after_read_imu_all_at_once_mb": round(
            res["full"]["peak_rss_after_read_imu_mb"], 1
        ),
        "writer_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    if args.keep is None:
        shutil.rmtree(root.parent, ignore_errors=True)
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
