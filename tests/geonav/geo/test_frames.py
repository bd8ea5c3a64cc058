from __future__ import annotations

import numpy as np
import pyproj
import pytest

from geonav.errors import GeonavError, InputError
from geonav.geo.frames import RasterGeoref, WorldFrame, parse_crs

UTM34 = pyproj.CRS.from_epsg(32634)
ORIGIN = (580763.0, 6697126.5)  # near Turku


def test_origin_maps_to_zero_and_round_trips() -> None:
    world = WorldFrame(UTM34, ORIGIN)
    assert np.allclose(world.world_from_crs(ORIGIN), 0.0, atol=1e-6)
    rng = np.random.default_rng(0)
    crs_xy = np.array(ORIGIN) + rng.uniform(-500, 500, size=(50, 2))
    back = world.crs_from_world(world.world_from_crs(crs_xy))
    assert np.abs(back - crs_xy).max() < 1e-6
    lonlat = world.lonlat_from_world(world.world_from_crs(crs_xy))
    assert (
        np.abs(
            world.world_from_lonlat(lonlat[:, 0], lonlat[:, 1]) - world.world_from_crs(crs_xy)
        ).max()
        < 1e-6
    )


def test_enu_axes_and_distances_match_the_geodesic() -> None:
    world = WorldFrame(UTM34, ORIGIN)
    lon0, lat0 = world.origin_lonlat_deg
    geod = pyproj.Geod(ellps="WGS84")
    # A point due north along the meridian: east ~ 0, north = geodesic distance.
    lon1, lat1, _ = geod.fwd(lon0, lat0, 0.0, 300.0)
    en = world.world_from_lonlat(lon1, lat1)[0]
    assert abs(en[0]) < 1e-3 and en[1] == pytest.approx(300.0, abs=0.01)
    # Due east (azimuth 90): north ~ 0 (to the curvature of the parallel), east = 300 m.
    lon2, lat2, _ = geod.fwd(lon0, lat0, 90.0, 300.0)
    en = world.world_from_lonlat(lon2, lat2)[0]
    assert en[0] == pytest.approx(300.0, abs=0.01) and abs(en[1]) < 0.01


def test_utm_grid_is_rotated_by_the_meridian_convergence() -> None:
    # UTM grid north differs from true north by gamma ~ dlon * sin(lat) east of the
    # central meridian (21 E for zone 34): a grid-north step turns clockwise in ENU.
    world = WorldFrame(UTM34, ORIGIN)
    lon0, lat0 = world.origin_lonlat_deg
    gamma = np.radians(lon0 - 21.0) * np.sin(np.radians(lat0))
    step = world.world_from_crs([ORIGIN[0], ORIGIN[1] + 100.0])[0]
    assert np.arctan2(step[0], step[1]) == pytest.approx(gamma, abs=2e-4)


def test_local_frame_is_identity_and_has_no_geodesy() -> None:
    world = WorldFrame(None)
    xy = np.array([[1.5, -2.0], [100.0, 3.0]])
    assert np.array_equal(world.world_from_crs(xy), xy)
    assert np.array_equal(world.crs_from_world(xy), xy)
    with pytest.raises(GeonavError, match="local metric frame"):
        world.lonlat_from_world(xy)


def test_pixel_centres_are_at_integers() -> None:
    # GDAL affine maps pixel corners: corner (0, 0) at (1000, 2000), 0.5 m pixels, north up.
    g = RasterGeoref.from_gdal((0.5, 0.0, 1000.0, 0.0, -0.5, 2000.0), 10, 8, WorldFrame(None))
    assert np.allclose(g.crs_from_px([0, 0]), [1000.25, 1999.75])
    assert np.allclose(g.crs_from_px([9, 7]), [1004.75, 1996.25])
    px = np.random.default_rng(1).uniform(-5, 15, size=(20, 2))
    assert np.allclose(g.px_from_crs(g.crs_from_px(px)), px)
    assert g.gsd_m == pytest.approx(0.5)
    assert list(g.contains_px([[-0.5, -0.5], [9.5, 7.5], [9.6, 0.0]])) == [True, True, False]


def test_world_frame_serialises() -> None:
    world = WorldFrame(UTM34, ORIGIN)
    again = WorldFrame.from_dict(world.to_dict())
    assert again == world
    assert world.to_dict()["epsg"] == 32634


def test_other_crs_enters_the_same_world_frame() -> None:
    world = WorldFrame(UTM34, ORIGIN)
    other = world.in_crs(pyproj.CRS.from_epsg(3067))  # ETRS-TM35FIN, same place
    lonlat = world.lonlat_from_world([[120.0, -40.0]])
    to3067 = pyproj.Transformer.from_crs(4326, 3067, always_xy=True)
    x, y = to3067.transform(lonlat[0, 0], lonlat[0, 1])
    assert np.allclose(other.world_from_crs([x, y]), [[120.0, -40.0]], atol=2e-3)


def test_unknown_crs_is_an_input_error() -> None:
    with pytest.raises(InputError, match="expected a known CRS"):
        parse_crs("EPSG:999999", source="--ortho-crs")
