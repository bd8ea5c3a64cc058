"""The reference map folder: grid poses, manifest, and reference views on demand.

`build_map` lays the reference grid along a planned path over an orthophoto,
checks that every view footprint lies on valid map data, and writes the folder
atomically (a temporary sibling, then a rename)::

    MAP/manifest.json        format_version, num_references, camera, grid,
                             georeference, ortho, path, sha256 of every part
    MAP/station_m.npy        (N,) float64 along-track station [m]
    MAP/lateral_index.npy    (N,) int16 lateral index (offset = l * spacing, + left)
    MAP/world_xyyaw.npy      (N, 3) float64 reference poses in the world frame
    MAP/views.npy            optional (N, H, W) uint8 cache of the rendered views

Views are rendered on demand by `ReferenceMap.render`; a warp costs well under
a millisecond, far less than the training step that consumes it.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.codes.encoder import Encoder, open_encoder
from geonav.errors import GeonavError, InputError
from geonav.files import atomic_dir, sha256_file
from geonav.geo.frames import WorldFrame
from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.imaging.camera import NadirCamera
from geonav.imaging.render import Renderer
from geonav.refmap.codestore import MANIFEST, check_encoder, dequantise
from geonav.refmap.grid import GridConfig, ReferenceGrid

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
_ARRAYS = ("station_m", "lateral_index", "world_xyyaw")
VIEWS = "views.npy"


def check_footprints(
    ortho: Orthophoto, grid: ReferenceGrid, camera: NadirCamera, altitude_m: float
) -> npt.NDArray[np.bool_]:
    """Which grid poses see only valid orthophoto data, (N,) bool.

    A pose passes when its four footprint corners lie inside the raster and the
    validity mask (alpha or nodata) is set at its corners, edge midpoints and centre.
    """
    corners = camera.footprint_world(grid.world_xyyaw, altitude_m)  # (N, 4, 2)
    mids = (corners + np.roll(corners, -1, axis=1)) / 2
    centre = grid.world_xyyaw[:, None, :2]
    pts = np.concatenate([corners, mids, centre], axis=1)  # (N, 9, 2)
    px = ortho.georef.px_from_world(pts.reshape(-1, 2))
    ok = ortho.georef.contains_px(px).reshape(len(grid), -1).all(axis=1)
    if ortho.has_mask:
        valid, step = ortho.read_valid_overview()
        ij = np.floor((px + 0.5) / step).astype(int)
        ij[:, 0] = np.clip(ij[:, 0], 0, valid.shape[1] - 1)
        ij[:, 1] = np.clip(ij[:, 1], 0, valid.shape[0] - 1)
        ok &= valid[ij[:, 1], ij[:, 0]].reshape(len(grid), -1).all(axis=1)
    return np.asarray(ok, dtype=bool)


def build_map(
    ortho_path: Path | str,
    path_file: Path | str | None,
    out_dir: Path | str,
    altitude_m: float = 40.0,
    grid_config: GridConfig | None = None,
    camera: NadirCamera | None = None,
    ortho_crs: str | None = None,
    cache_views: bool = False,
    overwrite: bool = False,
    progress: bool = False,
    area_file: Path | str | None = None,
    track_spacing_m: float | None = None,
) -> Path:
    """Build a reference map folder: a corridor along a path, or an area.

    Args:
        ortho_path: The orthophoto (GeoTIFF or image with world file).
        path_file: The planned path (GeoJSON, KML, GPX or CSV); None with `area_file`.
        out_dir: The map folder to write.
        altitude_m: Flight altitude above ground [m].
        grid_config: Grid spacing, lateral extent and heading.
        camera: The camera model.
        ortho_crs: CRS of an orthophoto whose file does not carry one.
        cache_views: Also render every view into ``views.npy``.
        overwrite: Replace an existing map folder.
        progress: Show progress bars.
        area_file: Cover this polygon instead (`geonav.refmap.area`): parallel tracks at
            the grid's heading (default: the polygon's long axis) joined into one path.
        track_spacing_m: Distance between an area's tracks (default: 2 lateral + spacing,
            their corridors abutting) [m].

    Returns:
        The map folder.

    Raises:
        InputError: Bad inputs, or a path whose views leave the orthophoto (the
            message names the first station outside).
    """
    out = Path(out_dir)
    if not (math.isfinite(altitude_m) and altitude_m > 0):
        raise InputError(f"--altitude: expected a positive number of metres, got {altitude_m}")
    if out.exists() and not overwrite:
        raise InputError(f"{out}: already exists (pass --overwrite to replace it)")
    cam = camera or NadirCamera()
    cfg = grid_config or GridConfig()
    ortho_path = Path(ortho_path)
    if (path_file is None) == (area_file is None):
        raise InputError("map build: give a planned path or an area (--area), one of them")
    area: dict[str, Any] | None = None
    with Orthophoto.open(ortho_path, crs=ortho_crs) as ortho:
        if area_file is not None:
            path, cfg, area = _area_path(Path(area_file), ortho.world, cfg, track_spacing_m)
            path_file = area_file
        else:
            waypoints = read_waypoints(path_file)  # type: ignore[arg-type]
            path = PathPolyline.from_waypoints(waypoints, ortho.world)
        grid = ReferenceGrid.along(path, cfg)
        ok = check_footprints(ortho, grid, cam, altitude_m)
        if not ok.all():
            i = int(np.argmin(ok))
            crs_xy = ortho.world.crs_from_world(grid.world_xyyaw[i, :2])[0]
            raise InputError(
                f"{path_file}: the path leaves the map {ortho_path.name}: the "
                f"{cam.footprint_m(altitude_m)[0]:.0f} m x {cam.footprint_m(altitude_m)[1]:.0f} m "
                f"view at station {grid.station_m[i]:.1f} m, lateral "
                f"{grid.lateral_index[i] * cfg.spacing_m:+.1f} m (x={crs_xy[0]:.2f}, "
                f"y={crs_xy[1]:.2f}) is outside its valid area ({int((~ok).sum())} of "
                f"{len(grid)} views are)"
            )
        with atomic_dir(out, overwrite=overwrite) as tmp:
            parts: dict[str, str] = {}
            for name in _ARRAYS:
                f = tmp / f"{name}.npy"
                np.save(f, getattr(grid, name))
                parts[f.name] = sha256_file(f)
            if cache_views:
                views = np.lib.format.open_memmap(
                    tmp / VIEWS,
                    mode="w+",
                    dtype=np.uint8,
                    shape=(len(grid), cam.height_px, cam.width_px),
                )
                Renderer(ortho, cam, altitude_m).render_batch(
                    grid.world_xyyaw, out=views, progress=progress, desc="cache views"
                )
                views.flush()
                del views
                parts[VIEWS] = sha256_file(tmp / VIEWS)
            manifest = _manifest(ortho, path, grid, cam, altitude_m, out, parts, str(path_file))
            manifest["ortho"]["crs_override"] = ortho_crs
            if area is not None:
                manifest["area"] = area
            (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    logger.info("wrote %s: %d reference poses along %.1f m", out, len(grid), path.length_m)
    return out


def _area_path(
    area_file: Path, world: WorldFrame, cfg: GridConfig, track_spacing_m: float | None
) -> tuple[PathPolyline, GridConfig, dict[str, Any]]:
    """An area's serpentine path, the grid at the tracks' heading, the manifest's entry."""
    from geonav.refmap.area import long_axis_deg, polygon_world, read_area, serpentine

    polygon = read_area(area_file)
    try:
        ring = polygon_world(polygon, world)
    except GeonavError:
        raise InputError(
            f"{area_file}: has lat/lon vertices, but the orthophoto is in a local frame "
            "without CRS; give x,y in the orthophoto's frame instead"
        ) from None
    heading = long_axis_deg(ring) if cfg.heading_deg is None else cfg.heading_deg
    spacing = (
        2.0 * cfg.lateral_steps * cfg.spacing_m + cfg.spacing_m
        if track_spacing_m is None
        else track_spacing_m
    )
    vertices, tracks = serpentine(ring, heading, spacing, cfg.lateral_steps * cfg.spacing_m)
    path = PathPolyline.from_world_xy(vertices, math.radians(heading))
    area = {
        "source": str(area_file),
        "polygon_world_xy": ring.tolist(),
        "tracks": tracks,
        "track_spacing_m": spacing,
        "heading_deg": heading,
        "area_km2": _shoelace(ring) * 1e-6,
    }
    return path, replace(cfg, heading_deg=heading), area


def _shoelace(xy: npt.NDArray[np.float64]) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _manifest(
    ortho: Orthophoto,
    path: PathPolyline,
    grid: ReferenceGrid,
    cam: NadirCamera,
    altitude_m: float,
    out: Path,
    parts: dict[str, str],
    path_source: str,
) -> dict[str, Any]:
    lateral_per_station = 2 * grid.config.lateral_steps + 1
    return {
        "format_version": FORMAT_VERSION,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "num_references": len(grid),
        "camera": {
            "model": "nadir_pinhole",
            "width_px": cam.width_px,
            "height_px": cam.height_px,
            "hfov_deg": cam.hfov_deg,
            "fx_px": cam.fx_px,
            "altitude_m": altitude_m,
            "gsd_m": cam.gsd_m(altitude_m),
        },
        "grid": {
            **grid.config.to_dict(),
            "num_stations": len(grid) // lateral_per_station,
            "lateral_per_station": lateral_per_station,
            "order": "station-major",
        },
        "georeference": ortho.world.to_dict(),
        "ortho": {
            "path": str(ortho.path.resolve()),
            "relpath": os.path.relpath(ortho.path.resolve(), out.resolve()),
            "size_bytes": ortho.path.stat().st_size,
            "sha256": sha256_file(ortho.path),
            "raster": ortho.georef.to_dict(),
        },
        "path": {
            "source": path_source,
            "length_m": path.length_m,
            "world_xy": path.world_xy.tolist(),
        },
        "parts": parts,
        "views_cache": VIEWS if VIEWS in parts else None,
    }


@dataclass
class ReferenceMap:
    """An opened map folder.

    Attributes:
        root: The folder.
        manifest: Its manifest.
        grid: The reference poses.
        camera: The camera model.
        altitude_m: Flight altitude of the reference views [m].
        ortho: The orthophoto, opened.
    """

    root: Path
    manifest: dict[str, Any]
    grid: ReferenceGrid
    camera: NadirCamera
    altitude_m: float
    ortho: Orthophoto
    _views: npt.NDArray[np.uint8] | None = None
    _renderer: Renderer | None = None
    _codes: npt.NDArray[np.generic] | None = None
    _code_scale: npt.NDArray[np.float32] | None = None

    @classmethod
    def open(cls, root: Path | str) -> ReferenceMap:
        """Open and verify a map folder.

        Raises:
            InputError: Missing or unreadable manifest, a newer format, a missing or
                altered part, or an orthophoto that cannot be found or has changed.
        """
        root = Path(root)
        mpath = root / MANIFEST
        if not mpath.is_file():
            raise InputError(f"{root}: expected a map folder with {MANIFEST}, found none")
        try:
            manifest = json.loads(mpath.read_text())
            version = int(manifest["format_version"])
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{mpath}: expected a geonav map manifest ({exc})") from None
        if version > FORMAT_VERSION:
            raise InputError(
                f"{mpath}: format_version {version} is newer than this geonav reads "
                f"({FORMAT_VERSION}); upgrade geonav"
            )

        check_encoder(root, manifest)
        for name, digest in manifest["parts"].items():
            f = root / name
            if not f.is_file():
                raise InputError(f"{f}: missing part of the map")
            if sha256_file(f) != digest:
                raise InputError(f"{f}: sha256 differs from the manifest (altered or damaged)")
        arrays = {n: np.load(root / f"{n}.npy") for n in _ARRAYS}
        g = manifest["grid"]
        heading = g["heading"]
        grid = ReferenceGrid(
            station_m=arrays["station_m"],
            lateral_index=arrays["lateral_index"],
            world_xyyaw=arrays["world_xyyaw"],
            config=GridConfig(
                spacing_m=g["spacing_m"],
                lateral_m=g["lateral_m"],
                heading_deg=None if heading == "tangent" else float(heading),
            ),
        )
        c = manifest["camera"]
        camera = NadirCamera(c["width_px"], c["height_px"], c["hfov_deg"])
        ortho = _open_ortho(root, manifest)
        views = None
        if manifest.get("views_cache"):
            views = np.load(root / manifest["views_cache"], mmap_mode="r")
        out = cls(root, manifest, grid, camera, float(c["altitude_m"]), ortho, views)
        codes = manifest.get("codes")
        if codes:
            out._codes = np.load(root / codes["file"], mmap_mode="r")
            if codes.get("scale_file"):
                out._code_scale = np.load(root / codes["scale_file"], mmap_mode="r")
            if out._codes.shape[0] != len(grid):
                raise InputError(
                    f"{root / codes['file']}: {out._codes.shape[0]} codes for "
                    f"{len(grid)} reference poses"
                )
        return out

    @property
    def has_codes(self) -> bool:
        """True once `geonav map train` has stored an encoder and codes."""
        return self._codes is not None

    def codes(self, index: slice | npt.ArrayLike = slice(None)) -> npt.NDArray[np.float32]:
        """Reference codes, dequantised to float32 (K, D), read from the memory map."""
        if self._codes is None:
            raise InputError(f"{self.root}: has no codes yet (run geonav map train)")

        idx = index if isinstance(index, slice) else np.asarray(index, dtype=np.intp)
        scale = None if self._code_scale is None else self._code_scale[idx]
        return dequantise(self._codes[idx], scale)

    @property
    def path(self) -> PathPolyline:
        """The map's path; an area map's (its tracks joined) has the tracks' heading.

        (`PathPolyline.heading_rad`: its tangent is that heading everywhere.)
        """
        heading = None
        if self.is_area:
            heading = math.radians(float(self.manifest["area"]["heading_deg"]))
        return PathPolyline.from_world_xy(np.asarray(self.manifest["path"]["world_xy"]), heading)

    @property
    def is_area(self) -> bool:
        """True for an area map (`geonav map build --area`: tracks joined into one path)."""
        return "area" in self.manifest

    @property
    def null_positions(self) -> npt.NDArray[np.float64]:
        """Where the references are, to tell views of other ground from a view's own.

        Stations along the path (N,) [m] on a corridor, world positions (N, 2) [m] on an
        area map (whose neighbouring tracks lie far apart along its path).
        """
        if self.is_area:
            return np.asarray(self.grid.world_xyyaw[:, :2], dtype=np.float64)
        return np.asarray(self.grid.station_m, dtype=np.float64)

    def window(self, station_m: float, half_width_m: float = 4.0) -> slice:
        """Reference poses within +-half_width of a station (a slice: binary search)."""
        return self.grid.window(station_m, half_width_m)

    def encoder(self, threads: int = 1) -> Encoder:
        """The map's encoder (onnxruntime or PCA; never torch)."""
        enc = self.manifest.get("encoder")
        if not enc:
            raise InputError(f"{self.root}: has no encoder yet (run geonav map train)")
        return open_encoder(self.root / enc["file"], threads=threads)

    def __len__(self) -> int:
        return len(self.grid)

    @property
    def renderer(self) -> Renderer:
        """The reference-view renderer (no relighting)."""
        if self._renderer is None:
            self._renderer = Renderer(self.ortho, self.camera, self.altitude_m)
        return self._renderer

    def view(self, index: int) -> npt.NDArray[np.uint8]:
        """Reference view `index`, uint8 (H, W): from the cache if there is one, else rendered."""
        if self._views is not None:
            return np.asarray(self._views[index])
        return self.renderer.render(self.grid.world_xyyaw[index])

    def views(self, indices: npt.ArrayLike, progress: bool = False) -> npt.NDArray[np.uint8]:
        """Reference views for indices, uint8 (K, H, W)."""
        idx = np.asarray(indices, dtype=np.intp)
        if self._views is not None:
            return np.asarray(self._views[idx])
        return self.renderer.render_batch(self.grid.world_xyyaw[idx], progress=progress)

    def close(self) -> None:
        """Close the orthophoto."""
        self.ortho.close()


VIEWS_IN_MEMORY_BYTES = 2 * 1024**3
"""A map whose views take more than this is encoded from views rendered as they are
indexed (`ViewsOnDemand`), not from all of them rendered at once."""


class ViewsOnDemand:
    """A map's views as an indexable sequence, each index rendering what it names.

    Indexed like the array of all views (an int, a slice, integer indices or a boolean
    mask over the views), or of views [start, stop) only; holds none of them, so a map of
    any size can be encoded batch by batch.
    """

    def __init__(self, refmap: ReferenceMap, start: int = 0, stop: int | None = None) -> None:
        self.refmap = refmap
        self.start = int(start)
        self.stop = len(refmap) if stop is None else int(stop)
        if not 0 <= self.start <= self.stop <= len(refmap):
            raise ValueError(f"views [{start}, {stop}) of a map of {len(refmap)}")

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, index: Any) -> npt.NDArray[np.uint8]:
        idx = np.arange(self.start, self.stop)
        if isinstance(index, slice):
            return self.refmap.views(idx[index])
        a = np.asarray(index)
        if a.dtype == bool:
            return self.refmap.views(idx[a])
        if a.ndim == 0:
            return self.refmap.views(idx[a][None])[0]
        return self.refmap.views(idx[a.astype(np.intp)])


def _open_ortho(root: Path, manifest: dict[str, Any]) -> Orthophoto:
    info = manifest["ortho"]
    candidates = [(root / info["relpath"]).resolve(), Path(info["path"])]
    found = next((p for p in candidates if p.is_file()), None)
    if found is None:
        raise InputError(f"{root / MANIFEST}: orthophoto not found at {info['path']}")
    if found.stat().st_size != info["size_bytes"]:
        raise InputError(f"{found}: differs from the orthophoto the map was built on")
    world = WorldFrame.from_dict(manifest["georeference"])
    return Orthophoto.open(found, world=world, crs=info.get("crs_override"))
