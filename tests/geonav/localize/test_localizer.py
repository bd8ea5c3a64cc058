"""The kernel localizer: hand-made weights against worked-out truth, and rendered views."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from geonav.codes.encoder import PcaEncoder
from geonav.geo.ortho import write_geotiff
from geonav.geo.path import PathPolyline
from geonav.localize.fixes import (
    FixStatus,
    LocalizerFix,
    read_fixes_jsonl,
    write_fixes_jsonl,
)
from geonav.localize.localizer import (
    Localizer,
    LocalizerConfig,
    estimate_heading,
    kernel_weights,
    localize_weights,
    rotate_images,
    threshold_weights,
)
from geonav.refmap.codestore import write_codes
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from tests.conftest import textured

SPACING = 0.5


def _grid(half_along: float = 4.0, half_lat: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Reference poses of a window on a path heading east: (K, 3) poses, (K,) stations."""
    s = np.arange(-half_along, half_along + 1e-9, SPACING)
    lat = np.arange(-half_lat, half_lat + 1e-9, SPACING)
    ss, ll = np.meshgrid(s, lat, indexing="ij")
    poses = np.column_stack([ss.ravel(), ll.ravel(), np.zeros(ss.size)])
    return poses, ss.ravel().copy()


def _bump(
    poses: np.ndarray, at: tuple[float, float], sigma: float, height: float = 1.0
) -> np.ndarray:
    d2 = (poses[:, 0] - at[0]) ** 2 + (poses[:, 1] - at[1]) ** 2
    out: np.ndarray = height * np.exp(-d2 / (2 * sigma**2))
    return out


# -- the threshold, by hand ---------------------------------------------------------------------


def test_threshold_reading_by_hand() -> None:
    # max - std = 4 - sqrt(1.25) = 2.882: 1 and 2 are zeroed, 3 and 4 kept as they are.
    assert np.array_equal(threshold_weights([1.0, 2.0, 3.0, 4.0]), [0.0, 0.0, 3.0, 4.0])
    # [0, 0, 0, 1]: std = sqrt(3)/4 = 0.433, cut 0.567: only the 1 survives.
    assert np.array_equal(threshold_weights([0.0, 0.0, 0.0, 1.0]), [0.0, 0.0, 0.0, 1.0])
    # Exactly at the cut is kept: [0, 2] has std 1, cut 1; [0, 1, 2] std 0.816, cut 1.18.
    assert np.array_equal(threshold_weights([1.0, 0.0, 2.0]), [0.0, 0.0, 2.0])
    assert np.array_equal(threshold_weights([3.0, 3.0, 3.0]), [3.0, 3.0, 3.0])
    # std 2.55 > max 0.1: the cut (-2.45) keeps -5's neighbour... a negative kept weight is 0.
    assert np.array_equal(threshold_weights([0.1, -5.0, -1.0]), [0.1, 0.0, 0.0])
    with pytest.raises(ValueError, match="at least one"):
        threshold_weights([])


def test_kernel_is_the_inner_product() -> None:
    rng = np.random.default_rng(0)
    Y, y = rng.normal(size=(7, 5)), rng.normal(size=5)
    assert np.allclose(kernel_weights(Y, y), [float(np.dot(r, y)) for r in Y], atol=1e-5)
    with pytest.raises(ValueError, match="codes must be"):
        kernel_weights(Y, y[:4])


# -- hand-made weights ---------------------------------------------------------------------------


def test_one_sharp_peak_gives_its_position_and_a_small_covariance() -> None:
    poses, station = _grid()
    w = _bump(poses, (1.0, -1.5), sigma=0.4)  # centred on a grid point: symmetric kept set
    fix = localize_weights(w, poses, ref_station_m=station)
    assert fix.status is FixStatus.OK
    assert fix.world_xy == pytest.approx([1.0, -1.5], abs=1e-9)
    assert np.sqrt(np.diag(fix.cov_xy_m2)).max() < 0.5
    assert fix.cov_xy_m2 == pytest.approx(fix.cov_xy_m2.T)
    # Independent truth for P: the normalised weights' second moment about the peak.
    p = w / w.sum()
    assert fix.cov_xy_m2[0, 0] == pytest.approx(float(p @ (poses[:, 0] - 1.0) ** 2))
    assert fix.cov_xy_m2[1, 1] == pytest.approx(float(p @ (poses[:, 1] + 1.5) ** 2))
    # A broader peak off the grid: the thresholded mean interpolates between references
    # (a peak as sharp as the one above keeps one reference and snaps to it).
    off = localize_weights(_bump(poses, (1.2, -1.35), 1.0), poses, ref_station_m=station)
    assert off.status is FixStatus.OK
    assert np.abs(off.world_xy - [1.2, -1.35]).max() < 0.12


def test_along_cross_covariance_follows_the_tangent() -> None:
    poses, _ = _grid()
    w = _bump(poses, (0.0, 0.0), sigma=0.5) + _bump(poses, (0.0, 0.0), sigma=1.5, height=0.2) * (
        np.abs(poses[:, 1]) < 0.3
    )
    east = localize_weights(w, poses, tangent_yaw_rad=0.0)
    assert east.cov_along_cross_m2 == pytest.approx(east.cov_xy_m2)
    # The same weights seen from a path heading north: along = y, cross-left = -x.
    north = localize_weights(w, poses, tangent_yaw_rad=math.pi / 2)
    c = east.cov_xy_m2
    assert north.cov_along_cross_m2 == pytest.approx(
        np.array([[c[1, 1], -c[0, 1]], [-c[0, 1], c[0, 0]]])
    )
    # 30 deg: R cov R^T with R rows = (along, cross) unit vectors.
    t = math.radians(30.0)
    R = np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])
    assert localize_weights(w, poses, tangent_yaw_rad=t).cov_along_cross_m2 == pytest.approx(
        R @ c @ R.T
    )


def test_two_separated_peaks_give_a_large_covariance_and_rejection() -> None:
    poses, station = _grid()
    # A sharp peak at lateral +4.5 and a broad, lower one at -4.5 holding most of the mass:
    # the thresholded mean sits on the sharp peak and the covariance reaches across.
    w = _bump(poses, (0.0, 4.5), 0.4) + _bump(poses, (0.0, -4.5), 1.5, height=0.6)
    fix = localize_weights(w, poses, ref_station_m=station)
    assert fix.world_xy[1] > 4.0
    assert math.sqrt(fix.cov_xy_m2[1, 1]) > 5.0
    assert fix.status is FixStatus.REJECTED_SIGMA
    # Two equal sharp peaks: the mean falls between them and sigma is half their
    # separation. Bounded by the window (here 4.5 m), the paper's 5 m does not reject it;
    # a tighter limit does.
    eq = _bump(poses, (0.0, 4.5), 0.4) + _bump(poses, (0.0, -4.5), 0.4)
    fix2 = localize_weights(eq, poses, ref_station_m=station)
    assert fix2.world_xy == pytest.approx([0.0, 0.0], abs=1e-9)
    assert math.sqrt(fix2.cov_xy_m2[1, 1]) == pytest.approx(4.5, abs=0.05)
    single = localize_weights(_bump(poses, (0.0, 4.5), 0.4), poses, ref_station_m=station)
    assert fix2.cov_xy_m2[1, 1] > 50 * single.cov_xy_m2[1, 1]
    assert fix2.status is FixStatus.OK
    tight = localize_weights(eq, poses, LocalizerConfig(reject_sigma_m=3.0), ref_station_m=station)
    assert tight.status is FixStatus.REJECTED_SIGMA


def test_a_peak_at_the_window_edge_is_rejected() -> None:
    poses, station = _grid()
    base = np.full(len(poses), 0.5)
    # Lateral edge on a broad base: the covariance rule rejects it (sigma_y ~ 5.8 m).
    lat = localize_weights(base + _bump(poses, (0.0, 5.0), 0.4, 0.5), poses, ref_station_m=station)
    assert math.sqrt(lat.cov_xy_m2[1, 1]) > 5.0
    assert lat.status is FixStatus.REJECTED_SIGMA
    # Along-track edge on the same base: sigma_x = sqrt(var + 4^2) ~ 4.6 m passes the
    # paper's rule, so the explicit edge rule rejects it.
    w = base + _bump(poses, (4.0, 0.0), 0.4, 0.5)
    along = localize_weights(w, poses, ref_station_m=station)
    assert 4.0 < math.sqrt(along.cov_xy_m2[0, 0]) < 5.0
    assert along.status is FixStatus.REJECTED_EDGE
    assert localize_weights(w, poses, LocalizerConfig(reject_edge=False)).status is FixStatus.OK
    # Sharp, alone at the edge: tiny covariance, only the edge rule catches it, with or
    # without stations (then the along axis comes from the tangent).
    sharp = _bump(poses, (-4.0, 1.0), 0.4)
    assert localize_weights(sharp, poses, ref_station_m=station).status is FixStatus.REJECTED_EDGE
    assert localize_weights(sharp, poses).status is FixStatus.REJECTED_EDGE
    assert localize_weights(_bump(poses, (-3.5, 1.0), 0.4), poses).status is FixStatus.OK


def test_statuses_of_degenerate_weights() -> None:
    poses, _ = _grid()
    assert localize_weights(np.zeros(0), np.zeros((0, 3))).status is FixStatus.OFF_MAP
    w = _bump(poses, (0.0, 0.0), 0.4)
    w[3] = np.nan
    nan_fix = localize_weights(w, poses)
    assert nan_fix.status is FixStatus.DEGENERATE_COV and np.all(np.isnan(nan_fix.world_xy))
    one_hot = np.zeros(len(poses))
    one_hot[100] = 1.0  # P = 0: Cholesky fails
    assert localize_weights(one_hot, poses).status is FixStatus.DEGENERATE_COV
    assert localize_weights(-np.ones(len(poses)), poses).status is FixStatus.LOW_PEAK
    with pytest.raises(ValueError, match="weights for"):
        localize_weights(np.ones(3), poses)


# -- rendered views on a textured map -------------------------------------------------------------


@pytest.fixture(scope="module")
def kernel_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 30 m path over a textured orthophoto, grid 0.5 m out to +-2 m, PCA codes."""
    tmp = tmp_path_factory.mktemp("kmap")
    ortho = tmp / "tex.tif"
    x0, y0 = 580000.0, 6697000.0
    write_geotiff(ortho, textured(800, 1000, seed=2), "EPSG:32634", (0.15, 0, x0, 0, -0.15, y0))
    path = tmp / "path.csv"
    path.write_text(f"x,y\n{x0 + 55},{y0 - 60}\n{x0 + 85},{y0 - 60}\n")
    root = build_map(ortho, path, tmp / "map", grid_config=GridConfig(SPACING, 2.0))
    m = ReferenceMap.open(root)
    try:
        views = m.views(np.arange(len(m)))
    finally:
        m.close()
    pca = PcaEncoder.fit(views[::3], code_dim=64)
    write_codes(root, pca.save(tmp / "pca.npz"), "pca", pca.encode(views))
    return root


@pytest.fixture
def refmap(kernel_map: Path) -> Iterator[ReferenceMap]:
    m = ReferenceMap.open(kernel_map)
    yield m
    m.close()


def _centre_ncc(a: np.ndarray, b: np.ndarray) -> float:
    x, y = a[40:120, 80:240].astype(float), b[40:120, 80:240].astype(float)
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))


def test_ccw_image_rotation_undoes_a_ccw_yaw(refmap: ReferenceMap) -> None:
    # Independent of any encoder: the view at yaw beta + 3 deg, rotated +3 deg with cv2
    # (CCW on the screen), is the view at beta; rotated -3 deg it is not.
    pose = refmap.grid.world_xyyaw[15 * 9 + 4].copy()
    ref = refmap.renderer.render(pose)
    turned = refmap.renderer.render(pose + [0.0, 0.0, math.radians(3.0)])
    plus, minus = rotate_images(turned, [3.0, -3.0])
    assert _centre_ncc(plus, ref) > 0.97
    assert _centre_ncc(minus, ref) < _centre_ncc(turned, ref) < _centre_ncc(plus, ref)
    assert np.array_equal(rotate_images(turned, [0.0])[0], turned)


def test_magnifying_by_the_altitude_ratio_undoes_a_higher_view(refmap: ReferenceMap) -> None:
    # The renderer is the truth: the view from 10% higher, magnified 1.1x about the centre,
    # is the view from the map's altitude; shrunk instead, it is further from it.
    pose = refmap.grid.world_xyyaw[15 * 9 + 4].copy()
    h0 = refmap.altitude_m
    ref = refmap.renderer.render(pose)
    high = refmap.renderer.render(pose, altitude_m=1.1 * h0)
    (up,) = rotate_images(high, [0.0], scale=1.1)
    (down,) = rotate_images(high, [0.0], scale=1 / 1.1)
    assert _centre_ncc(up, ref) > 0.97
    assert _centre_ncc(down, ref) < _centre_ncc(high, ref) < _centre_ncc(up, ref)
    # Turned and lower at once: one warp undoes both.
    low_turned = refmap.renderer.render(pose + [0.0, 0.0, math.radians(2.0)], altitude_m=0.9 * h0)
    assert _centre_ncc(rotate_images(low_turned, [2.0], scale=0.9)[0], ref) > 0.97
    with pytest.raises(ValueError, match="scale"):
        rotate_images(high, [0.0], scale=0.0)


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


OFFSETS_DEG = (-4.0, -2.5, -1.3, 0.0, 0.7, 2.0, 3.0, 4.4)


@pytest.mark.parametrize(("estimator", "tol_deg"), [("parabola", 0.3), ("paper", 0.6)])
def test_heading_recovered_from_a_rotated_view(
    refmap: ReferenceMap, estimator: str, tol_deg: float
) -> None:
    i = 15 * 9 + 4  # station 7.5 m, on the path
    enc = refmap.encoder()
    beta = float(refmap.grid.world_xyyaw[i, 2])
    cfg = LocalizerConfig(heading_estimator=estimator)
    offsets = OFFSETS_DEG if estimator == "parabola" else OFFSETS_DEG[1:-1]
    for d in offsets:
        pose = refmap.grid.world_xyyaw[i] + [0.0, 0.0, math.radians(d)]
        hf = estimate_heading(enc, refmap.renderer.render(pose), refmap.codes([i])[0], beta, cfg)
        err = math.degrees(math.remainder(hf.yaw_rad - pose[2], math.tau))
        assert abs(err) < tol_deg, (d, err)
        assert hf.std_yaw_rad >= math.radians(1.0) / math.sqrt(12.0)
    # The paper's estimator moves in half steps: within half a step plus a margin (here
    # for |offset| <= 3 deg; near the end of the list it is pulled inwards, see the bench).


def test_localizer_end_to_end(refmap: ReferenceMap) -> None:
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
    # Heading off: no yaw, no heading weights.
    off = Localizer(refmap, config=LocalizerConfig(heading=False)).localize(live, 13.0)
    assert not off.has_heading and off.heading_weights.size == 0
    assert np.allclose(off.world_xy, fix.world_xy)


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
    # ... a +-16 m coarse search does, and centres the fine window on the best reference.
    fix = loc.localize(live, station_m=8.0, search_half_m=16.0)
    assert fix.status is FixStatus.OK and np.linalg.norm(fix.world_xy - c) < SPACING
    assert fix.search_window == (refmap.window(8.0, 16.0).start, refmap.window(8.0, 16.0).stop)
    lo, hi = fix.window
    st = refmap.grid.station_m[lo:hi]
    assert st.min() <= s_true <= st.max() and st.max() - st.min() <= 8.0 + 1e-9
    assert len(loc.last_weights) == hi - lo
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

    fix = Localizer(refmap, encoder=NanEncoder()).localize(live, 5.0)
    assert fix.status is FixStatus.DEGENERATE_COV and not fix.has_heading
    with pytest.raises(ValueError, match="uint8"):
        loc.localize(live[:50], 5.0)


# -- the record -----------------------------------------------------------------------------------


def _same(a: LocalizerFix, b: LocalizerFix) -> None:
    for name in LocalizerFix.__slots__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert np.array_equal(x, y, equal_nan=True) and x.dtype == y.dtype, name
        elif isinstance(x, float) and math.isnan(x):
            assert math.isnan(y), name
        else:
            assert x == y, name


def test_fix_json_round_trip(refmap: ReferenceMap, tmp_path: Path) -> None:
    fix = Localizer(refmap).localize(refmap.view(40), 5.0, t_ns=123_456_789_000)
    off = Localizer(refmap).localize(refmap.view(40), -40.0, t_ns=5)
    for f in (fix, off):
        line = json.dumps(f.to_json(), allow_nan=False)
        _same(f, LocalizerFix.from_json(json.loads(line)))
    p = write_fixes_jsonl(tmp_path / "frames.jsonl", [fix, off])
    back = list(read_fixes_jsonl(p))
    assert len(back) == 2
    _same(back[0], fix)
    _same(back[1], off)
    d = fix.to_json()
    assert d["status"] == "ok" and d["accepted"] and len(d["top_index"]) == 10
    assert {"cov_xy_m2", "heading_weights", "timings_ms", "window"} <= set(d)
    with pytest.raises(ValueError, match="newer"):
        LocalizerFix.from_json({**d, "version": 99})
    (tmp_path / "bad.jsonl").write_text('{"t_ns": 1}\n')
    with pytest.raises(ValueError, match=r"bad\.jsonl:1"):
        list(read_fixes_jsonl(tmp_path / "bad.jsonl"))


def test_fix_record_checks_its_shapes() -> None:
    kw = {
        "t_ns": 0,
        "status": FixStatus.OK,
        "world_xy": [0.0, 0.0],
        "yaw_rad": 0.0,
        "cov_xy_m2": np.eye(2),
        "std_yaw_rad": 0.1,
        "cov_along_cross_m2": np.eye(2),
        "window": (0, 1),
        "station_m": 0.0,
    }
    LocalizerFix(**kw)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="world_xy"):
        LocalizerFix(**{**kw, "world_xy": [0.0]})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="FixStatus"):
        LocalizerFix(**{**kw, "status": "ok"})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="top_index"):
        LocalizerFix(**{**kw, "top_index": [1, 2], "top_weight": [0.5]})  # type: ignore[arg-type]


def test_config_refusals() -> None:
    with pytest.raises(ValueError, match="heading_angles_deg"):
        LocalizerConfig(heading_angles_deg=(1.0,))
    with pytest.raises(ValueError, match="heading_estimator"):
        LocalizerConfig(heading_estimator="median")
    with pytest.raises(ValueError, match="heading_border"):
        LocalizerConfig(heading_border="wrap")
    assert LocalizerConfig().heading_angles_deg == tuple(float(a) for a in range(-5, 6))


def test_localizer_and_nid_do_not_import_torch() -> None:
    code = (
        "import sys, geonav.localize.localizer, geonav.localize.nid, geonav.localize.fixes\n"
        "assert 'torch' not in sys.modules and 'replay' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
