"""Seeded procedural "satellite orthophoto" of farmland and suburb: the default world.

`synth_world` paints a nadir RGB image with roads, houses, a shop and its car park, a
farmyard, fields with crop rows, grass, trees and cars, and a height layer [m] from which
another module casts shadows (none are baked into the colours). The layout comes from
`seed`; `epoch` is another date of the same place, seeded by (seed, epoch). Positions are
metres, x east from the west edge and y south from the north edge; pixel (col, row) =
(x, y) / gsd - 0.5, so pixel centres sit at integers.
"""

from __future__ import annotations

import logging
import math
import operator
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]
Rng = np.random.Generator
Rgb = tuple[float, float, float]
Pal = tuple[Rgb, Rgb]
Xy = tuple[float, float]
Slices = tuple[slice, slice]
Tree = tuple[float, float, float, float, int, float]  # x, y [m], radius, top [m], kind, tone

_SUN_AZ = math.radians(-50.0)  # light direction that tones roof planes; no shadows are cast
_GRASS: Pal = ((82, 106, 54), (128, 138, 80))
_VERGE: Pal = ((96, 112, 62), (146, 144, 96))
_SOIL: Pal = ((118, 98, 78), (146, 124, 98))
_ASPHALT: Pal = ((80, 81, 84), (114, 114, 112))
_CONCRETE: Pal = ((168, 166, 158), (192, 189, 182))
_GRAVEL: Pal = ((150, 142, 124), (184, 176, 156))
_ROOF_RGB: tuple[Rgb, ...] = (
    (152, 80, 60),
    (120, 64, 52),
    (82, 84, 90),
    (108, 94, 82),
    (150, 146, 140),
)
_LEAF_RGB: tuple[Rgb, ...] = ((52, 78, 40), (66, 92, 46), (80, 100, 52), (40, 60, 44))  # 3: conifer
_CAR_RGB: tuple[Rgb, ...] = (
    (226, 226, 222),
    (30, 30, 32),
    (168, 170, 174),
    (104, 106, 110),
    (150, 30, 30),
    (38, 58, 124),
)
_CAR_P = (0.3, 0.22, 0.2, 0.14, 0.07, 0.07)
# row colour, inter-row colour, row period [m], row sharpness, duty bias, tramline spacing [m]
_CROPS: tuple[tuple[Rgb, Rgb, float, float, float, float], ...] = (
    ((58, 92, 40), (122, 102, 78), 0.8, 3.0, 0.1, 0.0),  # row crop (maize, beet)
    ((90, 124, 52), (140, 118, 90), 0.75, 4.0, -0.4, 0.0),  # young crop, soil showing
    ((196, 174, 114), (168, 148, 96), 0.45, 1.0, 0.0, 24.0),  # ripe cereal with tramlines
    ((124, 100, 78), (92, 76, 60), 1.3, 2.0, 0.0, 0.0),  # ploughed soil
    ((206, 192, 148), (174, 158, 116), 6.0, 1.5, 0.0, 0.0),  # stubble with swaths
    ((104, 128, 62), (126, 142, 74), 3.5, 1.0, 0.0, 18.0),  # pasture with mowing stripes
    ((74, 112, 46), (96, 128, 58), 0.3, 1.0, 0.0, 20.0),  # green cereal with tramlines
)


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


class _Box(NamedTuple):
    x: float  # centre east [m]
    y: float  # centre south [m]
    ang: float  # long axis, clockwise from east [rad]
    hl: float  # half length [m]
    hw: float  # half width [m]


class _Bldg(NamedTuple):
    box: _Box
    eave: float  # [m]
    ridge: float  # [m]
    roof: int  # 0 flat, 1 gable, 2 hip
    rgb: Rgb
    state: int  # 0 permanent, 1 house that may be demolished, 2 lot built in later epochs
    solar: bool


Slot = tuple[_Box, float]  # parking place and its occupancy probability
Zone = tuple[list[_Bldg], list[Slot], list[Tree], F64]  # ... and the zone's outline [m]


@dataclass(slots=True)
class _Canvas:
    rgb: F32  # (H, W, 3) in 0..255
    height: F32  # (H, W) [m]
    gsd: float
    lo: F32  # noise ~N(0, 1) at tens of metres
    mid: F32  # ... at metres
    hi: F32  # ... at decimetres
    ep: F32  # per-epoch moisture noise at tens of metres


def _rng(*key: int) -> Rng:
    return np.random.default_rng([k % 2**64 for k in key])


def _tree(rng: Rng, x: float, y: float, r: tuple[float, float], top: tuple[float, float]) -> Tree:
    """A tree at (x, y) [m] with crown radius and top height [m] drawn from the given ranges."""
    return x, y, rng.uniform(*r), rng.uniform(*top), int(rng.integers(4)), rng.normal(1, 0.06)


def _noise(rng: Rng, shape: tuple[int, int], scales_px: Sequence[float]) -> F32:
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


def _resample(pts: F64, step: float) -> F64:
    """Points every `step` metres along a polyline (N, 2) [m]."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    q = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], axis=1)


def _normals(pts: F64) -> F64:
    d = np.gradient(pts, axis=0)
    return np.stack([-d[:, 1], d[:, 0]], axis=1) / np.hypot(d[:, 0], d[:, 1])[:, None]


def _corners(b: _Box, pad: float = 0.0) -> F64:
    c, s, hl, hw = math.cos(b.ang), math.sin(b.ang), b.hl + pad, b.hw + pad
    loc = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return np.stack([b.x + loc[:, 0] * c - loc[:, 1] * s, b.y + loc[:, 0] * s + loc[:, 1] * c], 1)


def _region(
    cv: _Canvas, polys_m: Sequence[F64], width_m: float = 0.0
) -> tuple[Slices, Mask] | None:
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


def _patch(cv: _Canvas, b: _Box) -> tuple[Slices, F32, F32] | None:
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


def _tex(cv: _Canvas, sl: Slices, m: Mask | None, pal: Pal | F64, amp: float) -> F32:
    """Colour mixed between two palette ends by coarse noise, modulated at every scale."""
    lo, mid, hi, ep = (f[sl] if m is None else f[sl][m] for f in (cv.lo, cv.mid, cv.hi, cv.ep))
    t = np.clip(0.5 + 0.25 * lo + 0.12 * mid + 0.1 * ep, 0, 1)[..., None]
    c0, c1 = np.asarray(pal, np.float32)
    return (c0 + (c1 - c0) * t) * (1 + amp * (0.4 * lo + 0.6 * mid + 0.7 * hi))[..., None]


def _surface(
    cv: _Canvas, polys_m: Sequence[F64], pal: Pal | F64, amp: float, width_m: float = 0.0
) -> None:
    if (reg := _region(cv, polys_m, width_m)) is not None:
        cv.rgb[reg[0]][reg[1]] = _tex(cv, reg[0], reg[1], pal, amp)


def _fields(cv: _Canvas, rng: Rng, rng_e: Rng, epoch: int, size: Xy) -> list[F64]:
    """Paint a jittered grid of fields with crop rows and grass margins; return the polygons."""
    (w, h), cell = size, rng.uniform(70, 110)
    nx, ny = max(2, round(w / cell)), max(2, round(h / cell))
    gx, gy = np.meshgrid(np.linspace(-15, w + 15, nx + 1), np.linspace(-15, h + 15, ny + 1))
    jitter = rng.uniform(-0.18, 0.18, (ny + 1, nx + 1, 2)) * (w / nx, h / ny)
    nodes = np.stack([gx, gy], -1) + jitter
    polys: list[F64] = []
    for j in range(ny):
        for i in range(nx):
            q, t = nodes[[j, j, j + 1, j + 1], [i, i + 1, i + 1, i]], rng.uniform(0.35, 0.65)
            if rng.random() > 0.4:
                polys.append(q)
                continue
            if np.linalg.norm(q[1] - q[0]) < np.linalg.norm(q[3] - q[0]):
                q = q[[1, 2, 3, 0]]  # split across the longer side
            a, b = q[0] + t * (q[1] - q[0]), q[3] + t * (q[2] - q[3])
            polys += [np.array([q[0], a, b, q[3]]), np.array([a, q[1], q[2], b])]
    for poly in polys:
        crop, turn, tone = int(rng.integers(len(_CROPS))), rng.random() < 0.5, rng.normal(1, 0.06)
        if epoch > 0 and rng_e.random() < 0.3:  # resown, turned or another season
            crop, turn = int(rng_e.integers(len(_CROPS))), rng_e.random() < 0.5
            tone = rng_e.normal(1, 0.06)
        _crop(cv, poly, crop, math.atan2(*(poly[1] - poly[0])[::-1]) + math.pi / 2 * turn, tone)
    for poly in polys:
        _surface(cv, [np.vstack([poly, poly[:1]])], _VERGE, 0.14, width_m=rng.uniform(1.5, 3.5))
    return polys


def _crop(cv: _Canvas, poly: F64, crop: int, ang: float, tone: float) -> None:
    """Rows of plants across `ang` [rad], tramline wheel tracks, tone drifting in the field."""
    if (reg := _region(cv, [poly])) is None:
        return
    ((rs, cs), m), (ca, cb, period, sharp, bias, tram) = reg, _CROPS[crop]
    xs = ((np.arange(cs.start, cs.stop, dtype=np.float32) + 0.5) * cv.gsd)[None, :]
    ys = ((np.arange(rs.start, rs.stop, dtype=np.float32) + 0.5) * cv.gsd)[:, None]
    s = ys * math.cos(ang) - xs * math.sin(ang) + 0.12 * cv.mid[rs, cs]  # across rows [m]
    t = np.clip(sharp * (np.cos(s * np.float32(2 * math.pi / period)) + bias), -1, 1) * 0.5 + 0.5
    if tram > 0:
        t = np.where(np.abs(np.abs(np.mod(s, tram) - tram / 2) - 0.9) < 0.25, -0.4, t)
    c0, c1 = np.asarray(cb, np.float32), np.asarray(ca, np.float32)
    gain = tone * (1 + 0.07 * cv.lo[rs, cs] + 0.05 * cv.mid[rs, cs] + 0.06 * cv.hi[rs, cs])
    cv.rgb[rs, cs][m] = ((c0 + (c1 - c0) * t[..., None]) * gain[..., None])[m]


def _suburb(cv: _Canvas, rng: Rng, cross: Xy, q: Xy, road_a: F64, scale: float) -> Zone:
    """Streets off road A with sidewalks, parked cars and houses with gardens."""
    (xc, yc), (sx, sy), (w, h) = cross, q, cv.height.shape[::-1]
    ext_x = min(260.0 * scale, (w * cv.gsd - xc if sx > 0 else xc) - 10)
    ext_y = min(150.0 * scale, (h * cv.gsd - yc if sy > 0 else yc) - 5)
    streets = [xc + sx * d for d in np.arange(34.0, ext_x - 25, 62.0)]
    x0, x1, y1 = xc + sx * 8, (streets[-1] if streets else xc) + sx * 31, yc + sy * ext_y
    rect = np.array([[x0, yc], [x1, yc], [x1, y1], [x0, y1]])
    _surface(cv, [rect], ((66, 84, 46), (96, 106, 62)), 0.1)  # shows between the lots
    bldgs: list[_Bldg] = []
    slots: list[Slot] = []
    trees: list[Tree] = []
    for x in streets:
        y0 = float(np.interp(x, road_a[:, 0], road_a[:, 1]))
        for pal, wd in ((_CONCRETE, 14.0), (_VERGE, 11.0), (_ASPHALT, 6.0)):
            ends = np.array([[x, y0 + sy * wd / 2], [x, y1 - sy * 4]])  # round caps stop at road A
            _surface(cv, [ends], pal, 0.07, width_m=wd)
        slots += [
            (_Box(x + side * 2.0, y0 + sy * d, math.pi / 2, 2.3, 0.9), 0.25)
            for d in np.arange(16.0, ext_y - 6, 6.5)
            for side in (-1, 1)
        ]
        for d in np.arange(16.0, ext_y - 10, rng.uniform(17, 21)):
            for side in (-1, 1):
                _house(cv, rng, x + side * 7, y0 + sy * d, side, bldgs, slots, trees)
    return bldgs, slots, trees, rect


def _house(
    cv: _Canvas,
    rng: Rng,
    x: float,
    y: float,
    side: int,
    bldgs: list[_Bldg],
    slots: list[Slot],
    trees: list[Tree],
) -> None:
    """A house on a lot whose street edge is at (x, y) [m], facing west (side 1) or east (-1)."""
    lot = _Box(x + side * 12, y, 0.0, 11.7, 8.2)
    lawn = np.multiply(_GRASS, rng.uniform(0.97, 1.03, 3)) * rng.uniform(0.9, 1.08)
    _surface(cv, [_corners(lot)], lawn, 0.12)
    hl, hw, along_x = rng.uniform(4.5, 7), rng.uniform(3.5, 4.8), rng.random() < 0.5
    (ex, ey), eave = ((hl, hw) if along_x else (hw, hl)), rng.uniform(2.8, 6)
    front = x + side * rng.uniform(3, 6)  # setback behind the sidewalk
    box = _Box(front + side * ex, y, (0 if along_x else math.pi / 2) + rng.normal(0, 0.03), hl, hw)
    roof, color = 1 + int(rng.random() < 0.4), _ROOF_RGB[int(rng.integers(5))]
    state = 2 if rng.random() < 0.08 else 1
    bldgs.append(
        _Bldg(box, eave, eave + hw * rng.uniform(0.45, 0.8), roof, color, state, rng.random() < 0.2)
    )
    drive = _Box(
        (x - side * 4 + front) / 2,
        y + (ey - 1.6) * rng.choice((-1, 1)),
        0.0,
        (abs(front - x) + 4) / 2,
        1.5,
    )
    _surface(cv, [_corners(drive)], _CONCRETE, 0.05)
    slots.append((_Box(front - side * 2.8, drive.y, 0.0, 2.3, 0.9), 0.5))
    back = front + side * 2 * ex
    trees += [
        _tree(rng, back + side * rng.uniform(4, 11), y + rng.uniform(-8, 8), (2, 4.5), (4, 10))
        for _ in range(int(rng.integers(0, 3)))
    ]


def _shop(cv: _Canvas, rng: Rng, cross: Xy, q: Xy, road_a: F64, scale: float) -> Zone:
    """A flat-roofed shop with rooftop plant behind a striped car park."""
    hl, hw = rng.uniform(18, 30) * scale, rng.uniform(11, 17) * scale
    x = cross[0] + q[0] * (16 + hl + rng.uniform(0, 15))
    lot = _Box(x, float(np.interp(x, road_a[:, 0], road_a[:, 1])) + q[1] * 19, 0.0, hl, 9.5)
    main = _Box(x, lot.y + q[1] * (hw + 13), 0.0, hl, hw)
    rect = _corners(_Box(x, (lot.y + main.y) / 2, 0.0, hl + 8, hw + 18))
    _surface(cv, [rect], _GRASS, 0.1)
    _surface(cv, [_corners(lot)], _ASPHALT, 0.06)
    _surface(cv, [_corners(main, 3.0)], _CONCRETE, 0.05)
    stalls = np.arange(x - hl + 1.3, x + hl - 1.2, 2.6)
    lines = [
        np.array([[u, lot.y + v], [u, lot.y + v + 5]]) for u in stalls - 1.3 for v in (-9.5, 4.5)
    ]
    _surface(cv, lines, ((215, 215, 210), (232, 232, 228)), 0.03, width_m=0.15)
    eave = rng.uniform(7, 12)
    bldgs = [_Bldg(main, eave, eave, 0, (150, 150, 148), 0, False)]
    bldgs += [
        _Bldg(
            _Box(
                x + rng.uniform(-0.7, 0.7) * hl,
                main.y + rng.uniform(-0.6, 0.6) * hw,
                0.0,
                rng.uniform(1, 2.5),
                rng.uniform(0.8, 1.6),
            ),
            eave + 1.4,
            eave + 1.4,
            0,
            (186, 188, 190),
            0,
            False,
        )
        for _ in range(int(rng.integers(3, 7)))
    ]
    trees = [
        _tree(rng, u, lot.y - q[1] * 11.5, (2, 3.5), (5, 9)) for u in np.arange(x - hl, x + hl, 9.0)
    ]
    slots = [(_Box(u, lot.y + v, math.pi / 2, 2.3, 0.9), 0.6) for u in stalls for v in (-7, 7)]
    return bldgs, slots, trees, rect


def _farm(cv: _Canvas, rng: Rng, cross: Xy, q: Xy, road_a: F64, scale: float) -> Zone:
    """A gravel farmyard reached by a lane, with a row of barns and a farmhouse."""
    yard = _Box(cross[0] + q[0] * rng.uniform(60, 110) * scale, 0.0, 0.0, 32 * scale, 22 * scale)
    y_road = float(np.interp(yard.x, road_a[:, 0], road_a[:, 1]))
    yard = yard._replace(y=y_road + q[1] * (yard.hw + rng.uniform(25, 60) * scale))
    _surface(cv, [np.array([[yard.x, y_road], [yard.x, yard.y]])], _GRAVEL, 0.12, width_m=4.0)
    _surface(cv, [_corners(yard, 6)], _GRASS, 0.12)
    _surface(cv, [_corners(yard)], _GRAVEL, 0.12)
    bldgs, x = [], yard.x - yard.hl + 2
    while x + 2 * (bw := rng.uniform(6, 10) * scale) < yard.x + yard.hl - 2:
        bl, eave = rng.uniform(12, 20) * scale, rng.uniform(4, 7)
        rgb = ((168, 170, 172), (120, 70, 56), (96, 104, 98))[int(rng.integers(3))]
        barn = _Box(x + bw, yard.y + q[1] * (yard.hw - bl - 1), math.pi / 2, bl, bw)
        bldgs.append(
            _Bldg(barn, eave, eave + bw * rng.uniform(0.3, 0.5), 1, rgb, 0, rng.random() < 0.3)
        )
        x += 2 * bw + rng.uniform(4, 9)
    house = _Box(yard.x + q[0] * (yard.hl + 12), yard.y - q[1] * yard.hw / 2, 0.0, 6.5, 5.0)
    bldgs.append(_Bldg(house, 5.5, 9.0, 2, _ROOF_RGB[int(rng.integers(2))], 0, False))
    trees = [
        _tree(
            rng,
            house.x + q[0] * rng.uniform(9, 16),
            house.y + rng.uniform(-12, 12),
            (2.5, 5.5),
            (6, 14),
        )
        for _ in range(6)
    ]
    return bldgs, [(_Box(yard.x, yard.y, 0.3, 2.4, 1.0), 0.8)], trees, _corners(yard, 20)


def _woods(cv: _Canvas, rng: Rng, cross: Xy, q: Xy, road_a: F64, scale: float) -> Zone:
    """A woodlot: a dense clump of crowns over dark forest floor."""
    rad = rng.uniform(25, 45) * scale
    cx = cross[0] + q[0] * (rad + rng.uniform(20, 60) * scale)
    cy = cross[1] + q[1] * (rad + rng.uniform(20, 40) * scale)
    a = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    rr = rad * (1 + 0.15 * np.sin(3 * a + rng.uniform(0, 6)))
    _surface(
        cv,
        [np.stack([cx + rr * np.cos(a), cy + 0.8 * rr * np.sin(a)], 1)],
        ((50, 66, 40), (84, 92, 60)),
        0.15,
    )
    n = int(math.pi * rad * rad / 25)
    ra, rt = rad * np.sqrt(rng.random(n)), rng.uniform(0, 2 * math.pi, n)
    trees = [
        _tree(rng, cx + d * math.cos(t), cy + 0.8 * d * math.sin(t), (2.5, 5.5), (8, 15))
        for d, t in zip(ra, rt, strict=True)
    ]
    return [], [], trees, _corners(_Box(cx, cy, 0.0, rad, 0.8 * rad))


def _tree_rows(
    rng: Rng, polys: list[F64], roads: list[tuple[F64, float]], rects: list[F64], size: Xy
) -> list[Tree]:
    """Hedgerows on some field edges, an avenue along road B, lone trees; off roads and zones."""
    cand = [
        (*(p + rng.normal(0, 0.8, 2)), rng.uniform(1.8, 3.5), rng.uniform(4, 9))
        for poly in polys
        for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True)
        if rng.random() < 0.15
        for p in _resample(np.array([a, b]), rng.uniform(4, 6))
    ]
    res = _resample(roads[1][0], 10.0)
    cand += [
        (*(p + side * (roads[1][1] / 2 + 4) * n), rng.uniform(3, 5), rng.uniform(8, 14))
        for side in (-1, 1)
        for p, n in zip(res, _normals(res), strict=True)
        if rng.random() < 0.7
    ]
    n_lone = int(size[0] * size[1] / 5000)
    cand += [(*rng.uniform((0, 0, 3, 8), (*size, 6, 15)),) for _ in range(n_lone)]
    xy, r = np.array([c[:2] for c in cand]).reshape(-1, 2), np.array([c[2] for c in cand])
    ok = np.ones(len(cand), bool)
    for pts, wd in roads:
        d = np.hypot(*(xy[:, None, :] - _resample(pts, 1.0)[None]).transpose(2, 0, 1)).min(1)
        ok &= d > wd / 2 + r + 1.5
    for rect in rects:
        ok &= ~np.all((xy > rect.min(0)) & (xy < rect.max(0)), axis=1)
    out = []
    for i in np.flatnonzero(ok):
        x, y, radius, height = (float(v) for v in cand[i][:4])
        out.append((x, y, radius, height, int(rng.integers(4)), float(rng.normal(1, 0.07))))
    return out


def _roads(cv: _Canvas, roads: list[tuple[F64, float]], rng_e: Rng, epoch: int) -> None:
    """Main roads: gravel shoulders, worn asphalt, paint lines, fresh patches in later epochs."""
    for pts, wd in roads:
        _surface(cv, [pts], _GRAVEL, 0.1, width_m=wd + 1.6)
        _surface(cv, [pts], _ASPHALT, 0.08, width_m=wd)
        res = _resample(pts, 1.0)
        lines = [res[i : i + 4 : 3] for i in range(0, len(res) - 4, 12)]  # 3 m dashes, 9 m gaps
        lines += [res + k * (wd / 2 - 0.4) * _normals(res) for k in (-1, 1)] if wd > 7 else []
        if (reg := _region(cv, lines, 0.15)) is not None:
            view, m = cv.rgb[reg[0]], reg[1]
            wear = np.clip(0.8 + 0.25 * cv.mid[reg[0]][m], 0.2, 1)[:, None]
            view[m] = view[m] * (1 - wear) + np.float32(222) * wear
    for _ in range(int(rng_e.integers(1, 4)) if epoch > 0 else 0):
        pts, wd = roads[int(rng_e.integers(len(roads)))]
        res = _resample(pts, 1.0)
        i = int(rng_e.integers(max(len(res) - 60, 1)))
        piece = res[i : i + int(rng_e.integers(15, 60))]
        off = (wd / 2 + 0.1) * _normals(piece)
        _surface(
            cv, [np.vstack([piece + off, (piece - off)[::-1]])], ((52, 53, 56), (64, 64, 66)), 0.04
        )


def _roof(cv: _Canvas, b: _Bldg) -> None:
    """Stamp one building: roof planes toned by facing, ridges, eaves, tiles, solar panels."""
    if (p := _patch(cv, b.box)) is None:
        return
    sl, u, v = p
    hl, hw, mid, hi = b.box.hl, b.box.hw, cv.mid[sl], cv.hi[sl]
    a, e = hw - np.abs(v), hl - np.abs(u)  # distances to the long eave and the gable end [m]
    edge = np.minimum(a, e)
    if b.roof == 0:
        hgt = np.full(u.shape, b.eave, np.float32)
        seam = np.cos(u * np.float32(2 * math.pi / 1.5)) > 0.93
        shade = 1 + 0.04 * mid + 0.05 * hi + np.where(edge < 0.45, 0.12, 0.0) - 0.05 * seam
    else:
        end = (e < a) if b.roof == 2 else np.zeros(u.shape, bool)
        d = np.where(end, e, a)
        hgt = (b.eave + (b.ridge - b.eave) * np.clip(d / hw, 0, 1)).astype(np.float32)
        face = np.where(end, np.where(u > 0, 0.0, math.pi), np.where(v > 0, 0.5, -0.5) * math.pi)
        shade = (
            1
            + 0.11 * np.cos(face + b.box.ang - _SUN_AZ)
            + 0.03 * mid
            + 0.05 * hi
            + 0.05 * np.sin(d * np.float32(2 * math.pi / 0.5))
        )
        ridge = ((np.abs(v) < 0.2) & ~end) | ((b.roof == 2) & (np.abs(a - e) < 0.2))
        shade = np.where(ridge, 1.16, shade) * np.where(edge < 0.3, 0.72, 1.0)
    col = np.asarray(b.rgb, np.float32) * shade[..., None]
    if b.solar and b.roof:
        panel = (v > 0.2 * hw) & (v < 0.8 * hw) & (np.abs(u) < 0.6 * hl) & (e >= a)
        grid = (np.cos(u * np.float32(2 * math.pi)) > 0.85) | (np.cos(v * np.float32(3.7)) > 0.9)
        cells = np.array((40, 48, 74), np.float32) * np.where(grid, 1.5, 1.0)[..., None]
        col = np.where(panel[..., None], cells, col)
    w = (a > 0) & (e > 0) & (hgt >= cv.height[sl])
    cv.rgb[sl][w], cv.height[sl][w] = col[w], hgt[w]


def _cars(cv: _Canvas, slots: list[Slot], rng_e: Rng) -> None:
    """Park cars, body with windscreens and roof, in a random subset of the slots."""
    boxes = [
        b._replace(
            x=b.x + rng_e.normal(0, 0.15),
            hl=rng_e.uniform(2.1, 2.5),
            ang=b.ang + math.pi * (rng_e.random() < 0.5) + rng_e.normal(0, 0.03),
        )
        for (b, p), o in zip(slots, rng_e.random(len(slots)), strict=True)
        if o < p
    ]
    for b in boxes:
        rgb = np.asarray(_CAR_RGB[rng_e.choice(len(_CAR_RGB), p=_CAR_P)], np.float32)
        if (p := _patch(cv, b)) is None:
            continue
        sl, u, v = p
        fu, fv = u / b.hl, np.abs(v) / b.hw
        inside = (np.abs(fu) < 1) & (fv < 1) & ((np.abs(fu) < 0.88) | (fv < 0.75))
        glass = (fv < 0.82) & (((fu > 0.15) & (fu < 0.48)) | ((fu > -0.8) & (fu < -0.6)))
        cabin = (fu > -0.7) & (fu < 0.45)
        tone = np.where(fv > 0.85, 0.8, np.where(cabin & (fv < 0.7), 1.08, 1.0))
        tone *= 1 + 0.03 * cv.hi[sl]
        col = np.where(glass[..., None], np.array((36, 40, 48), np.float32), rgb) * tone[..., None]
        hgt = np.where(cabin, np.float32(1.5), np.float32(1.05))
        w = inside & (hgt >= cv.height[sl])
        cv.rgb[sl][w], cv.height[sl][w] = col[w], hgt[w]


def _trees(cv: _Canvas, trees: list[Tree], rng_e: Rng, epoch: int) -> None:
    """Stamp lumpy round crowns (domes, or cones for conifers); later epochs cut and grow some."""
    cut = rng_e.random(len(trees)) < (0.07 if epoch else 0.0)
    grow = rng_e.uniform(0.95, 1.15, len(trees)) if epoch else np.ones(len(trees))
    for (x, y, r, top, kind, tone), c, g in zip(trees, cut, grow, strict=True):
        if c or (p := _patch(cv, _Box(x, y, 0.0, r * g * 1.2, 0.0))) is None:
            continue
        sl, u, v = p
        d = np.sqrt(u * u + v * v) / np.float32(r * g) + 0.1 * cv.mid[sl] + 0.06 * cv.hi[sl]
        dome = np.sqrt(np.clip(1 - d * d, 0, 1))
        conifer = kind == len(_LEAF_RGB) - 1
        hgt = top * ((1 - 0.55 * np.clip(d, 0, 1)) if conifer else (0.7 + 0.3 * dome))
        shade = tone * (0.7 + 0.4 * dome) * (1 + 0.2 * cv.hi[sl] + 0.06 * cv.mid[sl])
        col = np.asarray(_LEAF_RGB[kind], np.float32) * shade[..., None]
        w = (d < 1) & (hgt > cv.height[sl])
        cv.rgb[sl][w], cv.height[sl][w] = col[w], hgt[w]


def _finish(cv: _Canvas, rng_e: Rng, epoch: int) -> npt.NDArray[np.uint8]:
    """Seasonal tone and exposure (later epochs), optics blur, sensor grain, quantisation."""
    rgb = cv.rgb
    if epoch > 0:
        s = rng_e.uniform(-1, 1)  # > 0 drier and yellower, < 0 lusher
        veg = np.clip((rgb[..., 1] - np.maximum(rgb[..., 0], rgb[..., 2])) * (1 / 12), 0, 1)
        rgb *= 1 + veg[..., None] * np.asarray((0.16 * s, 0.03 * s, -0.12 * s), np.float32)
        rgb *= np.float32(rng_e.uniform(0.94, 1.06))
        rgb += np.float32(rng_e.uniform(-5, 5))
    out = cv2.GaussianBlur(rgb, (0, 0), 0.55)
    out += np.float32(1.6) * rng_e.standard_normal(out.shape[:2], dtype=np.float32)[..., None]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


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
    rng_n = _rng(seed, 2)
    noise = [
        _noise(rng_n, (h_px, w_px), [sc / gsd_m for sc in scales])
        for scales in ((40.0, 16.0), (5.0, 2.0), (0.6, 0.3))
    ]
    ep = _noise(_rng(seed, 1002, epoch), (h_px, w_px), [60 / gsd_m, 20 / gsd_m])
    cv = _Canvas(
        np.empty((h_px, w_px, 3), np.float32),
        np.zeros((h_px, w_px), np.float32),
        gsd_m,
        noise[0],
        noise[1],
        noise[2],
        ep,
    )
    cv.rgb[...] = _tex(cv, (slice(None), slice(None)), None, _GRASS, 0.14)
    rng = _rng(seed, 3)  # two main roads with gentle bends, crossing near the middle
    xc, yc = w * rng.uniform(0.4, 0.6), h * rng.uniform(0.4, 0.6)
    xs, ys = np.linspace(-20, w + 20, 80), np.linspace(-20, h + 20, 80)
    ya = yc + rng.uniform(-0.06, 0.06) * (xs - xc) + rng.uniform(2, 6) * np.sin((xs - xc) / 90)
    xb = xc + rng.uniform(-0.08, 0.08) * (ys - yc) + rng.uniform(2, 6) * np.sin((ys - yc) / 70)
    roads = [(np.stack([xs, ya], 1), 7.5), (np.stack([xb, ys], 1), 6.5)]
    polys = _fields(cv, _rng(seed, 4), _rng(seed, 1004, epoch), epoch, size)
    quads, scale = ((1, 1), (-1, 1), (1, -1), (-1, -1)), min(max(min(w, h) / 400, 0.4), 1.0)
    bldgs: list[_Bldg] = []
    slots: list[Slot] = []
    trees: list[Tree] = []
    rects: list[F64] = []
    for tag, (fn, k) in enumerate(
        zip((_suburb, _shop, _farm, _woods), _rng(seed, 5).permutation(4), strict=True)
    ):
        zone = fn(cv, _rng(seed, 10 + tag), (xc, yc), quads[k], roads[0][0], scale)
        bldgs, slots, trees = bldgs + zone[0], slots + zone[1], trees + zone[2]
        rects.append(zone[3])
    trees += _tree_rows(_rng(seed, 6), polys, roads, rects, size)
    _roads(cv, roads, _rng(seed, 1005, epoch), epoch)
    for b, r in zip(bldgs, _rng(seed, 1006, epoch).random(len(bldgs)), strict=True):
        built = (
            b.state != 2
            if epoch == 0
            else (b.state == 0 or (b.state == 1 and r > 0.04) or (b.state == 2 and r < 0.5))
        )
        if not built and epoch > 0 and r < 0.65:  # demolition or construction site
            _surface(cv, [_corners(b.box, 1.5)], _SOIL, 0.12)
        elif built:
            _roof(cv, b)
    _cars(cv, slots, _rng(seed, 1007, epoch))
    _trees(cv, trees, _rng(seed, 1008, epoch), epoch)
    rgb = _finish(cv, _rng(seed, 1009, epoch), epoch)
    path_px = np.ascontiguousarray(_flight_path(size, path_margin_m, _rng(seed, 1)) / gsd_m - 0.5)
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
