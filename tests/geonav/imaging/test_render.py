"""Rendered pixels land where the pinhole model says they must."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import pyproj
import pytest

from geonav.geo.frames import RasterGeoref
from geonav.geo.ortho import Orthophoto, write_geotiff
from geonav.imaging.augment import tilt_homography
from geonav.imaging.camera import NadirCamera, apply_h
from geonav.imaging.lighting import condition_lighting
from geonav.imaging.render import Renderer

GSD = 0.15
SIZE_PX = 1500  # 225 m square
MARKERS_WORLD = np.array(
    [(x, y) for x in np.arange(-48.0, 49.0, 12.0) for y in np.arange(-48.0, 49.0, 12.0)]
)
SIGMA_PX = 3.0  # marker blob std on the orthophoto, 0.45 m


def project_ground(
    cam: NadirCamera,
    world_xy: npt.ArrayLike,
    world_t_body: npt.ArrayLike,
    yaw: float,
    pitch: float = 0.0,
    roll: float = 0.0,
) -> np.ndarray:
    """Pixel (u, v) of ground points (x, y, 0), (N, 2) -> (N, 2): the pinhole model's truth."""
    return apply_h(cam.view_H_ground(world_t_body, yaw, pitch, roll), world_xy)


def extent_world(georef: RasterGeoref) -> np.ndarray:
    """World coordinates of a raster's four outer corners (pixel edges), (4, 2): TL, TR, BR, BL."""
    w, h = georef.width_px, georef.height_px
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    return georef.world_from_px(corners)


def _blobs(shape: tuple[int, int], centres_px: np.ndarray) -> np.ndarray:
    img = np.full(shape, 40.0, np.float32)
    vv, uu = np.mgrid[0 : shape[0], 0 : shape[1]]
    for u, v in centres_px:
        r0, r1 = int(v) - 15, int(v) + 16
        c0, c1 = int(u) - 15, int(u) + 16
        du, dv = uu[r0:r1, c0:c1] - u, vv[r0:r1, c0:c1] - v
        img[r0:r1, c0:c1] += 200.0 * np.exp(-(du**2 + dv**2) / (2 * SIGMA_PX**2))
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def utm_markers(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A UTM GeoTIFF with bright blobs at MARKERS_WORLD (world = ENU at the raster centre)."""
    path = tmp_path_factory.mktemp("ortho") / "markers.tif"
    x0, y0 = 580500.0, 6697300.0  # top-left corner, UTM 34N (1.3 deg meridian convergence)
    gdal = (GSD, 0.0, x0, 0.0, -GSD, y0)
    write_geotiff(path, np.zeros((SIZE_PX, SIZE_PX, 3), np.uint8), "EPSG:32634", gdal)
    with Orthophoto.open(path) as probe:  # the world frame it will get: ENU at its centre
        centres = probe.georef.px_from_world(MARKERS_WORLD)
    grey = _blobs((SIZE_PX, SIZE_PX), centres)
    write_geotiff(path, np.repeat(grey[..., None], 3, axis=2), "EPSG:32634", gdal)
    return path


@pytest.fixture(scope="module")
def local_markers(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A PNG with a world file in a local metric frame; marker pixels worked out by hand."""
    folder = tmp_path_factory.mktemp("local")
    # World file: A, D, B, E, C, F; C, F = centre of the top-left pixel. 0.15 m pixels.
    c, f = -112.5 + GSD / 2, 112.5 - GSD / 2
    (folder / "markers.pgw").write_text(f"{GSD}\n0\n0\n{-GSD}\n{c}\n{f}\n")
    centres = np.column_stack([(MARKERS_WORLD[:, 0] - c) / GSD, (f - MARKERS_WORLD[:, 1]) / GSD])
    cv2.imwrite(str(folder / "markers.png"), _blobs((SIZE_PX, SIZE_PX), centres))
    return folder / "markers.png"


def _centroid(view: np.ndarray, uv: np.ndarray, r: int = 6) -> np.ndarray:
    u0, v0 = round(uv[0]), round(uv[1])
    patch = view[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1].astype(np.float64)
    w = np.clip(patch - np.median(view), 0, None)
    vv, uu = np.mgrid[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1]
    return np.array([(w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()])


POSES = [  # x, y [m], yaw [deg], altitude [m]
    (0.0, 0.0, 0.0, 40.0),
    (3.3, -5.1, 30.0, 40.0),
    (-6.8, 4.4, -135.0, 35.0),
    (9.0, 2.0, 90.0, 60.0),
    (-2.0, -9.0, 171.0, 25.0),
]


@pytest.mark.parametrize("which", ["utm", "local"])
@pytest.mark.parametrize("pose", POSES)
def test_markers_land_where_the_pinhole_model_puts_them(
    which: str, pose: tuple[float, float, float, float], utm_markers: Path, local_markers: Path
) -> None:
    x, y, yaw_deg, alt = pose
    cam = NadirCamera()
    with Orthophoto.open(utm_markers if which == "utm" else local_markers) as ortho:
        view = Renderer(ortho, cam, alt).render((x, y, math.radians(yaw_deg)))
    expected = project_ground(cam, MARKERS_WORLD, (x, y, alt), math.radians(yaw_deg))
    inside = (
        (expected[:, 0] > 8)
        & (expected[:, 0] < 311)
        & (expected[:, 1] > 8)
        & (expected[:, 1] < 151)
    )
    assert inside.sum() >= 4
    errors = [np.linalg.norm(_centroid(view, uv) - uv) for uv in expected[inside]]
    assert max(errors) < 0.5, f"max marker error {max(errors):.3f} px"


def test_yaw_sign_and_image_up_on_the_rendered_image(local_markers: Path) -> None:
    # Standing 12 m west of the marker at (0, 0) and facing east (yaw 0), the marker
    # is 12 m ahead: up the image. Facing north (yaw +90 deg, CCW), it is on the right.
    cam = NadirCamera()
    with Orthophoto.open(local_markers) as ortho:
        r = Renderer(ortho, cam, 40.0)
        east = r.render((-12.0, 0.0, 0.0))
        north = r.render((-12.0, 0.0, math.pi / 2))
    c_east = _centroid(east, np.array([159.5, 79.5 - 48.0]))
    assert np.allclose(c_east, [159.5, 31.5], atol=0.5)
    c_north = _centroid(north, np.array([159.5 + 48.0, 79.5]))
    assert np.allclose(c_north, [207.5, 79.5], atol=0.5)


def test_area_resampling_does_not_alias(tmp_path: Path) -> None:
    # A 1-px checkerboard at 0.15 m seen at 0.25 m/px must average to flat grey, not moire.
    board = ((np.indices((800, 800)).sum(axis=0) % 2) * 255).astype(np.uint8)
    (tmp_path / "board.pgw").write_text("0.15\n0\n0\n-0.15\n0.075\n-0.075\n")
    cv2.imwrite(str(tmp_path / "board.png"), board)
    with Orthophoto.open(tmp_path / "board.png") as ortho:
        view = Renderer(ortho, NadirCamera(), 40.0).render((60.0, -60.0, 0.3))
    assert abs(float(view.mean()) - 127.5) < 3
    assert float(view.std()) < 12


def test_batch_equals_single_and_cache_is_bounded(utm_markers: Path) -> None:
    poses = np.array([[0.0, 0.0, 0.1], [30.0, 10.0, 2.0], [-30.0, -20.0, -1.0]])
    with Orthophoto.open(utm_markers) as ortho:
        r = Renderer(ortho, NadirCamera(), 40.0, chunk_px=256, cache_chunks=2)
        batch = r.render_batch(poses)
        singles = np.stack([r.render(p) for p in poses])
        assert len(r._cache) <= 2
    assert np.array_equal(batch, singles)


def test_views_read_windows_not_the_whole_raster(utm_markers: Path) -> None:
    with Orthophoto.open(utm_markers) as ortho:
        sizes: list[int] = []
        real_read = ortho._ds.read

        def spy(*args: object, **kwargs: object) -> np.ndarray:
            win = kwargs["window"]
            sizes.append(int(win.width * win.height))  # type: ignore[attr-defined]
            return real_read(*args, **kwargs)  # type: ignore[no-any-return]

        ortho._ds.read = spy
        Renderer(ortho, NadirCamera(), 40.0, chunk_px=256).render((0.0, 0.0, 0.0))
    assert sizes and max(sizes) < SIZE_PX * SIZE_PX / 2


def test_tilted_view_moves_the_centre_marker(local_markers: Path) -> None:
    cam = NadirCamera()
    pitch = math.radians(3.0)
    with Orthophoto.open(local_markers) as ortho:
        view = Renderer(ortho, cam, 40.0).render((0.0, 0.0, 0.0), pitch=pitch)
    expected = project_ground(cam, [[0.0, 0.0]], (0.0, 0.0, 40.0), 0.0, pitch=pitch)[0]
    # Pitch about body y (FLU) by +3 deg tilts the optical axis: the marker leaves the centre.
    assert abs(expected[1] - 79.5) > 5
    assert np.linalg.norm(_centroid(view, expected) - expected) < 0.5


def test_nodata_is_masked_in_views(shared_data: Path) -> None:
    import rasterio

    path = shared_data / "geotiff" / "pix4d_alpha_nodata.tif"
    with rasterio.open(path) as ds:
        alpha = ds.read(4)
    with Orthophoto.open(path) as ortho:
        cam = NadirCamera(160, 80)
        r = Renderer(ortho, cam, 40.0)
        # Corners of the raster: each footprint straddles nodata or the raster edge.
        fracs = []
        for corner in extent_world(ortho.georef):
            pose = (*(0.8 * corner), 0.4)
            view, valid = r.render_masked(pose)
            assert np.all(view[~valid] == 0)
            # Where each view pixel lands on the raster, from the pinhole model.
            vv, uu = np.mgrid[0:80, 0:160]
            ground = cam.ground_of_px(
                np.column_stack([uu.ravel(), vv.ravel()]), (pose[0], pose[1], 40.0), pose[2]
            )
            px = np.rint(ortho.georef.px_from_world(ground)).astype(int)
            on = (
                (px[:, 0] >= 0)
                & (px[:, 0] < alpha.shape[1])
                & (px[:, 1] >= 0)
                & (px[:, 1] < alpha.shape[0])
            )
            truth = np.zeros(len(px), bool)
            truth[on] = alpha[px[on, 1], px[on, 0]] > 0
            agree = (truth == valid.ravel()).mean()
            assert agree > 0.97, f"mask agrees on {agree:.3f} of pixels"
            fracs.append(valid.mean())
    assert min(fracs) < 0.95  # some views really did see nodata


def test_lighting_changes_views_deterministically(tmp_path: Path) -> None:
    rgb = np.full((600, 600, 3), 150, np.uint8)
    height = np.zeros((600, 600), np.float32)
    height[250:350, 250:350] = 12.0  # a 15 m block, 12 m tall, at the centre
    gdal = (GSD, 0.0, 0.0, 0.0, -GSD, 0.0)
    write_geotiff(tmp_path / "w.tif", rgb, None, gdal)
    write_geotiff(tmp_path / "w.height.tif", height, None, gdal)
    (tmp_path / "w.tfw").write_text(f"{GSD}\n0\n0\n{-GSD}\n{GSD / 2}\n{-GSD / 2}\n")
    with Orthophoto.open(tmp_path / "w.tif") as ortho:
        assert ortho.has_height
        centre = ortho.georef.world_from_px([299.5, 299.5])[0]
        lit = Renderer(ortho, NadirCamera(), 40.0, lighting=condition_lighting("evening"))
        a = lit.render((*centre, 0.0))
        b = lit.render((*centre, 0.0))
        plain = Renderer(ortho, NadirCamera(), 40.0).render((*centre, 0.0))
    assert np.array_equal(a, b)
    assert float(np.abs(a.astype(int) - plain.astype(int)).max()) > 20
    # Evening sun in the west: the shadow falls east of the block (image up = east at yaw 0,
    # so east of the block is above the centre), not west of it.
    ahead = a[20:50, 140:180].mean()
    behind = a[110:140, 140:180].mean()
    assert ahead < behind - 10


def test_pyproj_geographic_crs_orthophoto_renders(tmp_path: Path) -> None:
    # An orthophoto in EPSG:4326 (degrees) renders the same scene as in UTM.
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.integers(0, 255, (900, 900), dtype=np.uint8), (0, 0), 3)
    lon0, lat0 = 22.46, 60.40
    dlat = 0.15 / 111_400.0
    dlon = 0.15 / (111_400.0 * math.cos(math.radians(lat0)))
    write_geotiff(
        tmp_path / "geo.tif",
        np.repeat(img[..., None], 3, axis=2),
        "EPSG:4326",
        (dlon, 0.0, lon0, 0.0, -dlat, lat0),
    )
    with Orthophoto.open(tmp_path / "geo.tif") as ortho:
        assert ortho.gsd_m == pytest.approx(0.15, rel=0.01)
        assert pyproj.CRS.from_epsg(4326) == ortho.world.crs
        view = Renderer(ortho, NadirCamera(), 40.0).render((0.0, 0.0, 0.0))
    assert view.std() > 3


def test_another_date_renders_in_the_same_world_frame(tmp_path: Path) -> None:
    from geonav.world.build import write_world

    a = write_world(tmp_path / "a.tif", size_m=(200.0, 150.0), seed=3)
    b = write_world(tmp_path / "b.tif", size_m=(200.0, 150.0), seed=3, epoch=1)
    cam = NadirCamera()
    with Orthophoto.open(a.ortho) as oa, Orthophoto.open(b.ortho, world=oa.world) as ob:
        assert ob.world == oa.world
        pose = (5.0, -3.0, 0.4)
        va = Renderer(oa, cam, 40.0).render(pose).astype(np.float64)
        vb = Renderer(ob, cam, 40.0).render(pose).astype(np.float64)
        shifted = Renderer(oa, cam, 40.0).render((7.0, -3.0, 0.4)).astype(np.float64)
    corr = np.corrcoef(va.ravel(), vb.ravel())[0, 1]
    corr_shifted = np.corrcoef(va.ravel(), shifted.ravel())[0, 1]
    assert not np.array_equal(va, vb)
    assert corr > 0.5 and corr > corr_shifted  # same place, other date: aligned


def _centre_ncc(a: np.ndarray, b: np.ndarray) -> float:
    x, y = a[40:120, 80:240].astype(float), b[40:120, 80:240].astype(float)
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))


def test_tilt_homography_is_the_renderers_pitch_roll_and_height(tmp_path: Path) -> None:
    # The augmentation's image-space warp against the renderer's own tilted and higher
    # views of a textured orthophoto: pitch is the turn about the image x axis, roll the
    # one about y, a height change a magnification; with the wrong sign they do not match.
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (900, 900)).astype(np.float32), (0, 0), 2.0)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    path = tmp_path / "tex.png"
    cv2.imwrite(str(path), tex)
    path.with_suffix(".pgw").write_text("0.15\n0\n0\n-0.15\n0.075\n134.925\n")
    with Orthophoto.open(path) as ortho:
        r = Renderer(ortho, NadirCamera(), 40.0)
        pose = (67.5, 67.5, 0.3)
        level = r.render(pose)
        cases = [
            (r.render(pose, pitch=math.radians(2.0)), (2.0, 0.0, 1.0), (-2.0, 0.0, 1.0)),
            (r.render(pose, roll=math.radians(2.0)), (0.0, 2.0, 1.0), (0.0, -2.0, 1.0)),
            (r.render(pose, altitude_m=40.0 / 1.05), (0.0, 0.0, 1.05), (0.0, 0.0, 1 / 1.05)),
        ]
    for truth, right, wrong in cases:

        def warp(args: tuple[float, float, float]) -> np.ndarray:
            H = tilt_homography(level.shape, *args)
            return cv2.warpPerspective(level, H, (320, 160), borderMode=cv2.BORDER_REFLECT_101)

        assert _centre_ncc(warp(right), truth) > 0.97
        assert _centre_ncc(level, truth) < 0.9 and _centre_ncc(warp(wrong), truth) < 0.5
