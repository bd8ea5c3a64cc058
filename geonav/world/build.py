"""The procedural world on disk: `geonav world synth`.

`write_world` runs the generator of `geonav.world.synth` and writes what a real
survey would hand over: an RGB GeoTIFF in a projected CRS, its height layer
beside it (``<stem>.height.tif``, metres above ground, for cast shadows) and a
planned path (``<stem>.path.csv``, x,y in the orthophoto's CRS).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geonav.errors import InputError
from geonav.geo.ortho import height_layer_path, write_geotiff
from geonav.geo.waypoints import write_waypoints_csv
from geonav.world.synth import synth_world

logger = logging.getLogger(__name__)
SYNTH_CRS = "EPSG:32634"
"""CRS of the procedural world (UTM 34N), so that it exercises the full geodetic chain."""
SYNTH_TOP_LEFT = (580000.0, 6698000.0)
"""Top-left corner of the procedural world in SYNTH_CRS [m]."""


@dataclass(frozen=True, slots=True)
class WorldFiles:
    """The files `write_world` writes."""

    ortho: Path
    """RGB GeoTIFF."""
    height: Path
    """Height layer beside it, ``<stem>.height.tif`` [m above ground]."""
    path: Path
    """Planned path, CSV with columns x,y in the orthophoto's CRS."""


def write_world(
    out: Path | str,
    size_m: tuple[float, float] = (600.0, 400.0),
    seed: int = 0,
    epoch: int = 0,
    gsd_m: float = 0.15,
) -> WorldFiles:
    """Generate a procedural world and write it as GeoTIFFs and a path CSV.

    Args:
        out: Output GeoTIFF (``.tif``); the height layer and path go beside it.
        size_m: Extent (east, north) [m].
        seed: Layout seed.
        epoch: Another date of the same place (0 = base).
        gsd_m: Ground sampling distance [m/px].

    Returns:
        The files written.
    """
    out = Path(out)
    if out.suffix.lower() not in (".tif", ".tiff"):
        raise InputError(f"{out}: expected an output file name ending in .tif")
    try:
        world = synth_world(size_m=size_m, seed=seed, gsd_m=gsd_m, epoch=epoch)
    except ValueError as exc:
        raise InputError(f"{out}: {exc}") from None
    x0, y0 = SYNTH_TOP_LEFT
    gdal = (world.gsd_m, 0.0, x0, 0.0, -world.gsd_m, y0)
    ortho = write_geotiff(out, world.rgb, SYNTH_CRS, gdal)
    height = write_geotiff(height_layer_path(out), world.height_m, SYNTH_CRS, gdal)
    # Pixel centres at integers: CRS = corner + (px + 0.5) * gsd.
    xy = np.column_stack(
        [
            x0 + (world.path_px[:, 0] + 0.5) * world.gsd_m,
            y0 - (world.path_px[:, 1] + 0.5) * world.gsd_m,
        ]
    )
    path = write_waypoints_csv(out.with_name(out.stem + ".path.csv"), xy)
    logger.info(
        "wrote %s (%d x %d px), %s, %s",
        ortho,
        world.rgb.shape[1],
        world.rgb.shape[0],
        height.name,
        path.name,
    )
    return WorldFiles(ortho, height, path)
