"""The planned path: a world-frame polyline with arc-length stations.

Waypoints from any file `geonav.geo.waypoints` reads become a polyline in the
world frame (ENU metres). Position and tangent heading are functions of the
station s, the arc length along the path from its first vertex [m].
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from geonav.errors import GeonavError, InputError
from geonav.geo.frames import WorldFrame
from geonav.geo.waypoints import Waypoints

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PathPolyline:
    """A polyline in the world frame.

    Attributes:
        world_xy: Vertices (M, 2) [m], consecutive vertices distinct.
        station_m: Arc length of each vertex from the first (M,) [m].
        heading_rad: The heading its references look along, where that is one for the whole
            path (an area map's tracks, CCW from east [rad]): `tangent_yaw_at` returns it;
            None: the tangent of each segment.
    """

    world_xy: FloatArray
    station_m: FloatArray
    heading_rad: float | None = None

    def __post_init__(self) -> None:
        xy = np.asarray(self.world_xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2 or not np.all(np.isfinite(xy)):
            raise ValueError(f"world_xy must be finite (M >= 2, 2), got shape {xy.shape}")
        if np.any(np.diff(self.station_m) <= 0):
            raise ValueError("stations must increase strictly (repeated vertices?)")

    @classmethod
    def from_world_xy(
        cls, world_xy: npt.ArrayLike, heading_rad: float | None = None
    ) -> PathPolyline:
        """Build from world vertices (M, 2) [m]; repeated consecutive vertices are dropped."""
        xy = np.asarray(world_xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"world_xy must be (M, 2), got shape {xy.shape}")
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        xy = xy[keep]
        station = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        return cls(xy, station, heading_rad)

    @classmethod
    def from_waypoints(cls, waypoints: Waypoints, world: WorldFrame) -> PathPolyline:
        """Place waypoints in the world frame.

        Args:
            waypoints: From `geonav.geo.waypoints.read_waypoints`; ``lonlat`` waypoints are WGS84,
                ``xy`` waypoints are in the orthophoto's own CRS (or local frame).
            world: The map's world frame.

        Raises:
            InputError: lon/lat waypoints on a map without geodetic reference, or a path
                whose vertices collapse to fewer than two distinct points.
        """
        if waypoints.kind == "lonlat":
            try:
                xy = world.world_from_lonlat(waypoints.coords[:, 0], waypoints.coords[:, 1])
            except GeonavError:
                raise InputError(
                    f"{waypoints.source}: has lat/lon waypoints, but the orthophoto is in a local "
                    "frame without CRS; give x,y in the orthophoto's frame instead"
                ) from None
        else:
            xy = world.world_from_crs(waypoints.coords)
        path = cls.from_world_xy(xy)
        if len(path.world_xy) < 2 or path.length_m < 1e-6:
            raise InputError(f"{waypoints.source}: expected a path of non-zero length")
        return path

    @property
    def length_m(self) -> float:
        """Total length [m]."""
        return float(self.station_m[-1])

    def _segment(self, s: FloatArray) -> npt.NDArray[np.intp]:
        idx = np.searchsorted(self.station_m, s, side="right") - 1
        return np.clip(idx, 0, len(self.station_m) - 2)

    def point_at(self, station_m: npt.ArrayLike) -> FloatArray:
        """World (x, y) at stations (N,) -> (N, 2); stations outside [0, L] extrapolate."""
        s = np.atleast_1d(np.asarray(station_m, dtype=np.float64))
        i = self._segment(s)
        a, b = self.world_xy[i], self.world_xy[i + 1]
        t = (s - self.station_m[i]) / (self.station_m[i + 1] - self.station_m[i])
        result: FloatArray = a + t[:, None] * (b - a)
        return result

    def tangent_yaw_at(self, station_m: npt.ArrayLike) -> FloatArray:
        """Heading of the path at stations, CCW from east [rad], (N,).

        At a vertex the heading of the segment that starts there is used; with
        `heading_rad`, that heading everywhere.
        """
        s = np.atleast_1d(np.asarray(station_m, dtype=np.float64))
        if self.heading_rad is not None:
            return np.full(s.shape, self.heading_rad)
        i = self._segment(s)
        d = self.world_xy[i + 1] - self.world_xy[i]
        return np.arctan2(d[:, 1], d[:, 0])

    def project(self, world_xy: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Closest point on the path to each world point.

        Returns:
            station_m: (N,) station of the closest point [m].
            lateral_m: (N,) signed offset, positive to the left of the direction of travel [m].
        """
        p = np.atleast_2d(np.asarray(world_xy, dtype=np.float64))
        a, b = self.world_xy[:-1], self.world_xy[1:]
        d = b - a
        seg_len = np.linalg.norm(d, axis=1)
        rel = p[:, None, :] - a[None]
        t = np.clip(np.einsum("nsk,sk->ns", rel, d) / seg_len**2, 0.0, 1.0)
        closest = a[None] + t[..., None] * d[None]
        dist = np.linalg.norm(p[:, None, :] - closest, axis=2)
        k = np.argmin(dist, axis=1)
        rows = np.arange(len(p))
        station = self.station_m[k] + t[rows, k] * seg_len[k]
        cross = d[k, 0] * rel[rows, k, 1] - d[k, 1] * rel[rows, k, 0]
        lateral = np.sign(cross) * dist[rows, k]
        return station, lateral
