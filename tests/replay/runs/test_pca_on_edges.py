"""`geonav map train MAP`: PCA on edges (the default on a corridor map), codes that hold
over another date.

The procedural world's epoch 1 is the same place on another date (fields cut, trees
grown, buildings added): the map is built and trained on epoch 0, the flight is rendered
from epoch 1 under noon light, and the localizer alone (window on the truth) is scored
against the simulator's ground truth.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.localize.localizer import Localizer
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from geonav.world.build import write_world
from replay.runs.localize import localize_flight
from replay.sim.flight import SimConfig, simulate_flight
from replay.sim.trajectory import TrajectoryConfig
from tests.conftest import geonav

LENGTH_M = 50.0


@pytest.fixture(scope="module")
def two_dates(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    d = tmp_path_factory.mktemp("dates")
    files = write_world(d / "w.tif", size_m=(300.0, 200.0), seed=5)
    other = write_world(d / "w1.tif", size_m=(300.0, 200.0), seed=5, epoch=1)
    with Orthophoto.open(files.ortho) as o:
        line = PathPolyline.from_waypoints(read_waypoints(files.path), o.world)
        crs_xy = o.world.crs_from_world(line.point_at(np.linspace(0.0, LENGTH_M, 11)))
    short = d / "path.csv"
    short.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in crs_xy.tolist()))
    return files.ortho, short, other.ortho


def _localize_over(m: Path, live_ortho: Path, out: Path) -> dict[str, object]:
    traj = TrajectoryConfig(cruise_speed_mps=2.0, start_station_m=6.0, end_station_m=LENGTH_M - 6.0)
    cfg = SimConfig(trajectory=traj, condition="noon", seed=4)
    flight = simulate_flight(m, out / "flight", cfg, live_ortho=live_ortho)
    run = localize_flight(m, flight, out / "run")
    metrics: dict[str, object] = json.loads((run / "metrics.json").read_text())
    return metrics


def _localize_other_date(
    two_dates: tuple[Path, Path, Path], out: Path, *train_args: str
) -> tuple[Path, dict[str, object]]:
    ortho, path, other = two_dates
    m = build_map(ortho, path, out / "map", grid_config=GridConfig(0.5, 5.0))
    res = geonav("map", "train", m, *train_args, "--calibration-views", "0", "-q")
    assert res.returncode == 0, res.stderr
    return m, _localize_over(m, other, out)


def test_the_default_fits_pca_on_edges_in_256_bytes_and_beats_raw_pixels_across_dates(
    two_dates: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    m, edges = _localize_other_date(two_dates, tmp_path / "edges")  # no --encoder
    manifest = json.loads((m / "manifest.json").read_text())
    assert manifest["encoder"]["kind"] == "pca"
    assert manifest["encoder"]["input_norm"] == "grad"
    assert manifest["encoder"]["code_dim"] == 256
    assert manifest["codes"]["dtype"] == "int8" and manifest["codes"]["bytes_per_reference"] == 256
    # Its null includes the map's ground at every heading, and the localizer's bar beats it.
    turned = manifest["encoder"]["turned_null_peaks"]
    assert 100 <= len(turned) <= 400 and all(-1.0 <= v <= 1.0 for v in turned)
    refmap = ReferenceMap.open(m)
    try:
        bar = Localizer(refmap).null_peak_weight
    finally:
        refmap.close()
    assert bar >= float(np.quantile(turned, 0.999)) - 1e-9
    _, raw = _localize_other_date(
        two_dates, tmp_path / "raw", "--encoder", "pca", "--input-norm", "unit"
    )
    # Seed 5, 80 m (2026-12-22): edges 100%, 0.20 m; raw pixels 100%, 0.27 m.
    assert float(edges["localizer_success_rate"]) >= 0.95, edges
    assert float(edges["localizer_rmse_horizontal_m"]) < 0.3, edges
    assert float(edges["localizer_rmse_horizontal_m"]) < 0.9 * float(
        raw["localizer_rmse_horizontal_m"]
    ), (edges, raw)
    # Over another place (another world under the same path) it refuses every frame.
    elsewhere = write_world(tmp_path / "elsewhere.tif", size_m=(300.0, 200.0), seed=11)
    wrong = _localize_over(m, elsewhere.ortho, tmp_path / "wrong")
    assert wrong["status_counts"] == {"low_peak": wrong["frames"]}, wrong["status_counts"]
