"""The kernel localizer over a map: rendered views of a textured map."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from geonav.geo.path import PathPolyline
from geonav.localize.config import LocalizerConfig
from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.localize.localizer import Localizer
from geonav.refmap.store import ReferenceMap

SPACING = 0.5  # the grid spacing of conftest.kernel_map [m]


def test_a_view_off_the_map_altitude_localizes_when_its_altitude_is_given(
    refmap: ReferenceMap,
) -> None:
    loc = Localizer(refmap, config=LocalizerConfig(heading=False))
    path = PathPolyline.from_world_xy(refmap.manifest["path"]["world_xy"])
    h = 1.15 * refmap.altitude_m
    errs = {False: [], True: []}
    for s_true, lat in ((9.25, 0.7), (12.75, -0.4), (17.25, 1.1), (20.75, 0.3)):
        c, t = path.point_at([s_true])[0], float(path.tangent_yaw_at([s_true])[0])
        pose = np.array([c[0] - math.sin(t) * lat, c[1] + math.cos(t) * lat, t])
        live = refmap.renderer.render(pose, altitude_m=h)
        for given in (False, True):
            fix = loc.localize(live, s_true, altitude_m=h if given else None)
            assert fix.scale == pytest.approx(1.15 if given else 1.0)
            assert LocalizerFix.from_json(fix.to_json()).scale == fix.scale
            errs[given].append(float(np.linalg.norm(fix.world_xy - pose[:2])))
    assert max(errs[True]) < SPACING, errs
    assert np.mean(errs[True]) < np.mean(errs[False]), errs
    # At the map's altitude the image is left as it is.
    live = refmap.renderer.render(refmap.grid.world_xyyaw[100])
    a = loc.localize(live, 10.0, altitude_m=refmap.altitude_m)
    assert a.scale == 1.0 and np.allclose(a.world_xy, loc.localize(live, 10.0).world_xy)


def test_a_view_between_references_is_found_within_one_grid_step(refmap: ReferenceMap) -> None:
    loc = Localizer(refmap)
    path = PathPolyline.from_world_xy(refmap.manifest["path"]["world_xy"])
    s_true, lat, dyaw = 12.25, 0.6, math.radians(2.3)  # between references, turned
    c, t = path.point_at([s_true])[0], float(path.tangent_yaw_at([s_true])[0])
    pose = np.array([c[0] - math.sin(t) * lat, c[1] + math.cos(t) * lat, t + dyaw])
    live = refmap.renderer.render(pose)
    fix = loc.localize(live, station_m=13.0, t_ns=42)
    assert fix.status is FixStatus.OK, fix.status
    assert np.linalg.norm(fix.world_xy - pose[:2]) < SPACING  # within one grid step
    # Off the reference's position the heading search compares a shifted image; with
    # this PCA encoder that costs about a degree (bench/localizer.py measures the RMSE).
    assert abs(math.degrees(fix.yaw_rad - pose[2])) < 1.5
    assert fix.t_ns == 42 and fix.method == "kernel"
    sl = refmap.window(13.0, 4.0)
    assert fix.window == (sl.start, sl.stop)
    assert fix.best_index == fix.top_index[0] and len(fix.top_index) == 10
    assert np.all(np.diff(fix.top_weight) <= 0)
    assert fix.heading_weights.shape == (11,)
    assert fix.tangent_yaw_rad == pytest.approx(t, abs=1e-9)
    assert set(fix.timings_ms) >= {"encode", "rotate", "kernel", "heading", "rest", "total"}
    # One batch or the paper's order (live, kernel, then rotations): the same fix.
    seq = Localizer(refmap, config=LocalizerConfig(single_batch=False)).localize(live, 13.0)
    assert np.allclose(seq.world_xy, fix.world_xy) and seq.yaw_rad == pytest.approx(fix.yaw_rad)
    assert seq.timings_ms["heading_encode"] > 0 and fix.timings_ms["heading_encode"] == 0
    # Heading off: no yaw, no heading weights, and the position of the image as given,
    # as the first pass of a heading search takes it.
    off = Localizer(refmap, config=LocalizerConfig(heading=False)).localize(live, 13.0)
    assert not off.has_heading and off.heading_weights.size == 0
    one = Localizer(refmap, config=LocalizerConfig(heading_passes=1)).localize(live, 13.0)
    assert np.allclose(off.world_xy, one.world_xy)
    assert np.linalg.norm(one.world_xy - pose[:2]) < SPACING


def test_a_fix_does_not_follow_the_error_of_its_de_rotation(refmap: ReferenceMap) -> None:
    # The same view de-rotated by a predicted heading that errs by -3..3 deg: the fix's
    # position is taken from the image turned by the heading found, so it stays put.
    path = PathPolyline.from_world_xy(refmap.manifest["path"]["world_xy"])
    spread = {}
    for passes in (1, LocalizerConfig().heading_passes):
        loc = Localizer(refmap, config=LocalizerConfig(heading_passes=passes))
        per_view = []
        for s_true, lat, dyaw_deg in ((9.25, 0.3, 0.0), (12.75, -0.4, 0.5), (17.25, 0.6, -0.5)):
            c, t = path.point_at([s_true])[0], float(path.tangent_yaw_at([s_true])[0])
            yaw = t + math.radians(dyaw_deg)
            live = refmap.renderer.render(
                np.array([c[0] - math.sin(t) * lat, c[1] + math.cos(t) * lat, yaw])
            )
            xy = np.array(
                [
                    loc.localize(live, s_true, yaw_offset_rad=math.radians(dyaw_deg + e)).world_xy
                    for e in (-3.0, -2.0, 0.0, 2.0, 3.0)
                ]
            )
            per_view.append(np.sqrt(np.mean(np.sum((xy - xy.mean(axis=0)) ** 2, axis=1))))
        spread[passes] = float(np.mean(per_view))
    assert spread[3] < 0.6 * spread[1], spread


def test_a_coarse_search_finds_a_view_far_from_the_prediction(refmap: ReferenceMap) -> None:
    loc = Localizer(refmap)
    path = PathPolyline.from_world_xy(refmap.manifest["path"]["world_xy"])
    s_true = 22.25
    c, t = path.point_at([s_true])[0], float(path.tangent_yaw_at([s_true])[0])
    live = refmap.renderer.render(np.array([c[0], c[1], t]))
    # Predicted 14 m short: the +-4 m window does not hold the truth...
    near = loc.localize(live, station_m=8.0)
    assert near.search_window is None
    assert not (near.accepted and np.linalg.norm(near.world_xy - c) < SPACING)
    # ... a +-16 m coarse search does, and centres the fine window on its fix, as a
    # prediction at the fix would: the same fix as the plain window there.
    fix = loc.localize(live, station_m=8.0, search_half_m=16.0)
    assert fix.status is FixStatus.OK and np.linalg.norm(fix.world_xy - c) < SPACING
    assert fix.search_window == (refmap.window(8.0, 16.0).start, refmap.window(8.0, 16.0).stop)
    lo, hi = fix.window
    st = refmap.grid.station_m[lo:hi]
    assert st.min() <= s_true <= st.max() and st.max() - st.min() <= 8.0 + 1e-9
    assert len(loc.last_weights) == hi - lo
    s_fix = float(path.project(fix.world_xy)[0][0])
    assert abs(0.5 * (st.min() + st.max()) - s_fix) <= SPACING
    there = loc.localize(live, station_m=s_fix)
    assert there.window == fix.window and np.allclose(there.world_xy, fix.world_xy)
    # The record keeps the search window through JSON.
    assert LocalizerFix.from_json(fix.to_json()).search_window == fix.search_window


def test_off_map_and_nan_codes(refmap: ReferenceMap) -> None:
    loc = Localizer(refmap)
    live = refmap.view(10)
    for s in (-30.0, 200.0):
        fix = loc.localize(live, s)
        assert fix.status is FixStatus.OFF_MAP and fix.window[0] == fix.window[1]
        assert np.all(np.isnan(fix.world_xy))

    class NanEncoder:
        code_dim = 64

        def encode(self, images_u8: npt.ArrayLike) -> npt.NDArray[np.float32]:
            return np.full((len(np.asarray(images_u8)), 64), np.nan, np.float32)

        def normalise(self, images_u8: npt.ArrayLike) -> npt.NDArray[np.float32]:
            return np.asarray(images_u8, np.float32)

        encode_normalised = encode

    fix = Localizer(refmap, encoder=NanEncoder()).localize(live, 5.0)
    assert fix.status is FixStatus.DEGENERATE_COV and not fix.has_heading
    with pytest.raises(ValueError, match="uint8"):
        loc.localize(live[:50], 5.0)


def test_localizer_and_nid_do_not_import_torch() -> None:
    code = (
        "import sys, geonav.localize.localizer, geonav.localize.nid, geonav.localize.fixes\n"
        "assert 'torch' not in sys.modules and 'replay' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_map_whose_views_are_all_alike_warns_and_gives_no_fix(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Stripes across the path: every station's view is the same image, so the null (the
    # best weight from references one footprint away) is 1 and nothing can beat it.
    from geonav.codes.encoder import PcaEncoder
    from geonav.geo.ortho import write_geotiff
    from geonav.refmap.codestore import write_codes
    from geonav.refmap.grid import GridConfig
    from geonav.refmap.store import build_map
    from tests.conftest import textured

    x0, y0 = 580000.0, 6697000.0
    rows = textured(800, 1000, seed=3)[:, :1]  # one column, repeated along x
    write_geotiff(tmp_path / "s.tif", np.repeat(rows, 1000, axis=1), "EPSG:32634",
                  (0.15, 0, x0, 0, -0.15, y0))  # fmt: skip
    (tmp_path / "p.csv").write_text(f"x,y\n{x0 + 55},{y0 - 60}\n{x0 + 115},{y0 - 60}\n")
    root = build_map(tmp_path / "s.tif", tmp_path / "p.csv", tmp_path / "map",
                     grid_config=GridConfig(0.5, 1.0))  # fmt: skip
    m = ReferenceMap.open(root)
    try:
        views = m.views(np.arange(len(m)))
        pca = PcaEncoder.fit(views[::3], code_dim=16)
        write_codes(root, pca.save(tmp_path / "pca.npz"), "pca", pca.encode(views))
    finally:
        m.close()
    m = ReferenceMap.open(root)
    try:
        with caplog.at_level("WARNING", logger="geonav.localize.localizer"):
            loc = Localizer(m)
        assert loc.null_peak_weight >= 1.0 - 1e-6
        assert "too alike to tell apart" in caplog.text
        fix = loc.localize(m.view(len(m) // 2), float(m.grid.station_m[len(m) // 2]))
        assert fix.status is FixStatus.LOW_PEAK
    finally:
        m.close()
