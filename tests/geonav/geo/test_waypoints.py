from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geonav.errors import InputError
from geonav.geo.waypoints import Waypoints, read_waypoints, write_waypoints_csv

LONLAT = np.array([[22.4615807, 60.4016026], [22.4659349, 60.4015547], [22.4699587, 60.4022288]])
XY = np.array([[1.5, -2.25], [10.0, 3.0], [-7.125, 42.0]])
DATA_DIR = Path(__file__).resolve().parents[3].parent / "shared" / "data"


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _line(coords: np.ndarray, alt: float | None = None) -> dict[str, object]:
    pts = [[lon, lat] if alt is None else [lon, lat, alt] for lon, lat in coords.tolist()]
    return {"type": "LineString", "coordinates": pts}


def _kml_coords(coords: np.ndarray) -> str:
    return "\n      ".join(f"{lon!r},{lat!r},40" for lon, lat in coords.tolist())


# ---------------------------------------------------------------- GeoJSON


@pytest.mark.parametrize("wrapping", ["geometry", "feature", "collection", "multi"])
def test_geojson_wrappings(tmp_path: Path, wrapping: str) -> None:
    geom: dict[str, object] = _line(LONLAT, alt=100.0)
    props = {"name": "loop", "altitude_agl_m": 35.5}
    if wrapping == "multi":
        geom = {"type": "MultiLineString", "coordinates": [geom["coordinates"]]}
    obj: dict[str, object] = geom
    if wrapping in ("feature", "collection", "multi"):
        obj = {"type": "Feature", "properties": props, "geometry": geom}
    if wrapping in ("collection", "multi"):
        point = {
            "type": "Feature",
            "properties": {},
            "geometry": {"type": "Point", "coordinates": [1, 2]},
        }
        obj = {"type": "FeatureCollection", "features": [point, obj]}
    wp = read_waypoints(_write(tmp_path, "path.GeoJSON", json.dumps(obj)))
    assert wp.kind == "lonlat"
    assert wp.coords.dtype == np.float64
    np.testing.assert_array_equal(wp.coords, LONLAT)
    assert wp.altitude_m == (None if wrapping == "geometry" else 35.5)
    assert wp.source == tmp_path / "path.GeoJSON"


def test_json_extension_and_duplicates_dropped(tmp_path: Path) -> None:
    pts = [LONLAT[0], LONLAT[0], LONLAT[1], LONLAT[1], LONLAT[2], LONLAT[0]]
    obj = {"type": "LineString", "coordinates": [p.tolist() for p in pts]}
    wp = read_waypoints(str(_write(tmp_path, "p.json", json.dumps(obj))))
    np.testing.assert_array_equal(wp.coords, np.vstack([LONLAT, LONLAT[:1]]))


def test_turku_loop() -> None:
    path = DATA_DIR / "turku" / "turku_loop.geojson"
    if not path.exists():
        pytest.skip(f"shared data file {path} is absent")
    wp = read_waypoints(path)
    assert wp.kind == "lonlat"
    assert wp.coords.shape == (6, 2)
    np.testing.assert_allclose(wp.coords.mean(axis=0), [22.46, 60.40], atol=0.02)
    assert wp.altitude_m == 40.0


# ---------------------------------------------------------------- KML

KML_BODY = """<Document><Placemark><name>loop</name><LineString>
    <altitudeMode>relativeToGround</altitudeMode>
    <coordinates>
      {coords}
    </coordinates>
  </LineString></Placemark></Document>"""


@pytest.mark.parametrize(
    "root",
    [
        '<kml xmlns="http://www.opengis.net/kml/2.2" xmlns:gx="http://www.google.com/kml/ext/2.2">',
        "<kml>",
    ],
    ids=["namespace", "no-namespace"],
)
def test_kml(tmp_path: Path, root: str) -> None:
    text = '<?xml version="1.0" encoding="UTF-8"?>\n' + root
    text += KML_BODY.format(coords=_kml_coords(LONLAT)) + "</kml>"
    wp = read_waypoints(_write(tmp_path, "path.KML", text))
    assert wp.kind == "lonlat"
    assert wp.altitude_m is None
    np.testing.assert_array_equal(wp.coords, LONLAT)


def test_kml_spaces_after_commas(tmp_path: Path) -> None:
    text = "<kml><Placemark><LineString><coordinates>1.0, 2.0  3.0,4.0</coordinates>"
    wp = read_waypoints(_write(tmp_path, "p.kml", text + "</LineString></Placemark></kml>"))
    np.testing.assert_array_equal(wp.coords, [[1.0, 2.0], [3.0, 4.0]])


# ---------------------------------------------------------------- GPX


def _gpx(ns: str, body: str) -> str:
    return f'<?xml version="1.0"?>\n<gpx version="1.1" creator="test"{ns}>{body}</gpx>'


@pytest.mark.parametrize(
    "ns",
    [f' xmlns="http://www.topografix.com/GPX/1/{v}"' for v in (1, 0)] + [""],
    ids=["gpx11", "gpx10", "none"],
)
@pytest.mark.parametrize("which", ["trk", "rte"])
def test_gpx(tmp_path: Path, ns: str, which: str) -> None:
    half = len(LONLAT) // 2
    lonlat = LONLAT.tolist()
    pts = [f'<{{p}} lat="{lat!r}" lon="{lon!r}"><ele>95</ele></{{p}}>' for lon, lat in lonlat]
    if which == "trk":  # two segments of one track are joined
        seg1 = "".join(pts[:half]).format(p="trkpt")
        seg2 = "".join(pts[half:]).format(p="trkpt")
        body = f"<trk><name>t</name><trkseg>{seg1}</trkseg><trkseg>{seg2}</trkseg></trk>"
    else:
        body = f"<rte><name>r</name>{''.join(pts).format(p='rtept')}</rte>"
    wp = read_waypoints(_write(tmp_path, "path.gpx", _gpx(ns, body)))
    assert wp.kind == "lonlat"
    np.testing.assert_array_equal(wp.coords, LONLAT)


# ---------------------------------------------------------------- CSV


def test_csv_xy(tmp_path: Path) -> None:
    rows = "\n".join(f"{x!r},{y!r}" for x, y in XY.tolist())
    wp = read_waypoints(_write(tmp_path, "p.CSV", f"# planned path\n\nx,y\n{rows}\n\n"))
    assert wp.kind == "xy"
    np.testing.assert_array_equal(wp.coords, XY)


@pytest.mark.parametrize("header", ["lat,lon", "latitude,longitude", "lon,lat"])
def test_csv_lonlat_any_order_extra_columns(tmp_path: Path, header: str) -> None:
    first, second = (h.strip() for h in header.split(","))
    lon, lat = LONLAT[:, 0].tolist(), LONLAT[:, 1].tolist()
    values = {"lon": lon, "longitude": lon, "lat": lat, "latitude": lat}
    lines = [f"name, {second.upper()} ,alt,  {first} "]
    for k in range(len(LONLAT)):
        lines.append(f"wp{k}, {values[second][k]!r} ,40, {values[first][k]!r}")
    lines.insert(2, "  # a comment")
    wp = read_waypoints(_write(tmp_path, "p.csv", "\n".join(lines)))
    assert wp.kind == "lonlat"
    np.testing.assert_array_equal(wp.coords, LONLAT)


def test_write_then_read_csv(tmp_path: Path) -> None:
    coords = np.random.default_rng(42).normal(scale=1e3, size=(20, 2))
    out = write_waypoints_csv(tmp_path / "out.csv", coords)
    assert out == tmp_path / "out.csv"
    assert out.read_text().splitlines()[0] == "x,y"
    wp = read_waypoints(out)
    assert wp.kind == "xy"
    np.testing.assert_array_equal(wp.coords, coords)
    write_waypoints_csv(out, coords[:5])  # replaces the file, leaves no temp file
    np.testing.assert_array_equal(read_waypoints(out).coords, coords[:5])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]


@pytest.mark.parametrize(
    ("name", "coords"),
    [
        ("out.csv", np.zeros((1, 2))),
        ("out.csv", np.zeros((3, 3))),
        ("out.csv", np.array([[0.0, 1.0], [np.nan, 2.0]])),
        ("out.txt", XY),
        ("missing_dir/out.csv", XY),
    ],
)
def test_write_rejects(tmp_path: Path, name: str, coords: np.ndarray) -> None:
    with pytest.raises(InputError, match="out"):
        write_waypoints_csv(tmp_path / name, coords)


def test_waypoints_validates_and_is_read_only() -> None:
    wp = Waypoints(Path("w.csv"), "xy", XY.tolist())
    assert wp.coords.dtype == np.float64
    with pytest.raises(ValueError, match="read-only"):
        wp.coords[0, 0] = 1.0
    with pytest.raises(InputError, match=r"w\.geojson"):
        Waypoints(Path("w.geojson"), "lonlat", np.array([[0.0, 0.0], [181.0, 0.0]]))


# ---------------------------------------------------------------- errors

ONE_POINT = json.dumps({"type": "LineString", "coordinates": [[22.0, 60.0]]})
SAME_POINT = json.dumps({"type": "LineString", "coordinates": [[22.0, 60.0], [22.0, 60.0]]})
TWO_LINES = json.dumps(
    {
        "type": "FeatureCollection",
        "features": [
            {"type": "Feature", "properties": {}, "geometry": _line(LONLAT)},
            {"type": "Feature", "properties": {}, "geometry": _line(LONLAT)},
        ],
    }
)


ERROR_CASES = [
    ("missing.geojson", None, "no such file"),
    ("empty.geojson", "  \n", "empty"),
    ("empty.csv", "", "empty"),
    ("one.geojson", ONE_POINT, "at least 2 distinct points, got 1"),
    ("same.geojson", SAME_POINT, "at least 2 distinct points, got 1"),
    ("one.csv", "x,y\n1,2\n", "at least 2"),
    ("header_only.csv", "# c\nx,y\n", "got 0"),
    ("nan.csv", "x,y\n1,2\n# note\n\nnan,3\n", r"nan\.csv:5: expected finite.*'nan'"),
    ("inf.csv", "lat,lon\n60,22\n61,inf\n", r"inf\.csv:3: .*'inf'"),
    ("text.csv", "x,y\n1,2\n3,abc\n", r"text\.csv:3: expected numbers.*'abc'"),
    ("short.csv", "name,x,y\na,1,2\nb,3\n", r"short\.csv:3: .*2 fields"),
    (
        "text.geojson",
        json.dumps(_line(np.array([[1.0, 2.0], [1.0, 3.0]]))).replace("3.0", '"north"'),
        "expected a number at position 2",
    ),
    (
        "text.kml",
        "<kml><LineString><coordinates>1,2 a,b</coordinates></LineString></kml>",
        "expected a number at tuple 2",
    ),
    (
        "nan.geojson",
        '{"type": "LineString", "coordinates": [[1, 2], [NaN, 3]]}',
        "finite coordinates",
    ),
    ("waypoints.txt", "x,y\n1,2\n3,4\n", r"\.geojson, \.json, \.kml, \.gpx, \.csv"),
    ("noext", "x,y\n1,2\n3,4\n", "no extension"),
    ("bad.json", '{"type": "LineString", "coordinates": [[1, 2],', "JSON error"),
    (
        "huge.json",
        '{"type": "LineString", "coordinates": [[1, 2], [1' + "0" * 400 + ", 3]]}",
        "expected a number at position 2",
    ),
    ("deep.json", "[" * 100_000 + "]" * 100_000, "JSON error"),
    ("bad.kml", "<kml><Placemark>", "parse error"),
    ("bad.gpx", "<gpx><trk></gpx>", "parse error"),
    (
        "points.geojson",
        json.dumps(
            {
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "properties": {},
                        "geometry": {"type": "Point", "coordinates": [1, 2]},
                    }
                ],
            }
        ),
        "got none .found Point",
    ),
    ("two.geojson", TWO_LINES, "got 2 LineStrings"),
    (
        "nols.kml",
        '<kml xmlns="http://www.opengis.net/kml/2.2"><Point><coordinates>1,2'
        "</coordinates></Point></kml>",
        "one KML LineString, got 0",
    ),
    (
        "nopts.gpx",
        '<gpx xmlns="http://www.topografix.com/GPX/1/1"><wpt lat="1" lon="2"/></gpx>',
        "got none",
    ),
    ("nolat.gpx", '<gpx><rte><rtept lon="1"/><rtept lat="1" lon="2"/></rte></gpx>', "lat and lon"),
    (
        "lat.geojson",
        json.dumps({"type": "LineString", "coordinates": [[1, 2], [3, 95]]}),
        r"lat in \[-90, 90\].*lat=95",
    ),
    ("lat.csv", "lat,lon\n60,22\n-91,22\n", r"lat\.csv:3: .*lat=-91"),
    (
        "lat.gpx",
        '<gpx><rte><rtept lat="1" lon="2"/><rtept lat="91" lon="2"/></rte></gpx>',
        "lat=91",
    ),
    ("cols.csv", "lon,alt\n1,2\n3,4\n", r"cols\.csv:1: expected a header with columns x,y"),
    ("both.csv", "x,y,lat,lon\n1,2,3,4\n5,6,7,8\n", "got both"),
    (
        "alt.geojson",
        json.dumps(
            {"type": "Feature", "properties": {"altitude_agl_m": "hi"}, "geometry": _line(LONLAT)}
        ),
        "altitude_agl_m",
    ),
]


@pytest.mark.parametrize(
    ("name", "text", "expected"), ERROR_CASES, ids=[case[0] for case in ERROR_CASES]
)
def test_errors_are_one_line_and_name_the_file(
    tmp_path: Path, name: str, text: str | None, expected: str
) -> None:
    path = tmp_path / name
    if text is not None:
        path.write_text(text, encoding="utf-8")
    with pytest.raises(InputError, match=expected) as info:
        read_waypoints(path)
    message = str(info.value)
    assert message.startswith(str(path))
    assert "\n" not in message
    assert info.value.__cause__ is None


def test_directory_is_an_input_error(tmp_path: Path) -> None:
    folder = tmp_path / "dir.csv"
    folder.mkdir()
    with pytest.raises(InputError, match=r"dir\.csv: cannot read"):
        read_waypoints(folder)


def test_non_utf8_csv(tmp_path: Path) -> None:
    path = tmp_path / "latin.csv"
    path.write_bytes(b"x,y\n1,2\n\xff\xfe,3\n")
    with pytest.raises(InputError, match=r"latin\.csv: expected UTF-8"):
        read_waypoints(path)
