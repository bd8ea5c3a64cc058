"""Seeded procedural "satellite orthophoto" of farmland and suburb: the default world.

`synth_world` paints a nadir RGB image with roads, houses, a shop and its car park, a
farmyard, fields with crop rows, grass, trees and cars, and a height layer [m] from which
another module casts shadows (none are baked into the colours). The layout comes from
`seed`; `epoch` is another date of the same place, seeded by (seed, epoch). Positions are
metres, x east from the west edge and y south from the north edge; pixel (col, row) =
(x, y) / gsd - 0.5, so pixel centres sit at integers.

The painting runs in stages, one module each: the canvas and its primitives
(`geonav.world.canvas`), the land use (`geonav.world.zones`), then what is stamped over it
(`geonav.world.stamps`).
"""

from __future__ import annotations

import logging
import math
import operator
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from geonav.world.canvas import (
    F64,
    GRASS,
    SOIL,
    Building,
    Canvas,
    Rng,
    Slot,
    Tree,
    Xy,
    corners,
    octave_noise,
    paint_surface,
    seeded_rng,
    texture,
)
from geonav.world.stamps import finish, paint_roads, paint_roof, paint_trees, park_cars
from geonav.world.zones import farm, paint_fields, shop, suburb, tree_rows, woods

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class SynthWorld:
    """A synthetic orthophoto with its height layer and a planned flight path.

    Shape:
        rgb: (H, W, 3) uint8, row 0 = north edge, column 0 = west edge.
        height_m: (H, W) float32, height above ground [m], ground = 0.
        path_px: (N, 2) float64, vertices as (col, row) pixels, pixel centres at integers.
    """

    rgb: npt.NDArray[np.uint8]
    """Nadir colour image, no shadows baked in."""
    height_m: npt.NDArray[np.float32]
    """Height of buildings, trees and cars above ground [m]."""
    gsd_m: float
    """Ground sample distance [m/px], square pixels."""
    path_px: npt.NDArray[np.float64]
    """Planned flight path polyline [px]."""

    def __post_init__(self) -> None:
        """Check shapes, dtypes and the gsd."""
        rgb, hgt, path = self.rgb, self.height_m, self.path_px
        if rgb.dtype != np.uint8 or hgt.dtype != np.float32 or rgb.shape != (*hgt.shape, 3):
            raise ValueError(
                f"need rgb (H, W, 3) uint8 and height_m (H, W) float32, got "
                f"{rgb.shape} {rgb.dtype} and {hgt.shape} {hgt.dtype}"
            )
        if path.dtype != np.float64 or path.ndim != 2 or path.shape[1] != 2:
            raise ValueError(f"path_px must be (N, 2) float64, got {path.shape} {path.dtype}")
        if not (math.isfinite(self.gsd_m) and self.gsd_m > 0):
            raise ValueError(f"gsd_m must be positive and finite, got {self.gsd_m!r}")


def _flight_path(size: Xy, margin: float, rng: Rng) -> F64:
    """A closed loop round the middle, or a zig-zag where that is too short; vertices [m]."""
    w, h = size
    rx, ry, n = (w - 2 * margin) / 2, (h - 2 * margin) / 2, int(rng.integers(4, 8))
    target = rng.uniform(1.35, 1.75) * w
    ang = 2 * math.pi * (np.arange(n) + rng.uniform(-0.2, 0.2, n)) / n + rng.uniform(0, 2 * math.pi)
    c, s = np.cos(ang), np.sin(ang)  # on a squircle inscribed in the allowed box
    unit = np.stack([np.sign(c) * np.sqrt(np.abs(c)), np.sign(s) * np.sqrt(np.abs(s))], 1)
    loop = np.vstack([unit, unit[:1]]) * rng.uniform(0.8, 1.0, (n + 1, 1)) * (rx, ry)
    loop[-1] = loop[0]
    length = float(np.hypot(*np.diff(loop, axis=0).T).sum())
    if length >= 1.2 * w:
        return loop * min(1.0, target / length) + (w / 2, h / 2)
    dy = math.sqrt(max((target / 7) ** 2 - (2 * rx / 7) ** 2, 0.0)) / 2
    zig = np.stack([np.linspace(-rx, rx, 8), min(dy, ry) * (-1.0) ** np.arange(8)], 1)
    return zig + (w / 2, h / 2)


def synth_world(
    size_m: tuple[float, float] = (600.0, 400.0),
    seed: int = 0,
    gsd_m: float = 0.15,
    epoch: int = 0,
    path_margin_m: float = 50.0,
) -> SynthWorld:
    """Generate a seeded synthetic orthophoto with heights and a planned flight path.

    Args:
        size_m: World extent (width east-west, height north-south) [m].
        seed: Seed of the layout; the same arguments give bit-identical arrays.
        gsd_m: Ground sample distance [m/px].
        epoch: Acquisition date, 0 = base; k > 0 keeps roads, field boundaries and most
            buildings and changes crops, cars, a few buildings and trees, the season's tone
            and some road patches.
        path_margin_m: Least distance of the flight path from every edge [m].

    Returns:
        The world, W = round(width / gsd_m) by H = round(height / gsd_m) pixels, with a
        path of 5 to 8 vertices (a loop repeats its first vertex).

    Raises:
        ValueError: On a non-positive or non-finite size, gsd or margin, a negative epoch,
            or a world narrower than 2 * path_margin_m + 20 m on a side.
    """
    try:
        w, h = (float(v) for v in size_m)
    except (TypeError, ValueError) as err:
        raise ValueError(f"size_m must be (width, height) in metres, got {size_m!r}") from err
    if not all(math.isfinite(v) and v > 0 for v in (w, h)):
        raise ValueError(f"size_m must be positive and finite, got {size_m!r}")
    if not (math.isfinite(gsd_m) and 0 < gsd_m <= min(w, h) / 16):
        raise ValueError(f"gsd_m must be positive, finite and give 16+ px a side, got {gsd_m!r}")
    if operator.index(epoch) < 0:
        raise ValueError(f"epoch must be >= 0, got {epoch!r}")
    if not (math.isfinite(path_margin_m) and path_margin_m >= 0):
        raise ValueError(f"path_margin_m must be finite and >= 0, got {path_margin_m!r}")
    if min(w, h) < 2 * path_margin_m + 20:
        raise ValueError(
            f"world {w:g} x {h:g} m is too small for path_margin_m="
            f"{path_margin_m:g}: each side must be at least 2 * margin + 20 = "
            f"{2 * path_margin_m + 20:g} m"
        )
    seed, t0, size = operator.index(seed), time.perf_counter(), (w, h)
    w_px, h_px = round(w / gsd_m), round(h / gsd_m)
    rng_n = seeded_rng(seed, 2)
    noise = [
        octave_noise(rng_n, (h_px, w_px), [sc / gsd_m for sc in scales])
        for scales in ((40.0, 16.0), (5.0, 2.0), (0.6, 0.3))
    ]
    ep = octave_noise(seeded_rng(seed, 1002, epoch), (h_px, w_px), [60 / gsd_m, 20 / gsd_m])
    cv = Canvas(
        np.empty((h_px, w_px, 3), np.float32),
        np.zeros((h_px, w_px), np.float32),
        gsd_m,
        noise[0],
        noise[1],
        noise[2],
        ep,
    )
    cv.rgb[...] = texture(cv, (slice(None), slice(None)), None, GRASS, 0.14)
    rng = seeded_rng(seed, 3)  # two main roads with gentle bends, crossing near the middle
    xc, yc = w * rng.uniform(0.4, 0.6), h * rng.uniform(0.4, 0.6)
    xs, ys = np.linspace(-20, w + 20, 80), np.linspace(-20, h + 20, 80)
    ya = yc + rng.uniform(-0.06, 0.06) * (xs - xc) + rng.uniform(2, 6) * np.sin((xs - xc) / 90)
    xb = xc + rng.uniform(-0.08, 0.08) * (ys - yc) + rng.uniform(2, 6) * np.sin((ys - yc) / 70)
    roads = [(np.stack([xs, ya], 1), 7.5), (np.stack([xb, ys], 1), 6.5)]
    polys = paint_fields(cv, seeded_rng(seed, 4), seeded_rng(seed, 1004, epoch), epoch, size)
    quads, scale = ((1, 1), (-1, 1), (1, -1), (-1, -1)), min(max(min(w, h) / 400, 0.4), 1.0)
    bldgs: list[Building] = []
    slots: list[Slot] = []
    trees: list[Tree] = []
    rects: list[F64] = []
    for tag, (fn, k) in enumerate(
        zip((suburb, shop, farm, woods), seeded_rng(seed, 5).permutation(4), strict=True)
    ):
        zone = fn(cv, seeded_rng(seed, 10 + tag), (xc, yc), quads[k], roads[0][0], scale)
        bldgs, slots, trees = bldgs + zone[0], slots + zone[1], trees + zone[2]
        rects.append(zone[3])
    trees += tree_rows(seeded_rng(seed, 6), polys, roads, rects, size)
    paint_roads(cv, roads, seeded_rng(seed, 1005, epoch), epoch)
    for b, r in zip(bldgs, seeded_rng(seed, 1006, epoch).random(len(bldgs)), strict=True):
        built = (
            b.state != 2
            if epoch == 0
            else (b.state == 0 or (b.state == 1 and r > 0.04) or (b.state == 2 and r < 0.5))
        )
        if not built and epoch > 0 and r < 0.65:  # demolition or construction site
            paint_surface(cv, [corners(b.box, 1.5)], SOIL, 0.12)
        elif built:
            paint_roof(cv, b)
    park_cars(cv, slots, seeded_rng(seed, 1007, epoch))
    paint_trees(cv, trees, seeded_rng(seed, 1008, epoch), epoch)
    rgb = finish(cv, seeded_rng(seed, 1009, epoch), epoch)
    path_px = np.ascontiguousarray(
        _flight_path(size, path_margin_m, seeded_rng(seed, 1)) / gsd_m - 0.5
    )
    logger.debug(
        "synth_world %s seed=%d epoch=%d: %dx%d px, %d buildings, %d trees in %.2f s",
        size,
        seed,
        epoch,
        w_px,
        h_px,
        len(bldgs),
        len(trees),
        time.perf_counter() - t0,
    )
    return SynthWorld(rgb=rgb, height_m=cv.height, gsd_m=float(gsd_m), path_px=path_px)
