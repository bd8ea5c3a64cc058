"""Planned-path files (GeoJSON, KML, GPX, CSV) read into `Waypoints`.

GeoJSON, KML and GPX give WGS84 (lon, lat) degrees. A CSV gives either metres (columns
`x,y`, in the orthophoto's own CRS / local frame) or degrees (`lat,lon`, `latitude,longitude`).
Per-vertex heights (GeoJSON/KML third coordinate, GPX `<ele>`) are ignored: they are not
above ground level. A GeoJSON Feature's `properties.altitude_agl_m` becomes `altitude_m`.
Every bad file raises `InputError` with a one-line message that names the file.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.files import atomic_file

logger = logging.getLogger(__name__)

Kind = Literal["lonlat", "xy"]
_LAT_NAMES = ("lat", "latitude")
_LON_NAMES = ("lon", "longitude")


def _err(path: Path, msg: str, line: int | None = None) -> InputError:
    """Build an InputError whose message is one line and starts with the file (and line)."""
    where = f"{path}:{line}" if line is not None else f"{path}"
    return InputError(" ".join(f"{where}: {msg}".split()))


def _short(value: object) -> str:
    """Quote a bad value for a message, cut to a readable length."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


@dataclass(frozen=True, slots=True)
class Waypoints:
    """A planned path read from a file.

    Attributes:
        source: The file the path was read from.
        kind: "lonlat" for WGS84 degrees (lon, lat); "xy" for metres in the orthophoto's
            own CRS / local frame.
        coords: Vertices, (lon, lat) [deg] or (x, y) [m], read-only. Shape: (N, 2), N >= 2.
        altitude_m: Flight altitude above ground [m] if the file gives one, else None.
    """

    source: Path
    kind: Kind
    coords: npt.NDArray[np.float64]
    altitude_m: float | None = None

    def __post_init__(self) -> None:
        """Check shape, count, finiteness and lon/lat range; store a read-only float64 copy."""
        if self.kind not in ("lonlat", "xy"):
            raise _err(self.source, f"expected kind 'lonlat' or 'xy', got {self.kind!r}")
        coords = np.array(self.coords, dtype=np.float64)  # a private, read-only copy
        if coords.ndim != 2 or coords.shape[1] != 2:
            raise _err(self.source, f"expected waypoints of shape (N, 2), got {coords.shape}")
        if coords.shape[0] < 2:
            raise _err(self.source, f"expected at least 2 waypoints, got {coords.shape[0]}")
        bad = np.flatnonzero(~np.isfinite(coords).all(axis=1))
        if bad.size:
            raise _err(
                self.source,
                f"expected finite coordinates, got {coords[bad[0]]} at point {bad[0] + 1}",
            )
        if self.kind == "lonlat":
            bad = np.flatnonzero((np.abs(coords[:, 0]) > 180.0) | (np.abs(coords[:, 1]) > 90.0))
            if bad.size:
                lon, lat = coords[bad[0]]
                raise _err(
                    self.source,
                    f"expected lon in [-180, 180] and lat in [-90, 90] deg, "
                    f"got lon={lon}, lat={lat} at point {bad[0] + 1}",
                )
        if self.altitude_m is not None and not math.isfinite(self.altitude_m):
            raise _err(self.source, f"expected a finite altitude [m], got {self.altitude_m}")
        coords.setflags(write=False)
        object.__setattr__(self, "coords", coords)


class _Parsed(NamedTuple):
    kind: Kind
    rows: list[tuple[float, float]]
    altitude_m: float | None
    what: str  # what the file should hold, for messages: "GeoJSON LineString"


def _number(path: Path, value: object, where: str) -> float:
    """A JSON/XML value as a float, or an InputError saying what was expected."""
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise _err(path, f"expected a number {where}, got {_short(value)}")
    try:
        return float(value)
    except (ValueError, OverflowError):  # OverflowError: a JSON integer beyond float range
        raise _err(path, f"expected a number {where}, got {_short(value)}") from None


def _geojson_lines(obj: Any, props: Any, found: list[str]) -> list[tuple[Any, Any]]:
    """Collect (coordinates, properties) of every LineString; note other types in `found`."""
    kind = obj.get("type") if isinstance(obj, dict) else None
    if kind == "FeatureCollection" and isinstance(obj.get("features"), list):
        return [ls for f in obj["features"] for ls in _geojson_lines(f, None, found)]
    if kind == "Feature":
        return _geojson_lines(obj.get("geometry"), obj.get("properties"), found)
    if kind == "GeometryCollection" and isinstance(obj.get("geometries"), list):
        return [ls for g in obj["geometries"] for ls in _geojson_lines(g, props, found)]
    if kind == "LineString":
        return [(obj.get("coordinates"), props)]
    if kind == "MultiLineString" and isinstance(obj.get("coordinates"), list):
        return [(part, props) for part in obj["coordinates"]]
    found.append(kind if isinstance(kind, str) else _short(obj))
    return []


def _parse_geojson(path: Path, data: bytes) -> _Parsed:
    try:
        found: list[str] = []
        lines = _geojson_lines(json.loads(data.decode("utf-8-sig")), None, found)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise _err(path, f"expected valid GeoJSON, got a JSON error: {exc}") from None
    if len(lines) != 1:
        others = ", ".join(found) or "nothing"
        got = f"{len(lines)} LineStrings" if lines else f"none (found {others})"
        raise _err(path, f"expected exactly one GeoJSON LineString, got {got}")
    coordinates, props = lines[0]
    if not isinstance(coordinates, list):
        raise _err(path, f"expected LineString coordinates as a list, got {_short(coordinates)}")
    rows = []
    for i, pos in enumerate(coordinates, 1):
        if not isinstance(pos, list) or len(pos) < 2:
            raise _err(
                path, f"expected position {i} as [lon, lat] or [lon, lat, alt], got {_short(pos)}"
            )
        rows.append(
            (_number(path, pos[0], f"at position {i}"), _number(path, pos[1], f"at position {i}"))
        )
    altitude = props.get("altitude_agl_m") if isinstance(props, dict) else None
    if altitude is not None:
        altitude = _number(path, altitude, "in properties.altitude_agl_m")
    return _Parsed("lonlat", rows, altitude, "GeoJSON LineString")


def _xml_root(path: Path, data: bytes, fmt: str) -> ET.Element:
    try:
        # NOTE(waypoints): S314 is about untrusted XML; these are the user's own local files.
        return ET.fromstring(data)  # noqa: S314
    except ET.ParseError as exc:
        raise _err(path, f"expected valid {fmt} XML, got a parse error: {exc}") from None


def _local(elem: ET.Element) -> str:
    """Tag without its namespace, so KML 2.2 / GPX 1.0 / GPX 1.1 / no namespace all match."""
    return elem.tag.rsplit("}", 1)[-1] if isinstance(elem.tag, str) else ""


def _parse_kml(path: Path, data: bytes) -> _Parsed:
    lines = [e for e in _xml_root(path, data, "KML").iter() if _local(e) == "LineString"]
    if len(lines) != 1:
        raise _err(path, f"expected exactly one KML LineString, got {len(lines)}")
    text = next((c.text or "" for c in lines[0] if _local(c) == "coordinates"), None)
    if text is None:
        raise _err(path, "expected <coordinates> in the KML LineString, got none")
    rows = []
    for i, tup in enumerate(re.sub(r"\s*,\s*", ",", text.strip()).split(), 1):
        parts = tup.split(",")
        if len(parts) not in (2, 3):
            raise _err(
                path, f"expected KML coordinates 'lon,lat[,alt]', got {_short(tup)} at tuple {i}"
            )
        rows.append(
            (_number(path, parts[0], f"at tuple {i}"), _number(path, parts[1], f"at tuple {i}"))
        )
    return _Parsed("lonlat", rows, None, "KML LineString")


def _parse_gpx(path: Path, data: bytes) -> _Parsed:
    root = _xml_root(path, data, "GPX")
    for parent, point, what in (("trk", "trkpt", "GPX track"), ("rte", "rtept", "GPX route")):
        groups = [e for e in root.iter() if _local(e) == parent]
        points = [p for g in groups for p in g.iter() if _local(p) == point]
        if not points:
            continue
        if len(groups) > 1:
            raise _err(path, f"expected exactly one GPX <{parent}>, got {len(groups)}")
        rows = []
        for i, p in enumerate(points, 1):
            lat, lon = p.get("lat"), p.get("lon")
            if lat is None or lon is None:
                raise _err(path, f"expected attributes lat and lon on <{point}> {i}")
            rows.append(
                (
                    _number(path, lon, f"in lon of <{point}> {i}"),
                    _number(path, lat, f"in lat of <{point}> {i}"),
                )
            )
        return _Parsed("lonlat", rows, None, what)
    raise _err(path, "expected GPX <trk>/<trkseg>/<trkpt> or <rte>/<rtept> points, got none")


def _csv_columns(path: Path, header: list[str], line: int) -> tuple[Kind, int, int, str]:
    """Pick (kind, first column, second column, names) from a CSV header row."""
    names = [h.strip().lower() for h in header]
    lat = [n for n in _LAT_NAMES if n in names]
    lon = [n for n in _LON_NAMES if n in names]
    has_xy = "x" in names and "y" in names
    if has_xy and (lat or lon):
        raise _err(path, f"expected either x,y or lat,lon columns, got both in {header}", line)
    if has_xy:
        return "xy", names.index("x"), names.index("y"), "x,y"
    if len(lat) == 1 and len(lon) == 1:
        return "lonlat", names.index(lon[0]), names.index(lat[0]), f"{lon[0]},{lat[0]}"
    raise _err(
        path,
        f"expected a header with columns x,y or lat,lon or latitude,longitude, got {header}",
        line,
    )


def _parse_csv(path: Path, data: bytes) -> _Parsed:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise _err(path, f"expected UTF-8 text, got: {exc}") from None
    columns: tuple[Kind, int, int, str] | None = None
    rows: list[tuple[float, float]] = []
    for line, raw in enumerate(text.splitlines(), 1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        try:
            row = next(csv.reader([raw]))
        except csv.Error as exc:
            raise _err(path, f"expected a CSV row, got: {exc}", line) from None
        if columns is None:
            columns = _csv_columns(path, row, line)
            continue
        kind, i, j, names = columns
        if len(row) <= max(i, j):
            raise _err(path, f"expected values in columns {names}, got {len(row)} fields", line)
        try:
            a, b = float(row[i]), float(row[j])
        except ValueError:
            raise _err(
                path,
                f"expected numbers in columns {names}, "
                f"got {_short(row[i].strip())}, {_short(row[j].strip())}",
                line,
            ) from None
        if not (math.isfinite(a) and math.isfinite(b)):
            bad = row[i] if not math.isfinite(a) else row[j]
            raise _err(
                path, f"expected finite numbers in columns {names}, got {_short(bad.strip())}", line
            )
        if kind == "lonlat" and not (abs(a) <= 180.0 and abs(b) <= 90.0):
            raise _err(
                path,
                f"expected lon in [-180, 180] and lat in [-90, 90] deg, got lon={a}, lat={b}",
                line,
            )
        rows.append((a, b))
    if columns is None:
        raise _err(path, "expected a CSV header row (x,y or lat,lon), got none")
    return _Parsed(columns[0], rows, None, f"CSV file with columns {columns[3]}")


_READERS: dict[str, Callable[[Path, bytes], _Parsed]] = {
    ".geojson": _parse_geojson,
    ".json": _parse_geojson,
    ".kml": _parse_kml,
    ".gpx": _parse_gpx,
    ".csv": _parse_csv,
}


def read_waypoints(path: Path | str) -> Waypoints:
    """Read a planned path from a GeoJSON, KML, GPX or CSV file, chosen by extension.

    Consecutive exactly-equal points are dropped; at least 2 must remain.

    Args:
        path: A `.geojson`/`.json`, `.kml`, `.gpx` or `.csv` file (extension case-insensitive).

    Returns:
        The waypoints: (lon, lat) WGS84 degrees, or (x, y) metres for a CSV with x,y columns.

    Raises:
        InputError: The file is missing, unreadable, empty, malformed, has an unknown
            extension, non-finite or out-of-range values, or fewer than 2 distinct points.
    """
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise _err(
            path,
            f"expected a waypoint file ending in {', '.join(_READERS)}, "
            f"got {path.suffix or 'no extension'!r}",
        )
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise _err(path, "expected an existing waypoint file, got no such file") from None
    except OSError as exc:
        raise _err(path, f"cannot read waypoint file: {exc.strerror or exc}") from None
    if not data.strip():
        raise _err(path, "expected waypoints, got an empty file")
    parsed = reader(path, data)
    coords = np.array(parsed.rows, dtype=np.float64).reshape(-1, 2)
    if coords.shape[0] > 1:
        keep = np.concatenate(([True], np.any(coords[1:] != coords[:-1], axis=1)))
        if not keep.all():
            logger.debug("%s: dropped %d repeated points", path, int((~keep).sum()))
        coords = coords[keep]
    if coords.shape[0] < 2:
        raise _err(
            path, f"expected a {parsed.what} with at least 2 distinct points, got {coords.shape[0]}"
        )
    waypoints = Waypoints(path, parsed.kind, coords, parsed.altitude_m)
    logger.debug("%s: read %d %s waypoints", path, coords.shape[0], parsed.kind)
    return waypoints


def write_waypoints_csv(path: Path | str, coords_xy: npt.NDArray[np.float64]) -> Path:
    """Write (x, y) waypoints as a CSV with header `x,y`, atomically (temp file + rename).

    Values are written with full float precision, so `read_waypoints` gives them back exactly.

    Args:
        path: The `.csv` file to write; its folder must exist. Replaced if it exists.
        coords_xy: Vertices in metres, in the orthophoto's own CRS / local frame.

    Shape:
        coords_xy: (N, 2), N >= 2.

    Returns:
        The path written.

    Raises:
        InputError: The path does not end in `.csv`, the coordinates are not a finite
            (N, 2) array with N >= 2, or the file cannot be written.
    """
    path = Path(path)
    if path.suffix.lower() != ".csv":
        raise _err(path, f"expected a path ending in .csv, got {path.suffix or 'none'!r}")
    coords = Waypoints(path, "xy", coords_xy).coords  # validates shape, N >= 2, finite
    try:
        with atomic_file(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(["x", "y"])
            writer.writerows([repr(float(x)), repr(float(y))] for x, y in coords)
    except OSError as exc:
        raise _err(path, f"cannot write waypoint CSV: {exc.strerror or exc}") from None
    logger.debug("%s: wrote %d xy waypoints", path, coords.shape[0])
    return path
