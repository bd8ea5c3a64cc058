"""The fuser over a long flight of fixes: the gate's consistency per five minutes, and memory.

`replay.sim.circles`: level circles of 100 m radius at 5 m/s, a perfect IMU (``--imu-hz``,
50 by default) and 1 Hz fixes of 0.5 m with a 0.01 rad heading, fed event by event to an online
`geonav.nav.fix_stream.FixFuser` (``keyframe_dt_s`` 1 s). Per five simulated minutes: the
fixes the gate rejected, the median and p99 of its squared distances (3 dof: a
consistent gate has a median of 2.37), the worst position error, and the peak resident
memory so far (flat when nothing grows).

Usage::

    .venv/bin/python bench/long_run.py                  # one hour
    .venv/bin/python bench/long_run.py --duration-s 600
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import time

import numpy as np

from geonav.nav.config import FuseConfig
from geonav.nav.events import PositionFix
from geonav.nav.fix_stream import FixFuser
from replay.sim.circles import NOISE, circling, truth_xy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration-s", type=float, default=3600.0)
    p.add_argument("--imu-hz", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    stream = FixFuser(NOISE, FuseConfig(keyframe_dt_s=1.0), keep_graph=False)
    rows: list[tuple[float, bool, float, float]] = []
    rss: dict[int, float] = {}
    t0 = time.perf_counter()
    for e in circling(a.duration_s, a.imu_hz, a.seed):
        for kf in stream.feed(e):
            if kf.fix >= 0 and kf.state is not None:
                tx, ty = truth_xy(kf.t_ns * 1e-9)
                err = math.hypot(kf.state.pose().x() - tx, kf.state.pose().y() - ty)
                rows.append((kf.t_ns * 1e-9, kf.accepted, kf.gate_d2, err))
        if isinstance(e, PositionFix) and e.t_ns % 300_000_000_000 == 0:
            rss[int(e.t_ns * 1e-9)] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    stream.finish()
    arr = np.array(rows)
    windows = []
    for lo in range(0, int(a.duration_s), 300):
        m = (arr[:, 0] >= lo) & (arr[:, 0] < lo + 300)
        d2 = arr[m, 2][np.isfinite(arr[m, 2])]
        windows.append(
            {
                "from_s": lo,
                "fixes": int(m.sum()),
                "rejected": int((arr[m, 1] == 0).sum()),
                "gate_d2_median": float(np.median(d2)) if len(d2) else math.nan,
                "gate_d2_p99": float(np.percentile(d2, 99)) if len(d2) else math.nan,
                "max_error_m": float(arr[m, 3].max()),
                "peak_rss_mb": rss.get(lo + 300, math.nan),
            }
        )
    out = {"duration_s": a.duration_s, "imu_hz": a.imu_hz, "wall_s": time.perf_counter() - t0}
    print(json.dumps({**out, "windows": windows}, indent=2))


if __name__ == "__main__":
    main()
