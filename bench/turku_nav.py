"""The navigator on turku: one flight per lighting condition, online and offline, and faults.

Uses the map and flights of bench/turku_localize.py in --work (run that first: it builds
the map of the first 150 m of the real turku path, trains the `cpu` autoencoder and
simulates one 40 s flight per condition). For each flight: `geonav nav --map` online
(fixed-lag smoother) with the offline smoothing of the same pass, beside the localizer
alone (WORK/ae_<condition>, windows on the truth). Then the faults on a slower, 78 s noon
flight (simulated here): a 30 s camera blackout from 15 s, 20% wrong fixes (windows 40 m
away), and a start 15 m off the path (claimed sigma 5 m). Writes WORK/nav/*/ and prints
one JSON object; WORK/nav/report.md has the tables.

    .venv/bin/python bench/turku_nav.py [--work bench_out/turku] [--conditions noon,...]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from geonav.appearance import CONDITIONS  # noqa: E402
from geonav.evaluate import json_safe  # noqa: E402
from geonav.navigator import Faults  # noqa: E402
from replay.nav_run import nav_flight  # noqa: E402
from replay.report import nav_report_markdown  # noqa: E402
from replay.sim import SimConfig, simulate_flight  # noqa: E402
from replay.sim_trajectory import TrajectoryConfig  # noqa: E402

KEYS = (
    "frames",
    "frames_with_pose",
    "rmse_horizontal_m",
    "rmse_along_m",
    "rmse_cross_m",
    "rmse_yaw_deg",
    "max_horizontal_error_m",
    "nees_mean",
    "nees_band_95",
    "localizer_success_rate",
    "localizer_rmse_horizontal_m",
    "localizer_rmse_yaw_deg",
    "localizer_nees_mean",
    "per_frame_ms_median",
    "per_frame_ms_p95",
    "faults",
)


def _metrics(run: Path) -> dict[str, object]:
    m: dict[str, object] = json.loads((run / "metrics.json").read_text())
    return m


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=ROOT / "bench_out/turku")
    p.add_argument("--conditions", default=",".join(CONDITIONS))
    p.add_argument("--skip-faults", action="store_true")
    p.add_argument("--vo", action="store_true", help="with visual odometry factors")
    a = p.parse_args()
    map_dir = a.work / "map_ae"
    if not (map_dir / "manifest.json").is_file():
        raise SystemExit(f"{map_dir}: missing; run bench/turku_localize.py first")
    nav = a.work / "nav"
    rows = []
    out: dict[str, object] = {"conditions": {}}
    from geonav.localizer import LocalizerConfig
    from geonav.navigator import NavigatorConfig

    cfg = NavigatorConfig(
        localizer=LocalizerConfig(heading_angles_deg=(-4.0, -2.0, 0.0, 2.0, 4.0)),
        visual_odometry=a.vo,
    )
    for cond in a.conditions.split(","):
        flight = a.work / f"flight_{cond}"
        t0 = time.perf_counter()
        on, off = nav / f"{cond}_online", nav / f"{cond}_offline"
        nav_flight(map_dir, flight, on, offline_out=off, config=cfg, overwrite=True,
                   rrd=on / "replay.rrd" if cond == "noon" else None)  # fmt: skip
        mo, mf = _metrics(on), _metrics(off)
        loc_run = a.work / f"ae_{cond}"
        loc = _metrics(loc_run) if (loc_run / "metrics.json").is_file() else {}
        rows += [(on.name, mo), (off.name, mf)]
        out["conditions"][cond] = {  # type: ignore[index]
            "online": {k: mo.get(k) for k in KEYS},
            "offline": {k: mf.get(k) for k in KEYS},
            "localizer_alone": {
                k: loc.get(k)
                for k in (
                    "localizer_success_rate",
                    "localizer_rmse_along_m",
                    "localizer_rmse_cross_m",
                    "localizer_rmse_yaw_deg",
                )
            },
            "wall_s": time.perf_counter() - t0,
        }
    if not a.skip_faults:
        slow = a.work / "flight_noon_slow"
        if not (slow / "mav0").is_dir():
            cfg_sim = SimConfig(
                trajectory=TrajectoryConfig(
                    cruise_speed_mps=2.0, start_station_m=5.0, end_station_m=145.0
                ),
                condition="noon",
                seed=7,
            )
            simulate_flight(map_dir, slow, cfg_sim, overwrite=True)
        faults = {
            "clean": ({}, None),
            "blackout_30s": ({"faults": Faults(blackout_start_s=15.0, blackout_s=30.0)}, None),
            "wrong_fixes_20pct": ({"faults": Faults(wrong_fix_fraction=0.2)}, None),
            "start_15m_off": ({}, 15.0),
        }
        out["faults"] = {}
        for name, (kw, offset) in faults.items():
            run = nav / f"fault_{name}"
            nav_flight(map_dir, slow, run, config=cfg, overwrite=True, start_offset_m=offset,
                       **kw)  # type: ignore[arg-type]  # fmt: skip
            m = _metrics(run)
            rows.append((run.name, m))
            out["faults"][name] = {k: m.get(k) for k in KEYS}  # type: ignore[index]
    (nav / "report.md").write_text(nav_report_markdown(rows))
    out["report"] = str(nav / "report.md")
    print(json.dumps(json_safe(out), indent=2))


if __name__ == "__main__":
    main()
