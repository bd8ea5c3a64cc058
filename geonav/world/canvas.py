"""The procedural world's canvas, palettes and layout records, and the primitives that paint.

Positions are metres, x east from the west edge and y south from the north edge; pixel
(col, row) = (x, y) / gsd - 0.5, so pixel centres sit at integers. A `Canvas` holds the
colour image (float32, 0..255) and the height layer [m] being painted, and noise fields at
several scales that every surface takes its texture from. `region` rasterises polygons and
polylines, `patch` gives a rotated box's pixels in its own coordinates, `paint_surface`
fills a region with a palette's texture.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]


F64 = npt.NDArray[np.float64]


Mask = npt.NDArray[np.bool_]


Rng = np.random.Generator


Rgb = tuple[float, float, float]


Pal = tuple[Rgb, Rgb]


Xy = tuple[float, float]


Slices = tuple[slice, slice]


Tree = tuple[float, float, float, float, int, float]  # x, y [m], radius, top [m], kind, tone


SUN_AZ = math.radians(-50.0)  # light direction that tones roof planes; no shadows are cast


GRASS: Pal = ((82, 106, 54), (128, 138, 80))


VERGE: Pal = ((96, 112, 62), (146, 144, 96))


SOIL: Pal = ((118, 98, 78), (146, 124, 98))


ASPHALT: Pal = ((80, 81, 84), (114, 114, 112))


CONCRETE: Pal = ((168, 166, 158), (192, 189, 182))


GRAVEL: Pal = ((150, 142, 124), (184, 176, 156))


ROOF_RGB: tuple[Rgb, ...] = (
    (152, 80, 60),
    (120, 64, 52),
    (82, 84, 90),
    (108, 94, 82),
    (150, 146, 140),
)


LEAF_RGB: tuple[Rgb, ...] = ((52, 78, 40), (66, 92, 46), (80, 100, 52), (40, 60, 44))  # 3: conifer


CAR_RGB: tuple[Rgb, ...] = (
    (226, 226, 222),
    (30, 30, 32),
    (168, 170, 174),
    (104, 106, 110),
    (150, 30, 30),
    (38, 58, 124),
)


CAR_P = (0.3, 0.22, 0.2, 0.14, 0.07, 0.07)


# row colour, inter-row colour, row period [m], row sharpness, duty bias, tramline spacing [m]
CROPS: tuple[tuple[Rgb, Rgb, float, float, float, float], ...] = (
    ((58, 92, 40), (122, 102, 78), 0.8, 3.0, 0.1, 0.0),  # row crop (maize, beet)
    ((90, 124, 52), (140, 118, 90), 0.75, 4.0, -0.4, 0.0),  # young crop, soil showing
    ((196, 174, 114), (168, 148, 96), 0.45, 1.0, 0.0, 24.0),  # ripe cereal with tramlines
    ((124, 100, 78), (92, 76, 60), 1.3, 2.0, 0.0, 0.0),  # ploughed soil
    ((206, 192, 148), (174, 158, 116), 6.0, 1.5, 0.0, 0.0),  # stubble with swaths
    ((104, 128, 62), (126, 142, 74), 3.5, 1.0, 0.0, 18.0),  # pasture with mowing stripes
    ((74, 112, 46), (96, 128, 58), 0.3, 1.0, 0.0, 20.0),  # green cereal with tramlines
)


class Box(NamedTuple):
    """A rotated rectangle on the ground: a lot, a building's footprint, a car, a crown."""

    x: float  # centre east [m]
    y: float  # centre south [m]
    ang: float  # long axis, clockwise from east [rad]
    hl: float  # half length [m]
    hw: float  # half width [m]


class Building(NamedTuple):
    """A building: its footprint, roof shape and heights, and when it stands."""

    box: Box
    eave: float  # [m]
    ridge: float  # [m]
    roof: int  # 0 flat, 1 gable, 2 hip
    rgb: Rgb
    state: int  # 0 permanent, 1 house that may be demolished, 2 lot built in later epochs
    solar: bool


Slot = tuple[Box, float]  # parking place and its occupancy probability


Zone = tuple[list[Building], list[Slot], list[Tree], F64]  # ... and the zone's outline [m]


@dataclass(slots=True)
class Canvas:
    """The world being painted: colour and height layers and the noise fields of its texture."""

    rgb: F32  # (H, W, 3) in 0..255
    height: F32  # (H, W) [m]
    gsd: float
    lo: F32  # noise ~N(0, 1) at tens of metres
    mid: F32  # ... at metres
    hi: F32  # ... at decimetres
    ep: F32  # per-epoch moisture noise at tens of metres


def seeded_rng(*key: int) -> Rng:
    """A generator seeded by a tuple of integers (seed, stream, epoch, ...)."""
    return np.random.default_rng([k % 2**64 for k in key])


def octave_noise(rng: Rng, shape: tuple[int, int], scales_px: Sequence[float]) -> F32:
    """Sum of cubic-upsampled white noise octaves, normalised to unit standard deviation."""
    h, w = shape
    out = np.zeros(shape, np.float32)
    for k, s in enumerate(scales_px):
        if s <= 1.5:
            octave = rng.standard_normal(shape, dtype=np.float32)
        else:
            grid = rng.standard_normal((int(h / s) + 3, int(w / s) + 3), dtype=np.float32)
            octave = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.float32)
        out += octave * np.float32(0.6**k)
    out *= np.float32(1.0 / (out[::7, ::7].std() + 1e-6))
    return out


def resample(pts: F64, step: float) -> F64:
    """Points every `step` metres along a polyline (N, 2) [m]."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    q = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], axis=1)


def normals(pts: F64) -> F64:
    """Unit normals (N, 2) of a polyline (N, 2) [m]: its direction turned to (-dy, dx)."""
    d = np.gradient(pts, axis=0)
    return np.stack([-d[:, 1], d[:, 0]], axis=1) / np.hypot(d[:, 0], d[:, 1])[:, None]


def corners(b: Box, pad: float = 0.0) -> F64:
    """The four corners (4, 2) [m] of a box grown by `pad` [m] on every side."""
    c, s, hl, hw = math.cos(b.ang), math.sin(b.ang), b.hl + pad, b.hw + pad
    loc = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return np.stack([b.x + loc[:, 0] * c - loc[:, 1] * s, b.y + loc[:, 0] * s + loc[:, 1] * c], 1)


def region(cv: Canvas, polys_m: Sequence[F64], width_m: float = 0.0) -> tuple[Slices, Mask] | None:
    """Rasterise filled polygons (width 0) or polylines of a width [m] into a bbox mask."""
    g, (h, w) = cv.gsd, cv.height.shape
    pts = [np.asarray(p, np.float64) / g - 0.5 for p in polys_m]
    allp, pad = np.concatenate(pts), width_m / (2 * g) + 2
    c0, r0 = np.maximum(np.floor(allp.min(0) - pad), 0).astype(int)
    c1, r1 = np.minimum(np.ceil(allp.max(0) + pad) + 1, (w, h)).astype(int)
    if c1 <= c0 or r1 <= r0:
        return None
    mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
    fixed = [np.round((p - (c0, r0)) * 16).astype(np.int32) for p in pts]
    if width_m > 0:
        cv2.polylines(mask, fixed, False, 1, max(1, round(width_m / g)), cv2.LINE_8, 4)
    else:
        cv2.fillPoly(mask, fixed, 1, cv2.LINE_8, 4)
    return (slice(r0, r1), slice(c0, c1)), mask.view(bool)


def patch(cv: Canvas, b: Box) -> tuple[Slices, F32, F32] | None:
    """Bbox of a rotated box and the local (along, across) coordinates [m] of its pixels."""
    g, (h, w), rad = cv.gsd, cv.height.shape, math.hypot(b.hl, b.hw) + 0.5
    c0, c1 = max(int((b.x - rad) / g), 0), min(int((b.x + rad) / g) + 1, w)
    r0, r1 = max(int((b.y - rad) / g), 0), min(int((b.y + rad) / g) + 1, h)
    if c0 >= c1 or r0 >= r1:
        return None
    dx = ((np.arange(c0, c1, dtype=np.float32) + 0.5) * g - b.x)[None, :]
    dy = ((np.arange(r0, r1, dtype=np.float32) + 0.5) * g - b.y)[:, None]
    c, s = math.cos(b.ang), math.sin(b.ang)
    u, v = (dx * c + dy * s).astype(np.float32), (dy * c - dx * s).astype(np.float32)
    return (slice(r0, r1), slice(c0, c1)), u, v


def texture(cv: Canvas, sl: Slices, m: Mask | None, pal: Pal | F64, amp: float) -> F32:
    """Colour mixed between two palette ends by coarse noise, modulated at every scale."""
    lo, mid, hi, ep = (f[sl] if m is None else f[sl][m] for f in (cv.lo, cv.mid, cv.hi, cv.ep))
    t = np.clip(0.5 + 0.25 * lo + 0.12 * mid + 0.1 * ep, 0, 1)[..., None]
    c0, c1 = np.asarray(pal, np.float32)
    return (c0 + (c1 - c0) * t) * (1 + amp * (0.4 * lo + 0.6 * mid + 0.7 * hi))[..., None]


def paint_surface(
    cv: Canvas, polys_m: Sequence[F64], pal: Pal | F64, amp: float, width_m: float = 0.0
) -> None:
    """Fill polygons (width 0) or polylines of a width [m] with a palette's texture."""
    if (reg := region(cv, polys_m, width_m)) is not None:
        cv.rgb[reg[0]][reg[1]] = texture(cv, reg[0], reg[1], pal, amp)
