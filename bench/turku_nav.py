"""The navigator on turku: one flight per lighting condition, online and offline, and faults.

Uses the map and flights of bench/turku_localize.py in --work (run that first: it builds the
map of the first 150 m of the real turku path, trains the `cpu` autoencoder, or with
--encoder pca PCA on edges, and simulates one 40 s flight per condition). For each flight:
`geonav nav --map` online (fixed-lag smoother) with the offline smoothing of the same pass,
beside the localizer alone (WORK/<encoder>_<condition>, windows on the truth). Then the
faults on a slower, 78 s noon flight (simulated here): a 30 s camera blackout from 15 s, 20%
wrong fixes (windows 40 m away), and a start 15 m off the path (claimed sigma 5 m). With
--monte-carlo K, K more flights over the same stations, each with its own wander, altitude
wobble and IMU noise (seeds 100, 101, ...; the conditions in turn), pooled for the
consistency test: the six flights above share one trajectory (seed 7), and along one flight
the NEES of frame k is mostly that of frame k - 1, so a flight's mean NEES is worth only its
effective number of independent frames (`geonav.evaluate.effective_sample_size`). Writes
WORK/nav/*/ and prints one JSON object; WORK/nav/report.md has the tables (WORK/nav_pca with
--encoder pca).

    .venv/bin/python bench/turku_nav.py [--work bench_out/turku] [--conditions noon,...]
        [--encoder ae|pca] [--skip-faults] [--monte-carlo K]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from geonav.evaluate import chi2_band_95, json_safe
from geonav.imaging.lighting import CONDITIONS
from replay.runs.faults import Faults
from replay.runs.nav import nav_flight
from replay.runs.report import nav_report_markdown
from replay.sim.flight import SimConfig, simulate_flight
from replay.sim.trajectory import TrajectoryConfig

ROOT = Path(__file__).resolve().parents[1]

KEYS = (
    "frames",
    "frames_with_pose",
    "rmse_horizontal_m",
    "rmse_along_m",
    "rmse_cross_m",
    "rmse_yaw_deg",
    "max_horizontal_error_m",
    "nees_mean",
    "nees_yaw_mean",
    "nees_z_mean",
    "rmse_z_m",
    "nees_band_95",
    "nees_n_effective",
    "nees_band_95_effective",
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
    p.add_argument(
        "--encoder", default="ae", choices=("ae", "pca"),
        help="the map that bench/turku_localize.py --encoder made (default: %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--heading-angles", default="", metavar="DEG,...",
        help="heading rotations (default: geonav nav's, the paper's 11)",
    )  # fmt: skip
    p.add_argument(
        "--monte-carlo", type=int, default=0, metavar="K",
        help="fly K more flights of their own seeds and pool their NEES (default 0)",
    )  # fmt: skip
    a = p.parse_args()
    map_dir = a.work / f"map_{a.encoder}"
    if not (map_dir / "manifest.json").is_file():
        raise SystemExit(f"{map_dir}: missing; run bench/turku_localize.py first")
    nav = a.work / ("nav" if a.encoder == "ae" else f"nav_{a.encoder}")
    rows = []
    out: dict[str, object] = {"conditions": {}}
    from geonav.localize.config import LocalizerConfig
    from geonav.nav.navigator_config import NavigatorConfig

    angles = tuple(float(x) for x in a.heading_angles.split(",")) if a.heading_angles else None
    loc = LocalizerConfig() if angles is None else LocalizerConfig(heading_angles_deg=angles)
    cfg = NavigatorConfig(localizer=loc)
    for cond in [c for c in a.conditions.split(",") if c]:
        flight = a.work / f"flight_{cond}"
        t0 = time.perf_counter()
        on, off = nav / f"{cond}_online", nav / f"{cond}_offline"
        nav_flight(map_dir, flight, on, offline_out=off, config=cfg, overwrite=True,
                   rrd=on / "replay.rrd" if cond == "noon" else None)  # fmt: skip
        mo, mf = _metrics(on), _metrics(off)
        loc_run = a.work / f"{a.encoder}_{cond}"
        alone = _metrics(loc_run) if (loc_run / "metrics.json").is_file() else {}
        rows += [(on.name, mo), (off.name, mf)]
        out["conditions"][cond] = {  # type: ignore[index]
            "online": {k: mo.get(k) for k in KEYS},
            "offline": {k: mf.get(k) for k in KEYS},
            "localizer_alone": {
                k: alone.get(k)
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
    if a.monte_carlo > 0:
        mc_rows, out["monte_carlo"] = _monte_carlo(map_dir, a.work, a.monte_carlo, cfg)
        rows += mc_rows
    (nav / "report.md").write_text(nav_report_markdown(rows))
    out["report"] = str(nav / "report.md")
    print(json.dumps(json_safe(out), indent=2))


def _monte_carlo(
    map_dir: Path, work: Path, k: int, cfg: object
) -> tuple[list[tuple[str, dict[str, object]]], dict[str, object]]:
    """K flights of their own seeds, online and offline; their NEES pooled."""
    rows: list[tuple[str, dict[str, object]]] = []
    runs: dict[str, list[dict[str, object]]] = {"online": [], "offline": []}
    for i in range(k):
        seed, cond = 100 + i, CONDITIONS[i % len(CONDITIONS)]
        flight = work / "mc" / f"flight_{seed}"
        if not (flight / "mav0").is_dir():
            sim = SimConfig(
                trajectory=TrajectoryConfig(start_station_m=5.0, end_station_m=145.0),
                condition=cond,
                seed=seed,
            )
            simulate_flight(map_dir, flight, sim, overwrite=True)
        on, off = work / "nav" / f"mc_{seed}_online", work / "nav" / f"mc_{seed}_offline"
        nav_flight(map_dir, flight, on, offline_out=off, config=cfg, overwrite=True)  # type: ignore[arg-type]
        for mode, run in (("online", on), ("offline", off)):
            m = _metrics(run)
            rows.append((f"mc_{seed}_{mode}", m))
            runs[mode].append(m)
    out: dict[str, object] = {"flights": k, "seeds": [100, 100 + k - 1]}
    for mode, ms in runs.items():
        frames = [int(m["frames_with_pose"]) for m in ms]  # type: ignore[call-overload]
        nees = [float(m["nees_mean"]) for m in ms]  # type: ignore[arg-type]
        n_eff = [float(m["nees_n_effective"]) for m in ms]  # type: ignore[arg-type]
        rmse = [float(m["rmse_horizontal_m"]) for m in ms]  # type: ignore[arg-type]
        nees_yaw = [float(m["nees_yaw_mean"]) for m in ms]  # type: ignore[arg-type]
        rmse_yaw = [float(m["rmse_yaw_deg"]) for m in ms]  # type: ignore[arg-type]
        nees_z = [float(m["nees_z_mean"]) for m in ms]  # type: ignore[arg-type]
        band_eff = [m["nees_band_95_effective"] for m in ms]
        w = np.asarray(frames, dtype=np.float64) / sum(frames)  # pooled over all frames
        pooled = float(w @ nees)
        lo, hi = chi2_band_95(2, sum(n_eff))
        out[mode] = {
            "nees_mean_pooled": pooled,
            "n_effective_pooled": sum(n_eff),
            "band_95_pooled": [lo, hi],
            "in_band_pooled": bool(lo <= pooled <= hi),
            "flights_in_band_effective": sum(
                bool(b[0] <= z <= b[1])  # type: ignore[index]
                for z, b in zip(nees, band_eff, strict=True)
            ),
            "rmse_horizontal_m_pooled": float(np.sqrt(w @ np.square(rmse))),
            "nees_yaw_mean_pooled": float(w @ nees_yaw),
            "rmse_yaw_deg_pooled": float(np.sqrt(w @ np.square(rmse_yaw))),
            "nees_z_mean_pooled": float(w @ nees_z),
            "nees_mean_per_flight": nees,
            "nees_yaw_mean_per_flight": nees_yaw,
            "n_effective_per_flight": n_eff,
            "rmse_horizontal_m_per_flight": rmse,
        }
    return rows, out


if __name__ == "__main__":
    main()
