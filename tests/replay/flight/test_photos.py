"""`geonav import photos`: EXIF, DJI XMP and metadata CSVs into a flight without an IMU."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from geonav.errors import InputError
from replay.flight.format import FlightLogError
from replay.flight.photos import (
    FULL_FRAME_DIAGONAL_MM,
    camera_from_exif,
    import_photos,
    read_exif,
    read_photo_table,
)
from replay.flight.reader import Flight
from tests.conftest import geonav, one_line_exit_2

XMP = (
    '<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF '
    'xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"><rdf:Description '
    'xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" '
    'drone-dji:RelativeAltitude="+{alt}" drone-dji:GimbalYawDegree="{yaw}" '
    'drone-dji:GimbalPitchDegree="-89.90" drone-dji:FlightRollDegree="+1.50">'
    "<drone-dji:FlightYawDegree>{yaw}</drone-dji:FlightYawDegree>"
    "</rdf:Description></rdf:RDF></x:xmpmeta>"
)


def _dms(deg: float) -> tuple[IFDRational, IFDRational, IFDRational]:
    d = abs(deg)
    m = (d - int(d)) * 60
    return IFDRational(int(d)), IFDRational(int(m)), IFDRational(round((m - int(m)) * 60e6), 10**6)


def write_photo(
    path: Path,
    image: np.ndarray,
    lat_lon: tuple[float, float] | None,
    when: str | None = "2020:01:02 03:04:05",
    alt: float = 40.0,
    yaw: float = -140.0,
    focal_35mm: int | None = 24,
) -> None:
    """A JPEG with EXIF GPS, time, focal lengths and a DJI XMP packet."""
    exif = Image.Exif()
    exif[0x0110] = "TESTCAM"
    ex = exif.get_ifd(0x8769)
    if when is not None:
        ex[0x9003] = when
    ex[0x920A] = IFDRational(361, 100)
    if focal_35mm is not None:
        ex[0xA405] = focal_35mm
    if lat_lon is not None:
        gps = exif.get_ifd(0x8825)
        gps[1], gps[2] = ("N" if lat_lon[0] >= 0 else "S"), _dms(lat_lon[0])
        gps[3], gps[4] = ("E" if lat_lon[1] >= 0 else "W"), _dms(lat_lon[1])
        gps[5], gps[6] = 0, IFDRational(198409, 1000)
    xmp = XMP.format(alt=f"{alt:.2f}", yaw=f"{yaw:.2f}").encode()
    Image.fromarray(image).save(path, exif=exif, xmp=xmp, quality=95)


def _image(seed: int, w: int = 160, h: int = 90) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w), dtype=np.uint8)


def test_read_exif_gives_back_what_was_written(tmp_path: Path) -> None:
    p = tmp_path / "a.jpg"
    write_photo(p, _image(0), (46.8428646, -91.9936967), alt=39.9, yaw=-132.5)
    m = read_exif(p)
    assert m.lat_deg == pytest.approx(46.8428646, abs=1e-7)
    assert m.lon_deg == pytest.approx(-91.9936967, abs=1e-7)
    assert m.alt_m == pytest.approx(198.409)
    assert m.relative_altitude_m == pytest.approx(39.9)
    assert m.gimbal_yaw_deg == pytest.approx(-132.5) and m.flight_yaw_deg == pytest.approx(-132.5)
    assert m.gimbal_pitch_deg == pytest.approx(-89.9) and m.flight_roll_deg == pytest.approx(1.5)
    assert math.isnan(m.gimbal_roll_deg)
    assert (m.focal_mm, m.focal_35mm, m.model) == (pytest.approx(3.61), 24.0, "TESTCAM")
    assert m.datetime == "2020:01:02 03:04:05"


def test_camera_from_the_35mm_equivalent_is_scale_free() -> None:
    from replay.flight.photos import PhotoMeta

    m = PhotoMeta("a.jpg", focal_35mm=20.0, exif_width_px=4000, exif_height_px=2250)
    big, small = camera_from_exif(m, 4000, 2250), camera_from_exif(m, 1600, 900)
    # The 16:9 photo is the full width of the 4:3 sensor: the frame's diagonal is 5,000 px.
    assert big.intrinsics[0] == pytest.approx(20.0 * 5000 / FULL_FRAME_DIAGONAL_MM)
    assert small.intrinsics[0] == pytest.approx(0.4 * big.intrinsics[0])
    # The maker's 94 deg across the diagonal of the 4000 x 3000 frame (DJI FC300S).
    assert 2 * math.degrees(math.atan(2500 / big.intrinsics[0])) == pytest.approx(94.0, abs=0.5)
    # A 4:3 or 3:2 photo is the whole sensor: its own diagonal.
    for w, h in ((4000, 3000), (3000, 4000), (5472, 3648)):
        f = camera_from_exif(m, w, h).intrinsics[0]
        assert f == pytest.approx(20.0 * math.hypot(w, h) / FULL_FRAME_DIAGONAL_MM)
    assert camera_from_exif(m, 2250, 4000).intrinsics[0] == pytest.approx(big.intrinsics[0])
    with pytest.raises(InputError, match="--camera"):
        camera_from_exif(PhotoMeta("b.jpg", focal_mm=3.6), 1600, 900)


def test_import_writes_a_flight_without_imu_in_time_order(tmp_path: Path) -> None:
    src = tmp_path / "photos"
    src.mkdir()
    # File names out of time order; one photo without GPS.
    write_photo(src / "c.jpg", _image(1), (46.80, 8.20), when="2020:01:02 03:04:05", yaw=10.0)
    write_photo(src / "a.jpg", _image(2), (46.81, 8.21), when="2020:01:02 03:04:12", yaw=20.0)
    write_photo(src / "b.jpg", _image(3), None, when="2020:01:02 03:04:19", yaw=30.0)
    out = import_photos(src, tmp_path / "flight")
    fl = Flight.open(out)
    assert fl.has_camera and not fl.has_imu
    with pytest.raises(FlightLogError, match="no IMU stream"):
        fl.read_imu()
    t0 = 1577934245 * 10**9  # 2020-01-02 03:04:05 UTC
    assert fl.camera_t_ns.tolist() == [t0, t0 + 7 * 10**9, t0 + 14 * 10**9]
    table = read_photo_table(out)
    assert table is not None and table.source_file == ["c.jpg", "a.jpg", "b.jpg"]
    assert table.gimbal_yaw_deg.tolist() == [10.0, 20.0, 30.0]
    np.testing.assert_allclose(table.relative_altitude_m, 40.0)
    gnss = fl.read_gnss()
    assert gnss is not None and gnss.t_ns.tolist() == [t0, t0 + 7 * 10**9]
    np.testing.assert_allclose(gnss.lat_lon_alt[:, :2], [[46.80, 8.20], [46.81, 8.21]], atol=1e-7)
    # 0.01 deg north is 1.11 km, 0.01 deg east at 46.8 deg about 0.76 km.
    assert gnss.world_xyz[1, 1] == pytest.approx(1111.0, rel=0.01)
    assert gnss.world_xyz[1, 0] == pytest.approx(762.0, rel=0.01)
    # The frames are the photos, bit for bit.
    assert np.array_equal(fl.frame(1).image_gray_u8, np.asarray(Image.open(src / "a.jpg")))
    f = fl.camera_info
    assert f is not None and f.intrinsics[0] == pytest.approx(
        24.0 * 160 * 1.25 / FULL_FRAME_DIAGONAL_MM
    )


def test_metadata_csv_stands_in_for_missing_exif(tmp_path: Path) -> None:
    src = tmp_path / "photos"
    src.mkdir()
    for i in range(2):
        Image.fromarray(_image(i)).save(src / f"p{i}.png")
    (src / "ortho.tif").write_bytes(b"not a photo: the CSV names the photos")
    csv = tmp_path / "meta.csv"
    csv.write_text(
        "file,datetime_original,lat,lon,xmp_RelativeAltitude,xmp_GimbalYawDegree,focal_35mm\n"
        "p0.png,2016:06:23 16:32:43,46.84286,-91.99369,+39.90,-140.00,20\n"
        "p1.png,2016:06:23 16:32:43,46.84277,-91.99382,+40.00,-132.00,20\n"
    )
    out = import_photos(src, tmp_path / "flight", metadata_csv=csv)
    fl = Flight.open(out)
    t = fl.camera_t_ns
    assert t[1] - t[0] == 1_000_000  # one second twice: 1 ms apart, in name order
    table = read_photo_table(out)
    assert table is not None and table.gimbal_yaw_deg.tolist() == [-140.0, -132.0]
    missing = tmp_path / "missing.csv"
    missing.write_text("file,lat\np0.png,46.8\n")
    with pytest.raises(InputError, match="missing lon"):
        import_photos(src, tmp_path / "f2", metadata_csv=missing)
    ghost = tmp_path / "ghost.csv"
    ghost.write_text("file,lat,lon\nnope.jpg,46.8,8.2\n")
    with pytest.raises(InputError, match=r"nope\.jpg"):
        import_photos(src, tmp_path / "f3", metadata_csv=ghost)


def test_unusable_photo_sets_are_one_line_errors(tmp_path: Path) -> None:
    no_gps = tmp_path / "no_gps"
    no_gps.mkdir()
    write_photo(no_gps / "a.jpg", _image(0), None)
    sizes = tmp_path / "sizes"
    sizes.mkdir()
    write_photo(sizes / "a.jpg", _image(0), (46.8, 8.2))
    write_photo(sizes / "b.jpg", _image(1, 200, 100), (46.8, 8.2))
    one = tmp_path / "one"
    one.mkdir()
    write_photo(one / "a.jpg", _image(0), (46.8, 8.2))
    bad_cal = tmp_path / "cal.yaml"
    bad_cal.write_text(
        "resolution: [160, 90]\nintrinsics: [100, 100, 80, 45]\n"
        "distortion_model: fisheye-ish\ndistortion_coefficients: [0.1]\n"
    )
    cases = [
        (["photos", no_gps], "no photo has a GPS position"),
        (["photos", sizes], "more than one size"),
        (["photos", sizes / "a.jpg"], "expected a folder of photos"),
        (["photos", one, "--camera", bad_cal], "distortion_model"),
    ]
    for args, words in cases:
        out = tmp_path / "out"
        one_line_exit_2(geonav("import", *args, "--out", out), words)
        assert not out.exists()
