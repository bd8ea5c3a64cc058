"""Best-match retrieval: the figure that says whether codes discriminate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geonav.codes.encoder import PcaEncoder
from geonav.geo.ortho import write_geotiff
from geonav.geo.path import PathPolyline
from geonav.refmap.grid import GridConfig, ReferenceGrid
from geonav.refmap.retrieval import HeldOutRetrieval, best_match, random_live_poses
from geonav.refmap.store import ReferenceMap, build_map
from tests.conftest import textured


def _straight(length_m: float = 40.0) -> tuple[PathPolyline, ReferenceGrid]:
    path = PathPolyline.from_world_xy([[0.0, 0.0], [length_m, 0.0]])
    return path, ReferenceGrid.along(path, GridConfig(0.5, 2.0))


def _position_codes(xy: np.ndarray) -> np.ndarray:
    """Codes that are a smooth, peaked function of position: a radial-basis embedding."""
    cx, cy = np.meshgrid(np.arange(-2, 43, 0.25), np.arange(-3, 3.01, 0.25))
    d2 = (xy[:, None, 0] - cx.ravel()) ** 2 + (xy[:, None, 1] - cy.ravel()) ** 2
    c = np.exp(-d2 / (2 * 0.3**2))
    return (c / np.linalg.norm(c, axis=1, keepdims=True)).astype(np.float32)


def test_live_poses_stay_in_their_ranges_and_near_the_path() -> None:
    path, _ = _straight()
    poses, s = random_live_poses(path, 500, seed=3, station_ranges_m=[(10, 12), (30, 31)])
    assert np.all(((s >= 10) & (s <= 12)) | ((s >= 30) & (s <= 31)))
    assert np.allclose(poses[:, 0], s) and np.abs(poses[:, 1]).max() <= 4.0
    assert np.abs(np.degrees(poses[:, 2])).max() < 3.0  # 0.5 deg jitter about east
    frac = np.mean(s < 20)
    assert 0.55 < frac < 0.78, frac  # drawn in proportion to length: 2/3
    again, _ = random_live_poses(path, 500, seed=3, station_ranges_m=[(10, 12), (30, 31)])
    assert np.array_equal(poses, again)
    with pytest.raises(ValueError, match="margin"):
        random_live_poses(path, 5, seed=0, station_ranges_m=[(0.0, 2.0)])


def test_best_match_finds_the_nearest_reference_with_position_codes() -> None:
    path, grid = _straight()
    poses, s = random_live_poses(path, 200, seed=0, lateral_m=1.9)
    r = best_match(_position_codes(grid.world_xyyaw[:, :2]), grid, _position_codes(poses), poses, s)
    assert r.hit_rate == 1.0 and r.errors_m.max() <= np.hypot(0.25, 0.25) + 1e-9
    # Codes that say nothing: every window returns its first reference, mostly a miss.
    flat = np.ones((len(grid), 4), np.float32) / 2
    bad = best_match(flat, grid, np.ones((200, 4), np.float32) / 2, poses, s)
    assert bad.hit_rate < 0.2 and bad.median_error_m > 2.0


def test_best_match_with_a_subset_of_references() -> None:
    path, grid = _straight()
    poses, s = random_live_poses(path, 50, seed=1, lateral_m=1.9, station_ranges_m=[(20, 22)])
    idx = np.flatnonzero(np.abs(grid.station_m - 21) <= 5.5)
    codes = _position_codes(grid.world_xyyaw[idx, :2])
    r = best_match(codes, grid, _position_codes(poses), poses, s, ref_index=idx)
    assert r.hit_rate == 1.0
    with pytest.raises(ValueError, match="not among"):
        best_match(codes[:-30], grid, _position_codes(poses), poses, s, ref_index=idx[:-30])


@pytest.fixture(scope="module")
def textured_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("ret")
    ortho = tmp / "t.tif"
    x0, y0 = 580000.0, 6697000.0
    write_geotiff(ortho, textured(800, 1100, seed=5), "EPSG:32634", (0.15, 0, x0, 0, -0.15, y0))
    path = tmp / "path.csv"
    path.write_text(f"x,y\n{x0 + 55},{y0 - 60}\n{x0 + 110},{y0 - 60}\n")
    return build_map(ortho, path, tmp / "map", grid_config=GridConfig(0.5, 2.0))


def test_held_out_retrieval_scores_a_real_encoder_above_a_blind_one(textured_map: Path) -> None:
    m = ReferenceMap.open(textured_map)
    try:
        path = PathPolyline.from_world_xy(np.asarray(m.manifest["path"]["world_xy"]))
        val_st = m.grid.station_m[(m.grid.station_m >= 20) & (m.grid.station_m < 24)]
        check = HeldOutRetrieval.build(m.grid, path, m.renderer.render_batch, val_st, n=60, seed=2)
        assert np.all((check.live_station_m >= 19.75) & (check.live_station_m <= 23.75))
        # Every window is covered, and nothing else: stations 15.75 .. 27.75.
        st = m.grid.station_m[check.ref_index]
        assert st.min() >= 15.5 and st.max() <= 28.0
        refs = m.views(check.ref_index)
        pca = PcaEncoder.fit(m.views(np.arange(len(m))[::3]), code_dim=64)
        good = check.score(pca.encode, refs)
        rng = np.random.default_rng(0)
        blind = check.score(
            lambda v: np.tile(rng.normal(size=(1, 8)).astype(np.float32), (len(v), 1)), refs
        )
    finally:
        m.close()
    assert good >= 0.9, good
    assert blind < 0.2, blind
