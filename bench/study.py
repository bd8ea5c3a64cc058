"""Benchmark of `geonav study`: the same runs on the embedded Ray and one after another.

One map (a procedural world's first 100 m, PCA codes; built here once, or `--map`), and a
study of 24 short flights over it (6 seeds x noon, evening x two IMUs, ~32 s each),
each simulated, navigated online and offline and evaluated. The study runs twice into
fresh folders, one run after the other: in this process with no Ray (``--sequential``),
and as Ray tasks on an embedded local Ray with `--workers` workers (default: one per
core). Reported: both wall times and their ratio, each run's own wall time (median) under
each, and whether the two tables are the same (results.csv and summary.json, timings
aside; numbers to 1e-9 relative).

Run: `.venv/bin/python bench/study.py [--work bench_out/study] [--map MAP] [--seeds 6]
[--workers N]`. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import statistics
import time
from pathlib import Path
from typing import Any

from replay.study.runner import run_study
from replay.study.spec import WorldSpec
from replay.study.tasks import TIMING_KEYS, prepare_map

ROOT = Path(__file__).resolve().parents[1]
STUDY = """
[study]
name = "bench"

[world]
map = "{map}"

[sim.flight.trajectory]
cruise_speed_mps = 4.0
start_station_m = 10.0
end_station_m = 90.0

[grid.sim.flight]
seed = {seeds}
condition = ["noon", "evening"]
imu_preset = ["adis16448", "icm20602"]
"""
SKIP = {*TIMING_KEYS, "executor", "workers"}


def _rel(a: Any, b: Any) -> float:
    """The largest relative difference between two tables' values (inf: not the same)."""
    if isinstance(a, dict) and isinstance(b, dict):
        keys = (set(a) | set(b)) - SKIP
        return max((_rel(a.get(k), b.get(k)) for k in keys), default=0.0)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return math.inf
        return max((_rel(x, y) for x, y in zip(a, b, strict=True)), default=0.0)
    try:
        fa, fb = float(a), float(b)
    except (TypeError, ValueError):
        return 0.0 if a == b else math.inf
    if math.isnan(fa) and math.isnan(fb):
        return 0.0
    if fa == fb:
        return 0.0
    return abs(fa - fb) / max(abs(fa), abs(fb))


def _table(out: Path) -> tuple[list[dict[str, str]], dict[str, Any]]:
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    return rows, json.loads((out / "summary.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=ROOT / "bench_out" / "study")
    ap.add_argument("--map", type=Path, default=None, help="a map with codes (default: build)")
    ap.add_argument("--seeds", type=int, default=6, help="seeds per condition and IMU")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    map_dir = args.map
    if map_dir is None:
        made = prepare_map(WorldSpec(size_m=(300.0, 220.0), seed=3, path_m=100.0), work / "map")
        if "error" in made:
            raise SystemExit(made["error"])
        map_dir = Path(made["map"])
    map_s = time.perf_counter() - t0
    study = work / "study.toml"
    study.write_text(STUDY.format(map=map_dir.resolve(), seeds=list(range(args.seeds))))
    walls: dict[str, float] = {}
    per_run: dict[str, float] = {}
    for name, kw in (("sequential", {"sequential": True}), ("ray", {"workers": args.workers})):
        out = work / name
        if out.exists():
            shutil.rmtree(out)
        t = time.perf_counter()
        run_study(study, out, **kw)  # type: ignore[arg-type]
        walls[name] = time.perf_counter() - t
        rows, _ = _table(out)
        per_run[name] = statistics.median(float(r["wall_s"]) for r in rows)
    (rows_s, sum_s), (rows_r, sum_r) = _table(work / "sequential"), _table(work / "ray")
    diff = max(_rel(rows_s, rows_r), _rel(sum_s, sum_r))
    print(
        json.dumps(
            {
                "runs": len(rows_s),
                "failed": sum(r["status"] != "ok" for r in rows_s),
                "cores": os.cpu_count(),
                "workers": sum_r["workers"],
                "map_build_s": round(map_s, 1),
                "wall_sequential_s": round(walls["sequential"], 1),
                "wall_ray_s": round(walls["ray"], 1),
                "speedup": round(walls["sequential"] / walls["ray"], 3),
                "run_wall_median_s": {k: round(v, 2) for k, v in per_run.items()},
                "tables_equal": diff <= 1e-9,
                "tables_max_rel_diff": diff,
                "online_rmse_m": sum_s["online"]["rmse_m"],
                "offline_rmse_m": sum_s["offline"]["rmse_m"],
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
