"""Geo frames: the orthophoto's CRS, the local ENU world frame, and raster pixels.

Three frames meet here:

- `crs`: the orthophoto's own coordinate reference system (for example UTM
  metres, or degrees for a geographic CRS). What the CLI takes as X, Y.
- `world`: a local East-North-Up tangent plane in metres, with its origin at
  the map origin (the orthophoto's centre, ellipsoidal height 0). Every pose,
  path and covariance inside geonav lives here. For an orthophoto in a local
  metric frame (an image with a world file and no CRS) there is no geodetic
  reference, and `world` is that local frame itself.
- `map_px`: raster pixel coordinates, u (column) right and v (row) down, with
  pixel centres at integers (OpenCV's convention; GDAL's affine maps pixel
  corners, so the half-pixel shift is applied here and nowhere else).

Geodetic <-> ENU goes through pyproj only (a `cart` + `topocentric` pipeline on
WGS84), so datum shifts between the CRS and WGS84 are PROJ's business.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import numpy.typing as npt
import pyproj
from pyproj.exceptions import CRSError

from geonav.errors import GeonavError, InputError

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

_WGS84_LONLAT = pyproj.CRS.from_epsg(4326)


def parse_crs(text: str, *, source: str = "CRS") -> pyproj.CRS:
    """Parse a CRS from EPSG code, WKT or PROJ string.

    Args:
        text: For example ``"EPSG:32634"``, a WKT string, or ``"+proj=utm +zone=34"``.
        source: What to name in the error message (a file or an option).

    Raises:
        InputError: The text is not a CRS PROJ knows.
    """
    try:
        return pyproj.CRS.from_user_input(text)
    except CRSError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "unknown"
        raise InputError(f"{source}: expected a known CRS, got {text!r} ({first})") from None


class WorldFrame:
    """The local ENU world frame and its link to the orthophoto's CRS.

    Args:
        crs: The CRS that `crs` coordinates are given in; None for a local metric frame,
            where world coordinates are the local coordinates themselves.
        origin_crs_xy: The world origin in CRS coordinates (ignored for a local frame).
    """

    def __init__(self, crs: pyproj.CRS | None, origin_crs_xy: tuple[float, float] = (0.0, 0.0)):
        if not all(np.isfinite(origin_crs_xy)):
            raise ValueError(f"origin must be finite, got {origin_crs_xy=}")
        self.crs = crs
        self.origin_crs_xy = (float(origin_crs_xy[0]), float(origin_crs_xy[1]))
        self._origin_lonlat = (0.0, 0.0)
        self._crs_to_lonlat: pyproj.Transformer | None = None
        self._lonlat_to_enu: pyproj.Transformer | None = None
        if crs is None:
            return
        self._crs_to_lonlat = pyproj.Transformer.from_crs(crs, _WGS84_LONLAT, always_xy=True)
        lon0, lat0 = self._crs_to_lonlat.transform(*self.origin_crs_xy, errcheck=True)
        self._origin_lonlat = (float(lon0), float(lat0))
        self._lonlat_to_enu = pyproj.Transformer.from_pipeline(
            "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad"
            " +step +proj=cart +ellps=WGS84"
            f" +step +proj=topocentric +ellps=WGS84 +lon_0={lon0!r} +lat_0={lat0!r} +h_0=0"
        )

    def __repr__(self) -> str:
        name = self.crs.to_string() if self.crs is not None else "local"
        return f"WorldFrame(crs={name}, origin_crs_xy={self.origin_crs_xy})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, WorldFrame):
            return NotImplemented
        return self.crs == other.crs and self.origin_crs_xy == other.origin_crs_xy

    __hash__ = None  # type: ignore[assignment]

    @property
    def is_geodetic(self) -> bool:
        """True when the frame is tied to the Earth (the orthophoto has a CRS)."""
        return self.crs is not None

    @property
    def origin_lonlat_deg(self) -> tuple[float, float]:
        """WGS84 (longitude, latitude) of the world origin, degrees."""
        self._require_geodetic()
        return self._origin_lonlat

    def _require_geodetic(self) -> pyproj.Transformer:
        if self._lonlat_to_enu is None:
            raise GeonavError(
                "this map is in a local metric frame (no CRS): geodetic coordinates are undefined"
            )
        return self._lonlat_to_enu

    def world_from_lonlat(self, lon_deg: npt.ArrayLike, lat_deg: npt.ArrayLike) -> FloatArray:
        """WGS84 longitude/latitude (degrees) on the ground -> world (east, north) metres.

        Shape:
            Inputs broadcast to (N,); output (N, 2).
        """
        enu = self._require_geodetic()
        lon = np.atleast_1d(np.asarray(lon_deg, dtype=np.float64))
        lat = np.atleast_1d(np.asarray(lat_deg, dtype=np.float64))
        e, n, _ = enu.transform(lon, lat, np.zeros_like(lon))
        return np.column_stack([e, n])

    def lonlat_from_world(self, world_xy: npt.ArrayLike) -> FloatArray:
        """World (east, north) metres on the ground plane -> WGS84 (lon, lat) degrees, (N, 2)."""
        enu = self._require_geodetic()
        xy = np.atleast_2d(np.asarray(world_xy, dtype=np.float64))
        # The ground is the ellipsoid (h = 0), which falls below the tangent plane by about
        # d^2 / 2R: take its up coordinate from a first pass, then invert exactly.
        lon, lat, _ = enu.transform(xy[:, 0], xy[:, 1], np.zeros(len(xy)), direction="INVERSE")
        _, _, up = enu.transform(lon, lat, np.zeros(len(xy)))
        lon, lat, _ = enu.transform(xy[:, 0], xy[:, 1], up, direction="INVERSE")
        return np.column_stack([lon, lat])

    def world_from_crs(self, crs_xy: npt.ArrayLike) -> FloatArray:
        """CRS coordinates -> world (east, north) metres.

        Shape:
            crs_xy: (N, 2) or (2,); output (N, 2).
        """
        xy = np.atleast_2d(np.asarray(crs_xy, dtype=np.float64))
        if self._crs_to_lonlat is None:
            return xy.copy()
        lon, lat = self._crs_to_lonlat.transform(xy[:, 0], xy[:, 1])
        return self.world_from_lonlat(lon, lat)

    def crs_from_world(self, world_xy: npt.ArrayLike) -> FloatArray:
        """World (east, north) metres -> CRS coordinates, (N, 2)."""
        xy = np.atleast_2d(np.asarray(world_xy, dtype=np.float64))
        if self._crs_to_lonlat is None:
            return xy.copy()
        lonlat = self.lonlat_from_world(xy)
        x, y = self._crs_to_lonlat.transform(lonlat[:, 0], lonlat[:, 1], direction="INVERSE")
        return np.column_stack([x, y])

    def in_crs(self, crs: pyproj.CRS) -> WorldFrame:
        """The same ENU frame, entered from another CRS (a second orthophoto's)."""
        lon0, lat0 = self.origin_lonlat_deg
        to_crs = pyproj.Transformer.from_crs(_WGS84_LONLAT, crs, always_xy=True)
        x0, y0 = to_crs.transform(lon0, lat0, errcheck=True)
        return WorldFrame(crs, (float(x0), float(y0)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (what a map manifest stores)."""
        out: dict[str, Any] = {
            "frame": "enu" if self.crs is not None else "local",
            "crs_wkt": self.crs.to_wkt() if self.crs is not None else None,
            "epsg": self.crs.to_epsg() if self.crs is not None else None,
            "origin_crs_xy": list(self.origin_crs_xy),
        }
        if self.crs is not None:
            lon0, lat0 = self.origin_lonlat_deg
            out.update(origin_lon_deg=lon0, origin_lat_deg=lat0, origin_h_m=0.0)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WorldFrame:
        """Inverse of `to_dict`."""
        crs = pyproj.CRS.from_wkt(d["crs_wkt"]) if d.get("crs_wkt") else None
        ox, oy = d.get("origin_crs_xy", (0.0, 0.0))
        return cls(crs=crs, origin_crs_xy=(float(ox), float(oy)))


class RasterGeoref:
    """Pixel <-> CRS <-> world for one raster.

    Args:
        crs_A_px: 2x3 affine from pixel coordinates (centres at integers) to CRS coordinates.
        width_px: Raster width.
        height_px: Raster height.
        world: The world frame the raster is placed in.
    """

    def __init__(
        self, crs_A_px: npt.ArrayLike, width_px: int, height_px: int, world: WorldFrame
    ) -> None:
        a = np.asarray(crs_A_px, dtype=np.float64)
        if a.shape != (2, 3) or not np.all(np.isfinite(a)):
            raise ValueError(f"crs_A_px must be a finite 2x3 affine, got {a!r}")
        if abs(np.linalg.det(a[:, :2])) < 1e-300:
            raise ValueError(f"crs_A_px is singular: {a!r}")
        inv = np.linalg.inv(a[:, :2])
        self.crs_A_px: FloatArray = a
        self.px_A_crs: FloatArray = np.hstack([inv, -inv @ a[:, 2:]])
        self.width_px = int(width_px)
        self.height_px = int(height_px)
        self.world = world

    @classmethod
    def from_gdal(
        cls,
        gdal_transform: tuple[float, float, float, float, float, float],
        width_px: int,
        height_px: int,
        world: WorldFrame,
    ) -> RasterGeoref:
        """Build from a GDAL/rasterio affine (a, b, c, d, e, f), which maps pixel corners."""
        a, b, c, d, e, f = gdal_transform
        corner = np.array([[a, b, c], [d, e, f]], dtype=np.float64)
        # Pixel centre (u, v) is corner (u + 0.5, v + 0.5).
        centre = corner.copy()
        centre[:, 2] = corner[:, :2] @ np.array([0.5, 0.5]) + corner[:, 2]
        return cls(centre, width_px, height_px, world)

    def crs_from_px(self, px: npt.ArrayLike) -> FloatArray:
        """Pixel (u, v) -> CRS (x, y); (N, 2) -> (N, 2)."""
        uv = np.atleast_2d(np.asarray(px, dtype=np.float64))
        result: FloatArray = uv @ self.crs_A_px[:, :2].T + self.crs_A_px[:, 2]
        return result

    def px_from_crs(self, crs_xy: npt.ArrayLike) -> FloatArray:
        """CRS (x, y) -> pixel (u, v); (N, 2) -> (N, 2)."""
        xy = np.atleast_2d(np.asarray(crs_xy, dtype=np.float64))
        result: FloatArray = xy @ self.px_A_crs[:, :2].T + self.px_A_crs[:, 2]
        return result

    def world_from_px(self, px: npt.ArrayLike) -> FloatArray:
        """Pixel (u, v) -> world (east, north) metres."""
        return self.world.world_from_crs(self.crs_from_px(px))

    def px_from_world(self, world_xy: npt.ArrayLike) -> FloatArray:
        """World (east, north) metres -> pixel (u, v)."""
        return self.px_from_crs(self.world.crs_from_world(world_xy))

    @property
    def gsd_m(self) -> float:
        """Ground sampling distance, world metres per pixel at the raster centre (u, v mean)."""
        c = np.array([(self.width_px - 1) / 2, (self.height_px - 1) / 2])
        w = self.world_from_px(np.array([c, c + [1.0, 0.0], c + [0.0, 1.0]]))
        return float((np.linalg.norm(w[1] - w[0]) + np.linalg.norm(w[2] - w[0])) / 2)

    def contains_px(self, px: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """True for pixel coordinates inside the raster's outer edge, (N,)."""
        uv = np.atleast_2d(np.asarray(px, dtype=np.float64))
        return (
            (uv[:, 0] >= -0.5)
            & (uv[:, 0] <= self.width_px - 0.5)
            & (uv[:, 1] >= -0.5)
            & (uv[:, 1] <= self.height_px - 0.5)
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (what a map manifest stores)."""
        return {
            "crs_A_px": self.crs_A_px.tolist(),
            "width_px": self.width_px,
            "height_px": self.height_px,
            "gsd_m": self.gsd_m,
            "world": self.world.to_dict(),
        }
