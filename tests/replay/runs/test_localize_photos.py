"""`geonav localize --prior gnss` on a photo set: photos rendered through a real lens at known
poses over an orthophoto, their GPS off by a known amount, localized back."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from geonav.geo.ortho import Orthophoto, write_geotiff
from geonav.imaging.live_camera import LiveCamera
from geonav.imaging.live_render import LiveRenderer
from tests.conftest import geonav, one_line_exit_2, textured
from tests.replay.flight.test_photos import write_photo

X0, Y0 = 580000.0, 6697000.0
"""Top-left corner of the orthophoto (EPSG:32634), 150 m x 105 m at 0.15 m/px."""
GPS_ERROR_EN_M = (1.2, -0.8)
"""What every photo's GPS is off by, east and north [m]."""
LENS = LiveCamera(480, 270, (260.0, 260.0, 239.5, 134.5))
"""A photo camera (85 deg across), not the map's."""


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, tuple[float, ...]]]:
    """A PCA map along a 40 m path, six photos (one image stored turned by 180 deg, one
    without GPS, one off the map, one past the map's end that still sees it), imported and
    localized; the photos' true poses."""
    d = tmp_path_factory.mktemp("photos")
    ortho = d / "t.tif"
    write_geotiff(ortho, textured(700, 1000, seed=7), "EPSG:32634", (0.15, 0, X0, 0, -0.15, Y0))
    path = d / "path.csv"
    path.write_text(f"x,y\n{X0 + 50},{Y0 - 52}\n{X0 + 90},{Y0 - 52}\n")
    map_dir = d / "map"
    res = geonav("map", "build", "--ortho", ortho, "--path", path, "--out", map_dir,
                 "--lateral", "2", "--hfov", "60", "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    res = geonav("map", "train", map_dir, "--encoder", "pca", "--calibration-views", "0", "-q")
    assert res.returncode == 0, res.stderr
    with Orthophoto.open(ortho) as o:
        world = o.world
        x0, y = world.world_from_crs([X0 + 50, Y0 - 52])[0]
        renderer = LiveRenderer(o, LENS, altitude_m=40.0)
        # name: (x, y, bearing of the image's up [deg, cw from north], gimbal yaw written)
        truth = {
            "p1.jpg": (x0 + 10.0, y + 0.7, 88.0, 90.0),
            "p2.jpg": (x0 + 20.0, y - 0.5, 93.0, 90.0),
            "p3.jpg": (x0 + 30.0, y + 0.3, 270.0, 90.0),  # stored upside down
            "p4.jpg": (x0 + 25.0, y, 90.0, 90.0),  # no GPS
            "p5.jpg": (x0 + 20.0, y + 30.0, 90.0, 90.0),  # 30 m off the corridor
            "p6.jpg": (x0 + 45.0, y + 0.4, 91.0, 90.0),  # past the map's end, its GPS 6.2 m
        }
        photos = d / "src"
        photos.mkdir()
        for k, (name, (x, yy, bearing, gimbal)) in enumerate(truth.items()):
            img = renderer.render((x, yy, math.radians(90.0 - bearing)), 40.0)
            gps = world.lonlat_from_world([x + GPS_ERROR_EN_M[0], yy + GPS_ERROR_EN_M[1]])[0]
            lat_lon = None if name == "p4.jpg" else (float(gps[1]), float(gps[0]))
            write_photo(photos / name, img, lat_lon, when=f"2020:01:02 03:04:{10 + k:02d}",
                        yaw=gimbal, focal_35mm=None)  # fmt: skip
    cal = d / "cal.yaml"
    fu, fv, cu, cv = LENS.intrinsics
    cal.write_text(f"resolution: [480, 270]\nintrinsics: [{fu}, {fv}, {cu}, {cv}]\n"
                   "distortion_model: none\ndistortion_coefficients: []\n")  # fmt: skip
    flight = d / "flight"
    res = geonav("import", "photos", photos, "--camera", cal, "--out", flight, "-q")
    assert res.returncode == 0, res.stderr
    out = d / "run"
    res = geonav("localize", "--map", map_dir, "--flight", flight, "--prior", "gnss",
                 "--prior-sigma", "1.5", "--out", out, "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    with Orthophoto.open(ortho) as o:
        lonlat = {n: tuple(o.world.lonlat_from_world(v[:2])[0]) for n, v in truth.items()}
    return out, {n: (*lonlat[n], *truth[n]) for n in truth}


def test_each_photo_is_localized_or_has_a_status(
    run: tuple[Path, dict[str, tuple[float, ...]]],
) -> None:
    out, truth = run
    with (out / "photos.csv").open() as f:
        rows = {r["file"]: r for r in csv.DictReader(f)}
    assert list(rows["p1.jpg"]) == [
        "file", "lat_deg", "lon_deg", "std_east_m", "std_north_m", "yaw_deg", "status"
    ]  # fmt: skip
    assert rows["p4.jpg"]["status"] == "no_gnss" and rows["p4.jpg"]["lat_deg"] == ""
    assert rows["p5.jpg"]["status"] == "outside_map"
    m_per_deg_lat = 111_200.0
    for name in ("p1.jpg", "p2.jpg", "p3.jpg", "p6.jpg"):
        r = rows[name]
        assert r["status"] == "ok", (name, r)
        lon, lat, _, _, bearing, _ = truth[name]
        de = (float(r["lon_deg"]) - lon) * m_per_deg_lat * math.cos(math.radians(lat))
        dn = (float(r["lat_deg"]) - lat) * m_per_deg_lat
        assert math.hypot(de, dn) < 0.5, (name, de, dn)
        dyaw = (float(r["yaw_deg"]) - bearing + 180.0) % 360.0 - 180.0
        assert abs(dyaw) < 2.0, (name, r["yaw_deg"], bearing)
        assert 0 < float(r["std_east_m"]) < 2.0 and 0 < float(r["std_north_m"]) < 2.0


def test_geojson_has_the_offsets_from_gps_and_the_gimbal(
    run: tuple[Path, dict[str, tuple[float, ...]]],
) -> None:
    out, _ = run
    feats = {
        f["properties"]["file"]: f
        for f in json.loads((out / "photos.geojson").read_text())["features"]
    }
    assert feats["p4.jpg"]["geometry"] is None
    for name in ("p1.jpg", "p2.jpg"):
        p = feats[name]["properties"]
        # The fix is at the truth: its offset from the GPS is minus the GPS error.
        assert p["offset_east_m"] == pytest.approx(-GPS_ERROR_EN_M[0], abs=0.5)
        assert p["offset_north_m"] == pytest.approx(-GPS_ERROR_EN_M[1], abs=0.5)
        assert p["image_turn_deg"] == 0.0
    # p6's GPS is 6.2 m past the map's end: localized from its view of the map behind its
    # nadir, as deep inside as its image covers, at most 3 sigma (4.5 m) inside the end
    p6 = feats["p6.jpg"]["properties"]
    assert -(6.2 + 4.5) - 0.3 <= p6["view_offset_forward_m"] <= -6.2 - 1.0
    assert p6["view_offset_left_m"] == pytest.approx(0.0, abs=0.3)  # EXIF GPS: ~0.1 m
    assert p6["offset_east_m"] == pytest.approx(-GPS_ERROR_EN_M[0], abs=0.5)
    assert p6["offset_north_m"] == pytest.approx(-GPS_ERROR_EN_M[1], abs=0.5)
    assert "view_offset_forward_m" not in feats["p1.jpg"]["properties"]
    p3 = feats["p3.jpg"]["properties"]
    assert p3["image_turn_deg"] == 180.0
    assert abs(abs(p3["yaw_minus_gimbal_deg"]) - 180.0) < 2.0
    # WGS84, independently of the map's frames: p1 is 60 m east, 52 m south of the corner.
    import pyproj

    lon, lat = feats["p1.jpg"]["geometry"]["coordinates"]
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32634", always_xy=True)
    e, n = to_utm.transform(lon, lat)
    assert (e - X0, n - Y0) == (pytest.approx(60.0, abs=0.5), pytest.approx(-51.3, abs=0.5))


def test_a_flight_that_is_not_a_photo_set_is_one_line_exit_2(
    run: tuple[Path, dict[str, tuple[float, ...]]], tmp_path: Path
) -> None:
    out, _ = run
    info = json.loads((out / "run.json").read_text())
    res = geonav("localize", "--map", info["map"], "--flight", tmp_path, "--prior", "gnss",
                 "--out", tmp_path / "r")  # fmt: skip
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "mav0" in res.stderr and not (tmp_path / "r").exists()


def test_prior_gnss_centres_the_windows_of_any_flight_on_its_gps(
    run: tuple[Path, dict[str, tuple[float, ...]]], tmp_path: Path
) -> None:
    """A flight in the map's own camera with a GNSS track (no photos.csv): `--prior gnss`
    centres each frame's window on its GPS, placed on the map through WGS84."""
    import shutil

    from geonav.imaging.camera import NadirCamera
    from geonav.imaging.render import Renderer

    out, truth = run
    map_dir = Path(json.loads((out / "run.json").read_text())["map"])
    manifest = json.loads((map_dir / "manifest.json").read_text())
    cam = NadirCamera(320, 160, manifest["camera"]["hfov_deg"])
    src = tmp_path / "src"
    src.mkdir()
    with Orthophoto.open(manifest["ortho"]["path"]) as o:
        render = Renderer(o, cam, 40.0)
        for k, name in enumerate(("p1.jpg", "p2.jpg")):
            _, _, x, y, bearing, _ = truth[name]
            img = render.render((x, y, math.radians(90.0 - bearing)), altitude_m=40.0)
            gps = o.world.lonlat_from_world([x + GPS_ERROR_EN_M[0], y + GPS_ERROR_EN_M[1]])[0]
            write_photo(src / name.replace(".jpg", ".png"), img, (float(gps[1]), float(gps[0])),
                        when=f"2020:01:02 03:05:{10 + k:02d}", focal_35mm=None)  # fmt: skip
    cal = tmp_path / "cal.yaml"
    f = cam.fx_px
    cal.write_text(f"resolution: [320, 160]\nintrinsics: [{f}, {f}, 159.5, 79.5]\n"
                   "distortion_model: none\ndistortion_coefficients: []\n")  # fmt: skip
    flight = tmp_path / "flight"
    res = geonav("import", "photos", src, "--camera", cal, "--out", flight, "-q")
    assert res.returncode == 0, res.stderr
    (flight / "mav0" / "cam0" / "photos.csv").unlink()  # a plain flight with a GNSS track
    far = tmp_path / "far"
    res = geonav("localize", "--map", map_dir, "--flight", flight, "--prior", "gnss",
                 "--prior-sigma", "1.5", "--out", far, "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    with (far / "fixes.csv").open() as fh:
        fixes = list(csv.DictReader(fh))
    assert len(fixes) == 2
    with Orthophoto.open(manifest["ortho"]["path"]) as o:
        for fx, name in zip(fixes, ("p1.jpg", "p2.jpg"), strict=True):
            _, _, x, y, _, _ = truth[name]
            assert math.hypot(float(fx["x_m"]) - x, float(fx["y_m"]) - y) < 0.5, (name, fx)
    assert json.loads((far / "run.json").read_text())["window_source"] == "prior:gnss"
    shutil.rmtree(far)


def test_a_photo_set_wholly_off_the_map_is_one_line_exit_2(
    run: tuple[Path, dict[str, tuple[float, ...]]], tmp_path: Path
) -> None:
    import shutil

    out, _ = run
    info = json.loads((out / "run.json").read_text())
    d = Path(info["flight"]).parent
    src = tmp_path / "src"
    src.mkdir()
    shutil.copy(d / "src" / "p5.jpg", src / "p5.jpg")  # 30 m off the map's corridor
    flight = tmp_path / "flight"
    res = geonav("import", "photos", src, "--camera", d / "cal.yaml", "--out", flight, "-q")
    assert res.returncode == 0, res.stderr
    res = geonav("localize", "--map", info["map"], "--flight", flight, "--prior", "gnss",
                 "--out", tmp_path / "r")  # fmt: skip
    one_line_exit_2(res, "no photo can be localized", "(1 outside_map)")
    assert not (tmp_path / "r").exists()


def test_outside_corridor_counts_past_the_ends_and_beyond_the_lateral_extent() -> None:
    from geonav.geo.path import PathPolyline
    from replay.runs.photos import outside_corridor_m

    path = PathPolyline.from_world_xy([[0.0, 0.0], [40.0, 0.0]])
    assert outside_corridor_m(path, [20.0, 1.5], 2.0) == 0.0
    assert outside_corridor_m(path, [20.0, -5.0], 2.0) == pytest.approx(3.0)
    assert outside_corridor_m(path, [46.5, 0.0], 2.0) == pytest.approx(6.5)  # past the end
    assert outside_corridor_m(path, [-3.0, 6.0], 2.0) == pytest.approx(5.0)  # hypot(3, 4)


def test_photos_over_an_area_map_are_localized_wherever_they_fall_in_it(
    run: tuple[Path, dict[str, tuple[float, ...]]], tmp_path: Path
) -> None:
    """The same photos on a map of a region (`map build --area`) instead of a corridor:
    each photo's window is on the track under its GPS."""
    out, truth = run
    info = json.loads((out / "run.json").read_text())
    d = Path(info["flight"]).parent
    area = tmp_path / "area.csv"
    area.write_text("x,y\n" + "".join(
        f"{X0 + x},{Y0 + y}\n" for x, y in ((45, -62), (105, -62), (105, -40), (45, -40))
    ))  # fmt: skip
    map_dir = tmp_path / "area_map"
    res = geonav("map", "build", "--ortho", d / "t.tif", "--area", area, "--out", map_dir,
                 "--lateral", "2", "--spacing", "1", "--hfov", "60", "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    res = geonav("map", "train", map_dir, "--encoder", "pca", "--calibration-views", "0", "-q")
    assert res.returncode == 0, res.stderr
    run_dir = tmp_path / "r"
    res = geonav("localize", "--map", map_dir, "--flight", info["flight"], "--prior", "gnss",
                 "--prior-sigma", "1.5", "--out", run_dir, "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    with (run_dir / "photos.csv").open() as f:
        rows = {r["file"]: r for r in csv.DictReader(f)}
    m_per_deg_lat = 111_200.0
    for name in ("p1.jpg", "p2.jpg", "p3.jpg", "p6.jpg"):
        r = rows[name]
        assert r["status"] == "ok", (name, r)
        lon, lat = truth[name][:2]
        de = (float(r["lon_deg"]) - lon) * m_per_deg_lat * math.cos(math.radians(lat))
        dn = (float(r["lat_deg"]) - lat) * m_per_deg_lat
        assert math.hypot(de, dn) < 0.5, (name, de, dn)


def test_views_of_a_photo_off_the_corridor_go_from_inside_the_map_to_its_nearest_point() -> None:
    from geonav.geo.path import PathPolyline
    from replay.runs.photos import view_offsets_m

    path = PathPolyline.from_world_xy([[0.0, 0.0], [40.0, 0.0]])
    # past the end, 5 m to the left; the body heading north (forward = +y, left = -x)
    views = view_offsets_m(path, np.array([46.0, 5.0]), 2.0, math.pi / 2, inset_m=4.0)
    stations = [s for _, s in views]
    assert stations[0] == pytest.approx(36.0) and stations[-1] == pytest.approx(40.0)
    assert np.all(np.diff(stations) > 0) and np.all(np.diff(stations) <= 1.0 + 1e-9)
    for (forward, left), s in views:
        # the body's offset turned into the world lands on the corridor's edge at s
        world = np.array([46.0, 5.0]) + np.array([-left, forward])
        assert world == pytest.approx([s, 2.0])


def test_an_offset_view_moves_the_fix_back_to_the_nadir_and_widens_its_covariance() -> None:
    from geonav.localize.fixes import FixStatus, LocalizerFix
    from replay.runs.photos import OFFSET_SCALE_SIGMA, photo_fix_from_offset_view

    cov = np.diag([0.2, 0.3])
    fix = LocalizerFix(
        t_ns=0, status=FixStatus.OK, world_xy=np.array([10.0, 20.0]), yaw_rad=math.pi / 2,
        cov_xy_m2=cov, std_yaw_rad=0.01, cov_along_cross_m2=cov, window=(0, 1), station_m=0.0,
        tangent_yaw_rad=0.0,
    )  # fmt: skip
    out = photo_fix_from_offset_view(fix, (-8.0, 0.0), 0.0)  # the view 8 m behind, north up
    assert out.world_xy == pytest.approx([10.0, 28.0])  # the fix's heading turns the offset
    grown = np.asarray(out.cov_xy_m2) - cov
    assert grown[1, 1] == pytest.approx((OFFSET_SCALE_SIGMA * 8.0) ** 2)  # along the offset
    assert grown[0, 0] == pytest.approx((0.01 * 8.0) ** 2)  # across it: the heading's
    assert grown[0, 1] == pytest.approx(0.0, abs=1e-12)
    # the along-cross covariance grows alike, in the path's axes (tangent along x here)
    np.testing.assert_allclose(np.asarray(out.cov_along_cross_m2) - cov, grown, atol=1e-12)


def test_a_photo_set_with_the_nid_method_is_one_line_exit_2(
    run: tuple[Path, dict[str, tuple[float, ...]]], tmp_path: Path
) -> None:
    out, _ = run
    info = json.loads((out / "run.json").read_text())
    res = geonav("localize", "--map", info["map"], "--flight", info["flight"], "--prior", "gnss",
                 "--method", "nid", "--out", tmp_path / "r")  # fmt: skip
    one_line_exit_2(res, "--method nid", "kernel")
