from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyproj
import pytest
import rasterio

from geonav.errors import InputError
from geonav.geo.frames import RasterGeoref
from geonav.geo.ortho import Orthophoto, PxWindow, write_geotiff
from tests.conftest import textured

REAL = [
    ("201404_13SED190110_201404_0x1500m_CL_1.tif", 383, 232, 0.15, False),
    ("pix4d_alpha_nodata.tif", 686, 758, 0.35, True),
]


def extent_world(georef: RasterGeoref) -> np.ndarray:
    """World coordinates of a raster's four outer corners (pixel edges), (4, 2): TL, TR, BR, BL."""
    w, h = georef.width_px, georef.height_px
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    return georef.world_from_px(corners)


@pytest.mark.parametrize(("name", "w", "h", "res", "masked"), REAL)
def test_real_geotiffs_have_the_right_metric_extent(
    shared_data: Path, name: str, w: int, h: int, res: float, masked: bool
) -> None:
    with Orthophoto.open(shared_data / "geotiff" / name) as ortho:
        assert (ortho.width_px, ortho.height_px) == (w, h)
        tl, tr, _br, bl = extent_world(ortho.georef)
        # Independent truth: geodesic lengths of the raster's edges on the ellipsoid.
        lonlat = ortho.world.lonlat_from_world(np.array([tl, tr, bl]))
        geod = pyproj.Geod(ellps="WGS84")
        width_geod = geod.inv(*lonlat[0], *lonlat[1])[2]
        height_geod = geod.inv(*lonlat[0], *lonlat[2])[2]
        assert np.linalg.norm(tr - tl) == pytest.approx(w * res, rel=0.01)
        assert np.linalg.norm(bl - tl) == pytest.approx(h * res, rel=0.01)
        assert width_geod == pytest.approx(w * res, rel=0.01)
        assert height_geod == pytest.approx(h * res, rel=0.01)
        assert ortho.gsd_m == pytest.approx(res, rel=0.01)
        assert ortho.has_mask == masked


def test_alpha_area_is_masked(shared_data: Path) -> None:
    path = shared_data / "geotiff" / "pix4d_alpha_nodata.tif"
    with rasterio.open(path) as ds:
        alpha = ds.read(4)
    with Orthophoto.open(path) as ortho:
        rgb, valid = ortho.read_rgb(PxWindow(0, 0, ortho.width_px, ortho.height_px))
        gray, gvalid = ortho.read_gray(PxWindow(100, 200, 300, 250))
    assert np.array_equal(valid, alpha > 0)
    assert 0.05 < (~valid).mean() < 0.95
    assert np.all(rgb[~valid] == 0)
    assert np.array_equal(gvalid, alpha[200:450, 100:400] > 0)
    assert np.all(gray[~gvalid] == 0)


def test_window_past_the_edge_is_padded_and_invalid(tmp_path: Path) -> None:
    rgb = textured(64, 80)
    write_geotiff(tmp_path / "t.tif", rgb, "EPSG:32634", (0.5, 0, 500000.0, 0, -0.5, 6.7e6))
    with Orthophoto.open(tmp_path / "t.tif") as ortho:
        out, valid = ortho.read_rgb(PxWindow(-10, 50, 30, 30))
    assert out.shape == (30, 30, 3)
    assert np.array_equal(out[:14, 10:], rgb[50:64, 0:20])
    assert valid[:14, 10:].all() and not valid[:, :10].any() and not valid[14:].any()


def test_geotiff_round_trip_and_luma(tmp_path: Path) -> None:
    rgb = textured(50, 70, seed=4)
    rgb[..., 0] = 200
    path = write_geotiff(tmp_path / "r.tif", rgb, "EPSG:3067", (0.2, 0, 2e5, 0, -0.2, 6.7e6))
    with Orthophoto.open(path) as ortho:
        back, _ = ortho.read_rgb(PxWindow(0, 0, 70, 50))
        gray, _ = ortho.read_gray(PxWindow(0, 0, 70, 50))
        assert ortho.world.crs == pyproj.CRS.from_epsg(3067)
    assert np.array_equal(back, rgb)
    expected = 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]
    assert np.allclose(gray, expected, atol=1e-3)
    assert not list(tmp_path.glob(".*tmp"))


def test_sixteen_bit_greyscale_is_scaled(tmp_path: Path) -> None:
    img = np.full((20, 20), 65535, np.uint16)
    img[:10] = 257 * 100
    write_geotiff(tmp_path / "g.tif", img, "EPSG:32634", (1, 0, 5e5, 0, -1, 6.7e6))
    with Orthophoto.open(tmp_path / "g.tif") as ortho:
        gray, _ = ortho.read_gray(PxWindow(0, 0, 20, 20))
        rgb, _ = ortho.read_rgb(PxWindow(0, 0, 20, 20))
    assert np.allclose(gray[:10], 100) and np.allclose(gray[10:], 255)
    assert np.all(rgb[:10] == 100)


@pytest.mark.parametrize(
    ("ext", "wld"), [(".png", ".pgw"), (".jpg", ".jgw"), (".bmp", ".bpw"), (".png", ".wld")]
)
def test_image_with_world_file_is_a_local_metric_frame(tmp_path: Path, ext: str, wld: str) -> None:
    img = textured(40, 60)
    cv2.imwrite(str(tmp_path / f"m{ext}"), img)
    # 0.25 m pixels rotated by nothing, top-left pixel centre at (10, 20).
    (tmp_path / f"m{wld}").write_text("0.25\n0.0\n0.0\n-0.25\n10.0\n20.0\n")
    with Orthophoto.open(tmp_path / f"m{ext}") as ortho:
        assert ortho.world.crs is None
        assert np.allclose(ortho.georef.world_from_px([[0, 0], [4, 8]]), [[10, 20], [11, 18]])
        assert ortho.gsd_m == pytest.approx(0.25)


def test_height_layer_is_found_beside_the_raster(tmp_path: Path) -> None:
    gdal = (0.5, 0, 5e5, 0, -0.5, 6.7e6)
    write_geotiff(tmp_path / "w.tif", textured(30, 30), "EPSG:32634", gdal)
    h = np.arange(900, dtype=np.float32).reshape(30, 30)
    write_geotiff(tmp_path / "w.height.tif", h, "EPSG:32634", gdal)
    with Orthophoto.open(tmp_path / "w.tif") as ortho:
        got = ortho.read_height(PxWindow(5, 6, 4, 3))
    assert got is not None and np.array_equal(got, h[6:9, 5:9])
    write_geotiff(tmp_path / "w.height.tif", h[:20], "EPSG:32634", gdal)
    with pytest.raises(InputError, match="height layer of 30x30"):
        Orthophoto.open(tmp_path / "w.tif")


def test_bad_orthophotos_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such orthophoto"):
        Orthophoto.open(tmp_path / "missing.tif")
    cv2.imwrite(str(tmp_path / "plain.png"), textured(20, 20))
    with pytest.raises(InputError, match="neither"):
        Orthophoto.open(tmp_path / "plain.png")
    (tmp_path / "junk.tif").write_bytes(b"not a tiff at all")
    with pytest.raises(InputError, match="GDAL cannot read it"):
        Orthophoto.open(tmp_path / "junk.tif")
    (tmp_path / "plain.pgw").write_text("1\n0\n0\n-1\n0\n0\n")
    with pytest.raises(InputError, match="known CRS"):
        Orthophoto.open(tmp_path / "plain.png", crs="EPSG:999999")
    with Orthophoto.open(tmp_path / "plain.png", crs="EPSG:32634") as ortho:
        assert ortho.world.is_geodetic
