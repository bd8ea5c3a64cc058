from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from geonav.errors import InputError
from geonav.geo.path import PathPolyline
from geonav.refmap.grid import GridConfig, ReferenceGrid
from geonav.refmap.store import build_map


def test_stations_points_and_tangents() -> None:
    path = PathPolyline.from_world_xy([[0, 0], [30, 0], [30, 40], [30, 40], [0, 40]])
    assert path.length_m == pytest.approx(100.0)
    assert np.allclose(path.station_m, [0, 30, 70, 100])
    assert np.allclose(path.point_at([0, 15, 50, 85]), [[0, 0], [15, 0], [30, 20], [15, 40]])
    assert np.allclose(
        path.tangent_yaw_at([10, 30, 50, 99]), [0, math.pi / 2, math.pi / 2, math.pi]
    )
    s, lat = path.project([[10, 2], [31, 20], [5, 38]])
    assert np.allclose(s, [10, 50, 95]) and np.allclose(lat, [2, -1, 2])


def test_grid_has_42_poses_per_metre_with_left_positive_offsets() -> None:
    path = PathPolyline.from_world_xy([[0.0, 0.0], [100.0, 0.0]])
    grid = ReferenceGrid.along(path)
    assert len(grid) == 201 * 21  # stations 0, 0.5, ..., 100 m; laterals -5..5 m
    assert len(grid) / path.length_m == pytest.approx(42, rel=0.01)
    left = grid.world_xyyaw[grid.lateral_index == 10]
    assert np.allclose(left[:, 1], 5.0) and np.allclose(left[:, 2], 0.0)  # left of east is north
    s, lat = path.project(grid.world_xyyaw[:, :2])
    assert np.allclose(s, grid.station_m) and np.allclose(lat, grid.lateral_index * 0.5)


def test_window_returns_exactly_the_poses_within_4_m() -> None:
    path = PathPolyline.from_world_xy([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]])
    grid = ReferenceGrid.along(path, GridConfig(spacing_m=0.5, lateral_m=2.0))
    for s in (0.0, 3.7, 25.25, 50.0, 99.9):
        sl = grid.window(s, 4.0)
        inside = np.flatnonzero(np.abs(grid.station_m - s) <= 4.0)
        assert np.array_equal(np.arange(len(grid))[sl], inside)
    assert len(range(*grid.window(25.0).indices(len(grid)))) == 17 * 9  # 336 at 21 laterals


def test_constant_heading_and_custom_spacing() -> None:
    path = PathPolyline.from_world_xy([[0.0, 0.0], [0.0, 20.0]])
    grid = ReferenceGrid.along(path, GridConfig(spacing_m=1.0, lateral_m=3.0, heading_deg=45.0))
    assert len(grid) == 21 * 7
    assert np.allclose(grid.world_xyyaw[:, 2], math.radians(45.0))
    with pytest.raises(ValueError, match="spacing_m"):
        GridConfig(spacing_m=0.0)


def test_turku_loop_builds_about_42700_poses_all_inside(shared_data: Path, tmp_path: Path) -> None:
    turku = shared_data / "turku"
    out = build_map(turku / "turku_mosaic.tif", turku / "turku_loop.geojson", tmp_path / "map")
    manifest = json.loads((out / "manifest.json").read_text())
    n = manifest["num_references"]
    assert n == pytest.approx(42_700, rel=0.01)
    assert n / manifest["path"]["length_m"] == pytest.approx(42, rel=0.01)
    for key in ("format_version", "camera", "grid", "georeference", "ortho"):
        assert key in manifest
    assert manifest["georeference"]["epsg"] == 32634


def test_path_leaving_the_map_names_the_first_station(shared_data: Path, tmp_path: Path) -> None:
    turku = shared_data / "turku"
    # In the mosaic's UTM frame: start well inside, head east past the raster's edge.
    (tmp_path / "out.csv").write_text("x,y\n580700,6697120\n581100,6697120\n")
    with pytest.raises(InputError) as err:
        build_map(turku / "turku_mosaic.tif", tmp_path / "out.csv", tmp_path / "map")
    msg = str(err.value)
    # Raster's east edge is x = 580469.02 + 3920 * 0.15 = 581057.0; footprint half-width
    # along track is 20 m, so the first view out is near station 581037 - 580700 = 337 m.
    station = float(msg.split("station ")[1].split(" m")[0])
    assert 330.0 < station < 340.0
    assert "out.csv" in msg and "\n" not in msg
    assert not (tmp_path / "map").exists()
