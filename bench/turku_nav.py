"""The navigator on turku: one flight per lighting condition, online and offline, and faults.

Uses the map of bench/turku_localize.py in --work (run that first: it builds the map of the
first 150 m of the real turku path and trains the `cpu` autoencoder, or with --encoder pca
PCA on edges). Everything here runs as studies (`geonav study`, `replay.study`: one Ray task
per flight on an embedded local Ray, or --sequential), whose files are written to
WORK/<nav>/studies/:

- ``conditions``: one 40 s flight per condition (seed 7, the flights of
  bench/turku_localize.py), `geonav nav --map` online (fixed-lag smoother) with the offline
  smoothing of the same pass, beside the localizer alone (WORK/<encoder>_<condition>,
  windows on the truth);
- ``faults``: a slower, 78 s noon flight, online: clean, a 30 s camera blackout from 15 s,
  20% wrong fixes (windows 40 m away), and a start 15 m off the path (claimed sigma 5 m);
- ``monte_carlo`` (with --monte-carlo K): K more flights over the same stations, each with
  its own wander, altitude wobble and IMU noise (seeds 100, 101, ... zipped with the
  conditions in turn), pooled for the consistency test: the six flights above share one
  trajectory (seed 7), and along one flight the NEES of frame k is mostly that of frame
  k - 1, so a flight's mean NEES is worth only its effective number of independent frames
  (`geonav.evaluate.effective_sample_size`).

Writes WORK/nav/<study>/ (WORK/nav_pca with --encoder pca) and prints one JSON object;
WORK/nav/report.md has the tables.

    .venv/bin/python bench/turku_nav.py [--work bench_out/turku] [--conditions noon,...]
        [--encoder ae|pca] [--skip-faults] [--monte-carlo K] [--sequential]
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from geonav.evaluate import chi2_band_95, json_safe
from geonav.imaging.lighting import CONDITIONS
from replay.runs.report import nav_report_markdown
from replay.study.runner import run_dir, run_study
from replay.study.spec import read_study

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


STUDY_HEAD = """
[study]
name = "{name}"
modes = {modes}

[world]
map = "{map}"
{localizer}
[sim.flight.trajectory]
start_station_m = 5.0
end_station_m = 145.0
{speed}"""

FAULTS = """
[sim.flight]
seed = 7
condition = "noon"

[variants.clean]
[variants.blackout_30s.nav.faults]
blackout_start_s = 15.0
blackout_s = 30.0
[variants.wrong_fixes_20pct.nav.faults]
wrong_fix_fraction = 0.2
[variants.start_15m_off.nav]
start_offset_m = 15.0
"""


def _study_file(
    folder: Path,
    name: str,
    map_dir: Path,
    tail: str,
    angles: str,
    modes: tuple[str, ...] = ("online", "offline"),
    speed: str = "",
) -> Path:
    localizer = ""
    if angles:
        localizer = f"\n[nav.navigator.localizer]\nheading_angles_deg = [{angles}]\n"
    text = STUDY_HEAD.format(name=name, modes=json.dumps(list(modes)), map=map_dir.resolve(),
                             localizer=localizer, speed=speed) + tail  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.toml").write_text(text)
    return folder / f"{name}.toml"


def _run(study_file: Path, out: Path, sequential: bool) -> list[tuple[Any, dict[str, Any]]]:
    """Run a study afresh into `out`; (run, its result) in the grid's order."""
    if out.exists():
        shutil.rmtree(out)
    run_study(study_file, out, sequential=sequential)
    study = read_study(study_file)
    results = []
    for run in study.runs:
        result = json.loads((run_dir(out, run) / "result.json").read_text())
        if result["status"] != "ok":
            raise SystemExit(f"{run_dir(out, run)}: {result['error']}")
        results.append((run, result))
    return results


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
    p.add_argument("--sequential", action="store_true", help="no Ray: one run after another")
    a = p.parse_args()
    map_dir = a.work / f"map_{a.encoder}"
    if not (map_dir / "manifest.json").is_file():
        raise SystemExit(f"{map_dir}: missing; run bench/turku_localize.py first")
    nav = a.work / ("nav" if a.encoder == "ae" else f"nav_{a.encoder}")
    studies = nav / "studies"
    rows: list[tuple[str, dict[str, Any]]] = []
    out: dict[str, Any] = {"conditions": {}}
    conditions = [c for c in a.conditions.split(",") if c]
    tail = f"\n[sim.flight]\nseed = 7\n\n[grid.sim.flight]\ncondition = {json.dumps(conditions)}\n"
    f = _study_file(studies, "conditions", map_dir, tail, a.heading_angles)
    for run, result in _run(f, nav / "conditions", a.sequential):
        cond = run.values["sim.flight.condition"]
        mo, mf = result["metrics"]["online"], result["metrics"]["offline"]
        loc_run = a.work / f"{a.encoder}_{cond}"
        alone = _metrics(loc_run) if (loc_run / "metrics.json").is_file() else {}
        rows += [(f"{cond}_online", mo), (f"{cond}_offline", mf)]
        out["conditions"][cond] = {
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
            "wall_s": result["wall_s"],
        }
    if not a.skip_faults:
        f = _study_file(studies, "faults", map_dir, FAULTS, a.heading_angles, ("online",),
                        "cruise_speed_mps = 2.0\n")  # fmt: skip
        out["faults"] = {}
        for run, result in _run(f, nav / "faults", a.sequential):
            name, m = run.values["variant"], result["metrics"]["online"]
            rows.append((f"fault_{name}", m))
            out["faults"][name] = {k: m.get(k) for k in KEYS}
    if a.monte_carlo > 0:
        k = a.monte_carlo
        seeds = list(range(100, 100 + k))
        conds = [CONDITIONS[i % len(CONDITIONS)] for i in range(k)]
        tail = f"\n[zip.sim.flight]\nseed = {seeds}\ncondition = {json.dumps(conds)}\n"
        f = _study_file(studies, "monte_carlo", map_dir, tail, a.heading_angles)
        mc = _run(f, nav / "monte_carlo", a.sequential)
        mc_rows, out["monte_carlo"] = _monte_carlo(mc)
        rows += mc_rows
    (nav / "report.md").write_text(nav_report_markdown(rows))
    out["report"] = str(nav / "report.md")
    print(json.dumps(json_safe(out), indent=2))


def _metrics(run: Path) -> dict[str, Any]:
    m: dict[str, Any] = json.loads((run / "metrics.json").read_text())
    return m


def _monte_carlo(
    results: list[tuple[Any, dict[str, Any]]],
) -> tuple[list[tuple[str, dict[str, Any]]], dict[str, Any]]:
    """The Monte Carlo flights, online and offline; their NEES pooled."""
    rows: list[tuple[str, dict[str, Any]]] = []
    runs: dict[str, list[dict[str, Any]]] = {"online": [], "offline": []}
    seeds = []
    for run, result in results:
        seed = run.values["sim.flight.seed"]
        seeds.append(seed)
        for mode in ("online", "offline"):
            m = result["metrics"][mode]
            rows.append((f"mc_{seed}_{mode}", m))
            runs[mode].append(m)
    out: dict[str, Any] = {"flights": len(results), "seeds": [min(seeds), max(seeds)]}
    for mode, ms in runs.items():
        frames = [int(m["frames_with_pose"]) for m in ms]
        nees = [float(m["nees_mean"]) for m in ms]
        n_eff = [float(m["nees_n_effective"]) for m in ms]
        rmse = [float(m["rmse_horizontal_m"]) for m in ms]
        nees_yaw = [float(m["nees_yaw_mean"]) for m in ms]
        rmse_yaw = [float(m["rmse_yaw_deg"]) for m in ms]
        nees_z = [float(m["nees_z_mean"]) for m in ms]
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
                bool(b[0] <= z <= b[1]) for z, b in zip(nees, band_eff, strict=True)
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
