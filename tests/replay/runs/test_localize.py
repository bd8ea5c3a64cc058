"""`geonav localize` and `geonav eval` end to end on a small procedural world."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.localize.fixes import read_fixes_jsonl
from geonav.map_train import train_map
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import build_map
from geonav.world.build import write_world
from replay.flight.reader import Flight
from replay.sim.flight import SimConfig, simulate_flight
from replay.sim.trajectory import TrajectoryConfig
from tests.replay.runs.contract import METRIC_KEYS

GEONAV = [sys.executable, "-m", "replay.cli"]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    d = tmp_path_factory.mktemp("locworld")
    files = write_world(d / "w.tif", size_m=(260.0, 180.0), seed=3)
    with Orthophoto.open(files.ortho) as o:  # the first 70 m of the world's path
        line = PathPolyline.from_waypoints(read_waypoints(files.path), o.world)
        crs_xy = o.world.crs_from_world(line.point_at(np.linspace(0.0, 70.0, 15)))
    short = d / "path.csv"
    short.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in crs_xy.tolist()))
    m = build_map(files.ortho, short, d / "map", grid_config=GridConfig(0.5, 5.0))
    train_map(m, encoder_kind="pca", calibration_views=0)  # no NEES asserted here
    cfg = SimConfig(
        # Start inside the map: a hover on its first station is an edge peak (rejected).
        trajectory=TrajectoryConfig(duration_s=14.0, start_station_m=5.0),
        imu_preset="none",
        condition="noon",
        seed=1,
    )
    flight = simulate_flight(m, d / "flight", cfg)
    return m, flight, d


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*GEONAV, *map(str, args)], capture_output=True, text=True)


def test_localize_then_eval_writes_the_contract_files(world: tuple[Path, Path, Path]) -> None:
    m, flight, d = world
    run = d / "run_kernel"
    r = _run("localize", "--map", m, "--flight", flight, "--out", run, "-q")
    assert r.returncode == 0, r.stderr
    for name in ("frames.jsonl", "fixes.csv", "trajectory.tum", "run.json", "metrics.json"):
        assert (run / name).is_file(), name
    fixes = list(read_fixes_jsonl(run / "frames.jsonl"))
    n_frames = len(Flight.open(flight).camera_t_ns)
    assert len(fixes) == n_frames
    metrics = json.loads((run / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in metrics, key
    assert metrics["frames"] == n_frames
    # Same date, noon light, PCA codes: the paper's set-up works on this textured world.
    assert metrics["localizer_success_rate"] >= 0.8, metrics
    assert metrics["localizer_rmse_horizontal_m"] <= 1.5, metrics
    assert metrics["localizer_rmse_yaw_deg"] <= 1.5, metrics
    # The fixes file holds the accepted fixes, in the FIXES.csv columns.
    rows = (run / "fixes.csv").read_text().splitlines()
    assert rows[0].startswith("t_ns,x_m,y_m,std_x_m,std_y_m")
    assert len(rows) - 1 == sum(f.accepted for f in fixes)

    r = _run("eval", run)
    assert r.returncode == 0, r.stderr
    report = (run / "report.md").read_text()
    assert "Table I" in report and "Table II" in report and "noon" in report
    for png in ("track.png", "errors.png"):
        assert (run / png).stat().st_size > 10_000, png
    again = json.loads((run / "metrics.json").read_text())
    assert again["localizer_rmse_along_m"] == pytest.approx(metrics["localizer_rmse_along_m"])


def test_eval_of_several_runs_makes_one_table(world: tuple[Path, Path, Path]) -> None:
    m, flight, d = world
    runs = []
    for every in (3, 5):
        run = d / f"every{every}"
        r = _run("localize", "--map", m, "--flight", flight, "--out", run, "--every", every, "-q")
        assert r.returncode == 0, r.stderr
        runs.append(run)
    r = _run("eval", *runs, "--out", d / "combined")
    assert r.returncode == 0, r.stderr
    table = (d / "combined" / "report.md").read_text()
    assert "every3" in table and "every5" in table


def test_the_window_follows_a_prior_track(world: tuple[Path, Path, Path]) -> None:
    m, flight, d = world
    # A prior shifted 30 m along x: the windows miss the truth, so the errors grow.
    prior = d / "prior.tum"
    truth = Flight.open(flight).read_ground_truth()
    assert truth is not None
    lines = [
        f"{t / 1e9:.9f} {x + 30.0} {y} {z} 0 0 0 1"
        for t, (x, y, z) in zip(truth.t_ns.tolist(), truth.world_t_body.tolist(), strict=True)
    ]
    prior.write_text("\n".join(lines) + "\n")
    run = d / "prior_run"
    r = _run("localize", "--map", m, "--flight", flight, "--out", run, "--prior", prior, "-q")
    assert r.returncode == 0, r.stderr
    fixes = list(read_fixes_jsonl(run / "frames.jsonl"))
    good = json.loads((d / "run_kernel" / "metrics.json").read_text())
    shifted = json.loads((run / "metrics.json").read_text())
    assert shifted["rmse_horizontal_m"] > 3 * good["rmse_horizontal_m"]
    assert np.mean([f.accepted for f in fixes]) < good["localizer_success_rate"]


def test_bad_input_is_one_line_and_exit_2(world: tuple[Path, Path, Path], tmp_path: Path) -> None:
    m, flight, _ = world
    r = _run("eval", tmp_path)
    assert r.returncode == 2 and "run.json" in r.stderr and len(r.stderr.splitlines()) == 1
    r = _run("localize", "--map", tmp_path / "nomap", "--flight", flight, "--out", tmp_path / "o")
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1, r.stderr
    r = _run("localize", "--map", m, "--flight", flight, "--out", tmp_path / "o", "--every", "0")
    assert r.returncode == 2 and "--every" in r.stderr
    assert not (tmp_path / "o").exists()
