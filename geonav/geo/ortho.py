"""Orthophoto I/O: windowed reads of a georeferenced raster, and writing GeoTIFFs.

An orthophoto is a GeoTIFF in any projected or geographic CRS (RGB, RGBA,
greyscale, with alpha or nodata masks), or a PNG/JPEG/BMP with a world file
(.pgw/.jgw/.bpw/.wld) in a local metric frame. Both are read through rasterio,
always in windows: a view never loads the whole raster.

A height layer (metres above ground, for cast shadows) may sit beside the
orthophoto as ``<stem>.height.tif`` with the same size; `geonav world synth`
writes one.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt
import pyproj
import rasterio
import rasterio.errors
from rasterio.enums import ColorInterp, MaskFlags
from rasterio.windows import Window

from geonav.errors import InputError
from geonav.files import atomic_file
from geonav.geo.frames import RasterGeoref, WorldFrame, parse_crs

logger = logging.getLogger(__name__)

_RGB_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R BT.601 luma
_WORLD_FILE_SUFFIXES = {
    ".png": (".pgw", ".pngw"),
    ".jpg": (".jgw", ".jpgw"),
    ".jpeg": (".jgw", ".jpegw"),
    ".bmp": (".bpw", ".bmpw"),
}


@dataclass(frozen=True, slots=True)
class PxWindow:
    """A rectangle of raster pixels; may reach past the raster's edges.

    Attributes:
        col0: First column [px].
        row0: First row [px].
        width: Number of columns [px].
        height: Number of rows [px].
    """

    col0: int
    row0: int
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"window must be non-empty, got {self}")


def height_layer_path(ortho_path: Path) -> Path:
    """Where the optional height layer of an orthophoto lives: ``<stem>.height.tif``."""
    return ortho_path.with_name(ortho_path.stem + ".height.tif")


class Orthophoto:
    """A georeferenced raster opened for windowed reads.

    Use `Orthophoto.open`; close it (or use it as a context manager) when done.

    Attributes:
        path: The raster file.
        georef: Pixel <-> CRS <-> world transforms.
        has_mask: True when some pixels are invalid (alpha band or nodata).
        has_height: True when a height layer was found beside the raster.
    """

    def __init__(
        self,
        path: Path,
        dataset: Any,
        georef: RasterGeoref,
        height_dataset: Any | None,
    ) -> None:
        self.path = path
        self.georef = georef
        self._ds = dataset
        self._height_ds = height_dataset
        interp = list(dataset.colorinterp)
        colour = [i + 1 for i, c in enumerate(interp) if c != ColorInterp.alpha]
        self._bands = colour[:3] if len(colour) >= 3 else colour[:1]
        flags = dataset.mask_flag_enums
        self.has_mask = not all(f == [MaskFlags.all_valid] for f in flags)
        self.has_height = height_dataset is not None
        dtype = np.dtype(dataset.dtypes[self._bands[0] - 1])
        self._scale = 255.0 / 65535.0 if dtype == np.uint16 else 1.0

    @classmethod
    def open(
        cls,
        path: Path | str,
        world: WorldFrame | None = None,
        crs: str | None = None,
    ) -> Orthophoto:
        """Open an orthophoto.

        Args:
            path: GeoTIFF, or PNG/JPEG/BMP with a world file.
            world: The world frame to place it in; default: ENU at the raster's centre
                (or the local frame itself when the raster has no CRS).
            crs: Override or supply the raster's CRS (EPSG code, WKT or PROJ string),
                for example for an image whose world file is in a known projected CRS.

        Raises:
            InputError: Missing or unreadable file, no georeference, unknown CRS, an
                unsupported pixel type, or a height layer of the wrong size.
        """
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such orthophoto file")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
            try:
                ds = rasterio.open(path)
            except rasterio.errors.RasterioIOError as exc:
                raise InputError(
                    f"{path}: expected a GeoTIFF or an image with a world file, "
                    f"GDAL cannot read it ({str(exc).splitlines()[0]})"
                ) from None
        try:
            georef = _georef_of(path, ds, world, crs)
            dtype = np.dtype(ds.dtypes[0])
            if dtype not in (np.uint8, np.uint16):
                raise InputError(f"{path}: expected 8- or 16-bit pixels, got {dtype}")
            height_ds = _open_height(path, ds)
        except BaseException:
            ds.close()
            raise
        return cls(path, ds, georef, height_ds)

    @property
    def width_px(self) -> int:
        """Raster width [px]."""
        return self.georef.width_px

    @property
    def height_px(self) -> int:
        """Raster height [px]."""
        return self.georef.height_px

    @property
    def world(self) -> WorldFrame:
        """The world frame this raster is placed in."""
        return self.georef.world

    @property
    def gsd_m(self) -> float:
        """Ground sampling distance [m/px]."""
        return self.georef.gsd_m

    def close(self) -> None:
        """Release the file handles."""
        self._ds.close()
        if self._height_ds is not None:
            self._height_ds.close()

    def __enter__(self) -> Orthophoto:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _read(
        self, ds: Any, bands: list[int], window: PxWindow, fill: float = 0.0
    ) -> tuple[npt.NDArray[Any], npt.NDArray[np.bool_]]:
        """Read bands in a window that may reach past the raster, padding with `fill`."""
        c0, r0 = max(window.col0, 0), max(window.row0, 0)
        c1 = min(window.col0 + window.width, self.width_px)
        r1 = min(window.row0 + window.height, self.height_px)
        out = np.full((len(bands), window.height, window.width), fill, dtype=ds.dtypes[0])
        valid = np.zeros((window.height, window.width), dtype=bool)
        if c1 <= c0 or r1 <= r0:
            return out, valid
        win = Window(c0, r0, c1 - c0, r1 - r0)
        dst = (slice(r0 - window.row0, r1 - window.row0), slice(c0 - window.col0, c1 - window.col0))
        out[(slice(None), *dst)] = ds.read(bands, window=win)
        if ds is self._ds and self.has_mask:
            valid[dst] = ds.read_masks(bands[0], window=win) > 0
        else:
            valid[dst] = True
        return out, valid

    def read_rgb(self, window: PxWindow) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
        """Read a window as RGB.

        Returns:
            rgb: uint8 (H, W, 3); a greyscale raster is repeated into three channels,
                16-bit rasters are scaled to 8 bits; invalid pixels are 0.
            valid: bool (H, W), False outside the raster and where masked.
        """
        data, valid = self._read(self._ds, self._bands, window)
        if self._scale != 1.0:
            data = np.round(data.astype(np.float32) * self._scale)
        rgb = np.moveaxis(data, 0, -1).astype(np.uint8)
        if rgb.shape[2] == 1:
            rgb = np.repeat(rgb, 3, axis=2)
        rgb[~valid] = 0
        return np.ascontiguousarray(rgb), valid

    def read_gray(self, window: PxWindow) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        """Read a window as greyscale luma, float32 in [0, 255] (BT.601 weights).

        Returns:
            gray: float32 (H, W); invalid pixels are 0.
            valid: bool (H, W).
        """
        data, valid = self._read(self._ds, self._bands, window)
        if data.shape[0] == 3:
            gray = np.tensordot(_RGB_WEIGHTS, data.astype(np.float32), axes=1)
        else:
            gray = data[0].astype(np.float32)
        if self._scale != 1.0:
            gray *= self._scale
        gray[~valid] = 0.0
        return gray, valid

    def read_height(self, window: PxWindow) -> npt.NDArray[np.float32] | None:
        """Height above ground [m] in a window, float32 (H, W); None without a height layer."""
        if self._height_ds is None:
            return None
        data, _ = self._read(self._height_ds, [1], window)
        return data[0].astype(np.float32)

    def read_valid_overview(self, max_side_px: int = 1024) -> tuple[npt.NDArray[np.bool_], float]:
        """A decimated validity mask of the whole raster, for footprint checks.

        Returns:
            valid: bool (h, w), True where the raster has data.
            step_px: Raster pixels per overview pixel.
        """
        step = max(1.0, max(self.width_px, self.height_px) / max_side_px)
        shape = (max(1, round(self.height_px / step)), max(1, round(self.width_px / step)))
        if not self.has_mask:
            return np.ones(shape, dtype=bool), step
        mask = self._ds.read_masks(self._bands[0], out_shape=shape)
        return mask > 0, step


def _georef_of(path: Path, ds: Any, world: WorldFrame | None, crs: str | None) -> RasterGeoref:
    if ds.crs is None and ds.transform.is_identity and not _has_world_file(path):
        raise InputError(
            f"{path}: expected a georeferenced raster (a GeoTIFF with a CRS, or a world file "
            f"{'/'.join(_WORLD_FILE_SUFFIXES.get(path.suffix.lower(), ('.wld',)))} beside it), "
            "found neither"
        )
    if crs is not None:
        pcrs: pyproj.CRS | None = parse_crs(crs, source=f"{path}: --ortho-crs")
    elif ds.crs is not None:
        try:
            epsg = ds.crs.to_epsg()
            pcrs = pyproj.CRS.from_epsg(epsg) if epsg else pyproj.CRS.from_wkt(ds.crs.to_wkt())
        except pyproj.exceptions.CRSError:
            raise InputError(f"{path}: expected a CRS PROJ knows, got {ds.crs}") from None
    else:
        pcrs = None
    if pcrs is not None and not (pcrs.is_projected or pcrs.is_geographic):
        raise InputError(f"{path}: expected a projected or geographic CRS, got {pcrs.name}")
    t = ds.transform
    gdal = (t.a, t.b, t.c, t.d, t.e, t.f)
    if world is None:
        centre = RasterGeoref.from_gdal(gdal, ds.width, ds.height, WorldFrame(None))
        origin = centre.crs_from_px([(ds.width - 1) / 2, (ds.height - 1) / 2])[0]
        world = WorldFrame(pcrs, (float(origin[0]), float(origin[1])))
    elif world.crs is None and pcrs is not None:
        raise InputError(f"{path}: has a CRS but the world frame given is a local frame")
    elif world.crs is not None and pcrs is None:
        raise InputError(f"{path}: has no CRS, cannot be placed in a geodetic world frame")
    if pcrs is not None and world.crs is not None and pcrs != world.crs:
        world = world.in_crs(pcrs)  # a second orthophoto in another CRS, same ENU frame
    return RasterGeoref.from_gdal(gdal, ds.width, ds.height, world)


def _has_world_file(path: Path) -> bool:
    candidates = [*_WORLD_FILE_SUFFIXES.get(path.suffix.lower(), ()), ".wld", ".tfw"]
    return any(path.with_suffix(s).exists() for s in candidates)


def _open_height(path: Path, ds: Any) -> Any | None:
    hpath = height_layer_path(path)
    if not hpath.is_file() or hpath == path:
        return None
    try:
        hds = rasterio.open(hpath)
    except rasterio.errors.RasterioIOError:
        raise InputError(f"{hpath}: expected a height layer GeoTIFF, GDAL cannot read it") from None
    if (hds.width, hds.height) != (ds.width, ds.height):
        hds.close()
        raise InputError(
            f"{hpath}: expected a height layer of {ds.width}x{ds.height} px like {path.name}, "
            f"got {hds.width}x{hds.height}"
        )
    return hds


def write_geotiff(
    path: Path | str,
    image: npt.NDArray[Any],
    crs: pyproj.CRS | str | None,
    gdal_transform: tuple[float, float, float, float, float, float],
) -> Path:
    """Write an image as a tiled, compressed GeoTIFF, atomically (temporary name, then rename).

    Args:
        path: Output file.
        image: (H, W) or (H, W, C) array (uint8 RGB for an orthophoto, float32 for heights).
        crs: The CRS, or None for a local frame.
        gdal_transform: GDAL affine (a, b, c, d, e, f) mapping pixel corners to CRS coordinates.

    Returns:
        The path written.
    """
    path = Path(path)
    bands = image[None] if image.ndim == 2 else np.moveaxis(image, -1, 0)
    profile: dict[str, Any] = {
        "driver": "GTiff",
        "width": bands.shape[2],
        "height": bands.shape[1],
        "count": bands.shape[0],
        "dtype": bands.dtype.name,
        "crs": pyproj.CRS.from_user_input(crs).to_wkt() if crs is not None else None,
        "transform": rasterio.Affine(*gdal_transform),
        "tiled": True,
        "blockxsize": 256,
        "blockysize": 256,
        "compress": "deflate",
    }
    if bands.shape[0] == 3 and bands.dtype == np.uint8:
        profile["photometric"] = "RGB"
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp, rasterio.open(tmp, "w", **profile) as dst:
        dst.write(bands)
    return path
