"""Real photos: six DJI Phantom 3 photos (``../shared/data/brighton_beach``) localized on the
orthophoto made from the same flight, through the command line as a user runs it.

The truth is independent of geonav: the photos' own GPS (consumer grade, a metre or two off)
and the gimbal's yaw in their XMP. The intrinsics come from the EXIF 35 mm equivalent (no
calibration file), the map is a PCA-on-edges map along the photos' GPS line.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from tests.conftest import geonav

PATH_LAT_LON = ((46.8429025017, -91.9936406506), (46.8424749648, -91.9942727048))
"""The photos' GPS line, 6 m longer before the first, ended where a 40 deg view at 40 m
would leave the orthophoto (what `bench/brighton.py` finds)."""


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from tests.conftest import SHARED_DATA

    data = SHARED_DATA / "brighton_beach"
    if not data.is_dir():
        pytest.skip(f"real data not found at {data}")
    d = tmp_path_factory.mktemp("brighton")
    flight, map_dir, out = d / "flight", d / "map", d / "run"
    res = geonav("import", "photos", data, "--metadata", data / "photo_metadata.csv",
                 "--out", flight, "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    path = d / "path.csv"
    path.write_text("lat,lon\n" + "".join(f"{a},{b}\n" for a, b in PATH_LAT_LON))
    res = geonav("map", "build", "--ortho", data / "orthophoto.tif", "--path", path,
                 "--out", map_dir, "--altitude", "40", "--hfov", "40", "--spacing", "0.5",
                 "--lateral", "2", "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    res = geonav("map", "train", map_dir, "--encoder", "pca", "-q")
    assert res.returncode == 0, res.stderr
    res = geonav("localize", "--map", map_dir, "--flight", flight, "--prior", "gnss",
                 "--prior-sigma", "2", "--out", out, "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    return out, data


def test_real_photos_are_localized_near_their_gps_and_gimbal_yaw(run: tuple[Path, Path]) -> None:
    out, data = run
    with (data / "photo_metadata.csv").open() as f:
        meta = {r["file"]: r for r in csv.DictReader(f)}
    with (out / "photos.csv").open() as f:
        rows = {r["file"]: r for r in csv.DictReader(f)}
    assert set(rows) == set(meta)
    # Every photo is localized; the last one's GPS is past the map's end, and it is
    # localized from its view of the map 8-12 m behind its nadir.
    ok = [n for n, r in rows.items() if r["status"] == "ok"]
    assert sorted(ok) == [f"DJI_00{k}.jpg" for k in range(24, 30)]
    for name in ok:
        r, m = rows[name], meta[name]
        north_m = (float(r["lat_deg"]) - float(m["lat"])) * 111_200.0
        east_m = (float(r["lon_deg"]) - float(m["lon"])) * 111_200.0 * math.cos(0.8176)
        # A consumer GPS: within 4 m, and no sigma tighter than 0.5 m.
        assert math.hypot(east_m, north_m) < 4.0, (name, east_m, north_m)
        assert min(float(r["std_east_m"]), float(r["std_north_m"])) > 0.5, r
        # The images are stored turned by 180 deg from the gimbal's yaw.
        d_yaw = (float(r["yaw_deg"]) - float(m["xmp_GimbalYawDegree"])) % 360.0
        assert abs(d_yaw - 180.0) < 5.0, (name, r["yaw_deg"], m["xmp_GimbalYawDegree"])
    feats = json.loads((out / "photos.geojson").read_text())["features"]
    assert {f["properties"]["file"] for f in feats} >= set(ok)
    # The last photo's position agrees with the others' on the GPS's bias (one receiver,
    # one minute): its offset from its GPS within 1 m of theirs on average.
    props = {f["properties"]["file"]: f["properties"] for f in feats}
    off = {n: (props[n]["offset_east_m"], props[n]["offset_north_m"]) for n in ok}
    last = off.pop("DJI_0029.jpg")
    mean = [sum(v[i] for v in off.values()) / len(off) for i in (0, 1)]
    assert math.hypot(last[0] - mean[0], last[1] - mean[1]) < 1.0, (last, mean)
    assert props["DJI_0029.jpg"]["view_offset_forward_m"] < -6.0
