"""Area maps: tracks that cover a polygon, the map built over them, its null in the world."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from geonav.errors import InputError
from geonav.geo.ortho import write_geotiff
from geonav.imaging.camera import NadirCamera
from geonav.localize.fixes import FixStatus
from geonav.localize.kernel import null_quantiles
from geonav.localize.localizer import Localizer
from geonav.map_train import default_encoder, train_map
from geonav.refmap.area import long_axis_deg, read_area, serpentine
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from tests.conftest import geonav, one_line_exit_2, textured


def _inside(ring: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points inside a convex polygon (counter-clockwise ring)."""
    inside = np.ones(len(pts), bool)
    for a, b in zip(ring, np.roll(ring, -1, axis=0), strict=True):
        d, r = b - a, pts - a
        inside &= d[0] * r[:, 1] - d[1] * r[:, 0] >= 0
    return inside


def _distance_to_segments(pts: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    a, b = vertices[:-1], vertices[1:]
    d = b - a
    t = np.clip(np.einsum("nsk,sk->ns", pts[:, None] - a[None], d) / np.sum(d * d, axis=1), 0, 1)
    return np.min(np.linalg.norm(pts[:, None] - (a[None] + t[..., None] * d[None]), axis=2), axis=1)


@pytest.mark.parametrize("heading_deg", [0.0, 30.0, 115.0])
def test_the_tracks_cover_the_polygon_within_their_corridors(heading_deg: float) -> None:
    rng = np.random.default_rng(1)
    h = math.radians(heading_deg)
    R = np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]])
    # a rectangle 100 m x 37 m and a triangle, both turned to the heading
    for local in (np.array([[0, 0], [100, 0], [100, 37], [0, 37]], float),
                  np.array([[0, 0], [120, 0], [30, 60]], float)):  # fmt: skip
        ring = local @ R.T + [500.0, -200.0]
        vertices, tracks = serpentine(ring, heading_deg, 10.5, 5.0)
        assert tracks == len(vertices) // 2 and tracks >= 3
        # the tracks run along the heading, forward and back in turn
        legs = vertices[1::2] - vertices[0::2]
        along = legs @ [math.cos(h), math.sin(h)]
        assert np.allclose(np.abs(along), np.linalg.norm(legs, axis=1))
        assert np.all(np.sign(along[0::2]) == 1) and np.all(np.sign(along[1::2]) == -1)
        # every point of the polygon lies within a corridor (5 m) of a track, give or take
        # half a grid step where two corridors meet
        lo, hi = ring.min(axis=0), ring.max(axis=0)
        pts = lo + rng.random((4000, 2)) * (hi - lo)
        pts = pts[_inside(ring, pts)]
        tracks_only = np.concatenate([vertices[i : i + 2] for i in range(0, len(vertices), 2)])
        d = np.min(
            [_distance_to_segments(pts, tracks_only[i : i + 2])
             for i in range(0, len(tracks_only), 2)], axis=0,
        )  # fmt: skip
        assert d.max() <= 5.25 + 1e-6, d.max()


def test_the_long_axis_and_the_polygon_files(tmp_path: Path) -> None:
    ring = np.array([[0, 0], [10, 10], [8, 12], [-2, 2]], float)
    assert long_axis_deg(ring) == pytest.approx(45.0, abs=1.0)
    f = tmp_path / "area.geojson"
    lonlat = [[22.46, 60.40], [22.47, 60.40], [22.47, 60.401], [22.46, 60.401], [22.46, 60.40]]
    feature = {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [lonlat]}}
    f.write_text(json.dumps({"type": "FeatureCollection", "features": [feature]}))
    wp = read_area(f)
    assert wp.kind == "lonlat" and wp.coords.shape == (4, 2)  # the closing vertex dropped
    f.write_text(json.dumps({"type": "LineString", "coordinates": lonlat}))
    with pytest.raises(InputError, match="exactly one GeoJSON Polygon"):
        read_area(f)
    f.write_text(json.dumps({"type": "Polygon", "coordinates": [lonlat[:2] * 2]}))
    with pytest.raises(InputError, match="at least 3 distinct"):
        read_area(f)


def test_the_null_of_an_area_is_taken_in_the_world() -> None:
    # two tracks: the second's views repeat the first's at the same ground, far along the path
    rng = np.random.default_rng(0)
    codes = rng.normal(size=(200, 32)).astype(np.float32)
    codes = np.concatenate([codes, codes + 0.01 * rng.normal(size=codes.shape)])
    codes /= np.linalg.norm(codes, axis=1, keepdims=True)
    station = np.arange(400) * 0.5
    xy = np.column_stack([np.tile(np.arange(200) * 0.5, 2), np.zeros(400)])
    along, _ = null_quantiles(codes, station, 40.0, 0.99)
    world, _ = null_quantiles(codes, xy, 40.0, 0.99)
    assert along > 0.99  # along the path the repeat counts as other ground
    assert world < 0.8  # in the world it is the same ground
    # against a window's worth of references drawn at random, the best is a lower one
    windowed, _ = null_quantiles(codes, xy, 40.0, 0.99, per_view=20)
    assert windowed < world


def test_an_area_null_compares_a_view_with_one_window_not_scattered_references() -> None:
    # neighbours alike, as on a map: blocks of 40 consecutive references share a code
    rng = np.random.default_rng(1)
    blocks = rng.normal(size=(100, 32))
    codes = np.repeat(blocks, 40, axis=0) + 0.02 * rng.normal(size=(4000, 32))
    codes = (codes / np.linalg.norm(codes, axis=1, keepdims=True)).astype(np.float32)
    xy = np.column_stack([np.arange(4000) * 0.5, np.zeros(4000)])  # one long track
    _, windowed = null_quantiles(codes, xy, 40.0, 0.99, n=300, per_view=40)
    # a window of 40 shows one or two blocks; 40 references drawn one by one, ~40 of them
    views = rng.choice(4000, 300, replace=False)
    scattered = []
    for i in views:
        far = np.flatnonzero(np.abs(xy[:, 0] - xy[i, 0]) >= 40.0)
        scattered.append(float((codes[rng.choice(far, 40, replace=False)] @ codes[i]).max()))
    unit = blocks / np.linalg.norm(blocks, axis=1, keepdims=True)
    two = [float((unit[rng.choice(100, 2, replace=False)] @ unit[k]).max()) for k in range(100)]
    assert windowed < np.median(scattered) - 0.1
    assert abs(windowed - np.median(two)) < 0.08  # the best of two blocks


@pytest.fixture
def ortho(tmp_path: Path) -> Path:
    """A 150 m x 120 m textured UTM orthophoto."""
    f = tmp_path / "tiny.tif"
    write_geotiff(f, textured(800, 1000, seed=2), "EPSG:32634",
                  (0.15, 0, 580000.0, 0, -0.15, 6697000.0))  # fmt: skip
    return f


def test_an_area_map_is_one_grid_over_its_tracks(ortho: Path, tmp_path: Path) -> None:
    x0, y0 = 580000.0, 6697000.0
    area = tmp_path / "area.csv"
    area.write_text(f"x,y\n{x0 + 50},{y0 - 70}\n{x0 + 100},{y0 - 70}\n{x0 + 100},{y0 - 45}\n"
                    f"{x0 + 50},{y0 - 45}\n")  # fmt: skip
    res = geonav("map", "build", "--ortho", ortho, "--area", area, "--heading", "0",
                 "--lateral", "2", "--hfov", "60", "--out", tmp_path / "m")  # fmt: skip
    assert res.returncode == 0, res.stderr
    m = ReferenceMap.open(tmp_path / "m")
    try:
        assert m.is_area and m.manifest["area"]["tracks"] == 6  # 25 m across: 2 m in, 4.5 m apart
        # in the world (the tangent plane), not in UTM: within its scale error
        assert m.manifest["area"]["area_km2"] == pytest.approx(50 * 25 * 1e-6, rel=2e-3)
        yaw = m.grid.world_xyyaw[:, 2]
        assert np.allclose(yaw, 0.0)  # every view looks along the tracks
        assert np.all(m.path.tangent_yaw_at(m.grid.station_m) == 0.0)
        # every point of the area has a reference within half a grid step per axis
        crs = np.array([[x0 + 50, y0 - 70]]) + np.random.default_rng(2).random((500, 2)) * [50, 25]
        world = m.ortho.world.world_from_crs(crs)
        d = np.abs(world[:, None, :] - m.grid.world_xyyaw[None, :, :2]).max(axis=2).min(axis=1)
        assert d.max() <= 0.25 + 1e-6
        # a window around any station is one slice of the grid, on one track
        st = float(m.grid.station_m[len(m) // 2])
        w = m.window(st, 4.0)
        assert np.all(np.abs(m.grid.station_m[w] - st) <= 4.0 + 1e-9)
    finally:
        m.close()
    # one of --path and --area; a polygon file without a polygon
    one_line_exit_2(geonav("map", "build", "--ortho", ortho, "--out", tmp_path / "x"), "--area")
    bad = tmp_path / "bad.geojson"
    bad.write_text('{"type": "Point", "coordinates": [0, 0]}')
    one_line_exit_2(
        geonav("map", "build", "--ortho", ortho, "--area", bad, "--out", tmp_path / "y"),
        "bad.geojson", "Polygon",
    )  # fmt: skip


def test_build_map_refuses_a_path_and_an_area_together(ortho: Path, tmp_path: Path) -> None:
    path = tmp_path / "p.csv"
    path.write_text("x,y\n580055,6696940\n580095,6696940\n")
    with pytest.raises(InputError, match="one of them"):
        build_map(ortho, path, tmp_path / "m", area_file=path, grid_config=GridConfig())


def test_a_wide_search_of_an_area_must_beat_the_null_of_its_size(
    ortho: Path, tmp_path: Path
) -> None:
    x0, y0 = 580000.0, 6697000.0
    area = tmp_path / "area.csv"
    area.write_text(f"x,y\n{x0 + 50},{y0 - 70}\n{x0 + 80},{y0 - 70}\n{x0 + 80},{y0 - 50}\n"
                    f"{x0 + 50},{y0 - 50}\n")  # fmt: skip
    grid = GridConfig(spacing_m=0.5, lateral_m=2.0, heading_deg=0.0)
    root = build_map(ortho, None, tmp_path / "m", area_file=area, grid_config=grid,
                     camera=NadirCamera(hfov_deg=60.0))  # fmt: skip
    train_map(root, encoder_kind="pca", calibration_views=0)
    m = ReferenceMap.open(root)
    try:
        assert default_encoder(m) == "ae"  # PCA on edges only when asked, on an area map
        loc = Localizer(m)
        sizes = list(loc.search_nulls)
        mid = m.window(float(m.grid.station_m[len(m) // 2]), loc.config.window_half_m)
        window = mid.stop - mid.start  # a window's references: the first size
        assert sizes[0] == window and sizes[-1] >= len(m) and len(sizes) >= 2
        nulls = list(loc.search_nulls.values())
        assert nulls[0] >= loc.null_peak_weight and nulls == sorted(nulls)  # never lower
        assert loc.search_null(window + 1) == loc.search_nulls[sizes[1]]
        # a view of the map's own ground found by a search of the whole map
        k = len(m) // 3
        view = m.view(k)
        wide = loc.localize(view, float(m.grid.station_m[k]), search_half_m=1e4)
        assert wide.status is FixStatus.OK and wide.search_window == (0, len(m))
        assert np.hypot(*(wide.world_xy - m.grid.world_xyyaw[k, :2])) < 0.5
        # the same peak under a search null above it: refused, while a window still takes it
        loc.search_nulls = dict.fromkeys(sizes, float(wide.top_weight[0]) + 1e-6)
        assert loc.localize(view, float(m.grid.station_m[k]), search_half_m=1e4).status is (
            FixStatus.LOW_PEAK
        )
        assert loc.localize(view, float(m.grid.station_m[k])).status is FixStatus.OK
    finally:
        m.close()
