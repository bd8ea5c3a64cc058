"""An area map's reference tracks: parallel corridors that cover a polygon.

A region is covered by straight tracks at one heading, `track_spacing_m` apart, each
clipped to the polygon, and joined end to end into one serpentine path (track 0 forward,
track 1 back, ...). The map's reference grid is then laid along that path as along any
planned path (`geonav.refmap.grid.ReferenceGrid.along`), with every reference at the
tracks' heading, so the whole region is one station-major grid: a window query anywhere
is the same binary search as on a corridor, and the navigator finds the track under its
prediction by projecting onto the path. With `track_spacing_m` = 2 `lateral_m` +
`spacing_m` (the default) the tracks' lateral rows abut and every point of the polygon
is within `lateral_m` of a track.

The polygon: a GeoJSON Polygon (WGS84; a Feature or FeatureCollection holding one) or a
CSV of its vertices (`x,y` in the orthophoto's CRS, or `lat,lon`), as
`geonav.geo.waypoints` reads planned paths.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.geo.frames import WorldFrame
from geonav.geo.waypoints import Waypoints, read_waypoints

FloatArray = npt.NDArray[np.float64]


def _polygons(obj: Any) -> list[Any]:
    if not isinstance(obj, dict):
        return []
    kind = obj.get("type")
    if kind == "FeatureCollection":
        return [p for f in obj.get("features") or [] for p in _polygons(f)]
    if kind == "Feature":
        return _polygons(obj.get("geometry"))
    if kind == "Polygon":
        return [obj.get("coordinates")]
    return []


def read_area(path: Path | str) -> Waypoints:
    """The polygon of `path`: its outer ring as waypoints (``lonlat`` or ``xy``).

    Raises:
        InputError: No such file, not one GeoJSON Polygon (or a CSV of vertices), or fewer
            than 3 distinct vertices (one line naming the file).
    """
    path = Path(path)
    if path.suffix.lower() in (".geojson", ".json"):
        try:
            obj = json.loads(path.read_bytes())
        except FileNotFoundError:
            raise InputError(f"{path}: expected an area polygon file, got no such file") from None
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: expected a GeoJSON Polygon ({exc})") from None
        rings = _polygons(obj)
        if len(rings) != 1 or not isinstance(rings[0], list) or not rings[0]:
            raise InputError(f"{path}: expected exactly one GeoJSON Polygon, got {len(rings)}")
        try:
            coords = np.array([[float(p[0]), float(p[1])] for p in rings[0][0]], dtype=np.float64)
        except (TypeError, ValueError, IndexError):
            raise InputError(f"{path}: expected Polygon coordinates [[lon, lat], ...]") from None
        if not np.all(np.isfinite(coords)):
            raise InputError(f"{path}: expected finite Polygon coordinates")
        wp = Waypoints(kind="lonlat", coords=coords, source=path)
    else:
        wp = read_waypoints(path)
    ring = wp.coords
    if len(ring) > 1 and np.array_equal(ring[0], ring[-1]):
        ring = ring[:-1]
    if len(np.unique(ring, axis=0)) < 3:
        raise InputError(f"{path}: expected a polygon of at least 3 distinct vertices")
    return Waypoints(kind=wp.kind, coords=ring, source=path)


def polygon_world(waypoints: Waypoints, world: WorldFrame) -> FloatArray:
    """The polygon's vertices in the world frame (N, 2) [m]."""
    if waypoints.kind == "lonlat":
        return np.asarray(world.world_from_lonlat(waypoints.coords[:, 0], waypoints.coords[:, 1]))
    return np.asarray(world.world_from_crs(waypoints.coords))


def long_axis_deg(ring_xy: npt.ArrayLike) -> float:
    """The heading of the polygon's longer principal axis, CCW from east, in [0, 180) [deg]."""
    xy = np.asarray(ring_xy, dtype=np.float64)
    w, v = np.linalg.eigh(np.cov((xy - xy.mean(axis=0)).T))
    axis = v[:, int(np.argmax(w))]
    return math.degrees(math.atan2(axis[1], axis[0])) % 180.0


def _span(ring_uv: FloatArray, v0: float, v1: float) -> tuple[float, float] | None:
    """The polygon's extent in u within the band v0 <= v <= v1; None: it misses the band."""
    us = [float(u) for u, v in ring_uv if v0 <= v <= v1]  # vertices inside the band
    n = len(ring_uv)
    for i in range(n):  # and where its edges cross the band's two lines
        (u0, va), (u1, vb) = ring_uv[i], ring_uv[(i + 1) % n]
        for v in (v0, v1):
            if (va <= v < vb) or (vb <= v < va):
                us.append(u0 + (v - va) * (u1 - u0) / (vb - va))
    return (min(us), max(us)) if us else None


def serpentine(
    ring_xy: npt.ArrayLike, heading_deg: float, track_spacing_m: float, lateral_m: float
) -> tuple[FloatArray, int]:
    """The tracks covering a polygon, joined into one path: (vertices (M, 2), tracks).

    Tracks run at `heading_deg` (CCW from east), `track_spacing_m` apart, the first and
    the last `lateral_m` inside the polygon's extent across them (so their corridors reach
    its edges); each spans the part of the polygon within half a spacing of its line. A
    polygon narrower than one corridor gets one track along its middle.
    """
    if not (track_spacing_m > 0 and lateral_m >= 0):
        raise InputError("--track-spacing: expected a positive number of metres")
    xy = np.asarray(ring_xy, dtype=np.float64)
    h = math.radians(heading_deg)
    u_axis, v_axis = np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
    uv = np.column_stack([xy @ u_axis, xy @ v_axis])
    v_lo, v_hi = float(uv[:, 1].min()), float(uv[:, 1].max())
    width = v_hi - v_lo - 2.0 * lateral_m
    if width <= 0:
        lines = [0.5 * (v_lo + v_hi)]
    else:
        n = math.ceil(width / track_spacing_m - 1e-9) + 1
        lines = list(v_lo + lateral_m + np.arange(n) * track_spacing_m)
    vertices: list[FloatArray] = []
    tracks = 0
    half = 0.5 * track_spacing_m if len(lines) > 1 else max(lateral_m, 0.5 * (v_hi - v_lo))
    for v in lines:
        span = _span(uv, v - half, v + half)  # all of the polygon its corridor sees
        if span is None or span[1] - span[0] < 1e-6:
            continue
        u0, u1 = span if tracks % 2 == 0 else span[::-1]
        for u in (u0, u1):
            vertices.append(u * u_axis + v * v_axis)
        tracks += 1
    if tracks == 0:
        raise InputError("the area polygon has no extent along its tracks")
    return np.array(vertices), tracks
