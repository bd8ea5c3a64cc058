"""What the procedural world stamps over its ground: roads, buildings, cars, trees, the camera.

Each stamp writes colour and, for what stands up, height into a `Canvas`
(`geonav.world.canvas`); a taller object wins where two overlap. Later epochs (another
date of the same place) draw their changes from their own generator: road patches, cars
parked elsewhere, trees cut and grown. `finish` applies the season's tone, optics blur
and sensor grain, and quantises to uint8.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

from geonav.world.canvas import (
    ASPHALT,
    CAR_P,
    CAR_RGB,
    F64,
    GRAVEL,
    LEAF_RGB,
    SUN_AZ,
    Box,
    Building,
    Canvas,
    Rng,
    Slot,
    Tree,
    normals,
    paint_surface,
    patch,
    region,
    resample,
)


def paint_roads(cv: Canvas, roads: list[tuple[F64, float]], rng_e: Rng, epoch: int) -> None:
    """Main roads: gravel shoulders, worn asphalt, paint lines, fresh patches in later epochs."""
    for pts, wd in roads:
        paint_surface(cv, [pts], GRAVEL, 0.1, width_m=wd + 1.6)
        paint_surface(cv, [pts], ASPHALT, 0.08, width_m=wd)
        res = resample(pts, 1.0)
        lines = [res[i : i + 4 : 3] for i in range(0, len(res) - 4, 12)]  # 3 m dashes, 9 m gaps
        lines += [res + k * (wd / 2 - 0.4) * normals(res) for k in (-1, 1)] if wd > 7 else []
        if (reg := region(cv, lines, 0.15)) is not None:
            view, m = cv.rgb[reg[0]], reg[1]
            wear = np.clip(0.8 + 0.25 * cv.mid[reg[0]][m], 0.2, 1)[:, None]
            view[m] = view[m] * (1 - wear) + np.float32(222) * wear
    for _ in range(int(rng_e.integers(1, 4)) if epoch > 0 else 0):
        pts, wd = roads[int(rng_e.integers(len(roads)))]
        res = resample(pts, 1.0)
        i = int(rng_e.integers(max(len(res) - 60, 1)))
        piece = res[i : i + int(rng_e.integers(15, 60))]
        off = (wd / 2 + 0.1) * normals(piece)
        paint_surface(
            cv, [np.vstack([piece + off, (piece - off)[::-1]])], ((52, 53, 56), (64, 64, 66)), 0.04
        )


def paint_roof(cv: Canvas, b: Building) -> None:
    """Stamp one building: roof planes toned by facing, ridges, eaves, tiles, solar panels."""
    if (p := patch(cv, b.box)) is None:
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
            + 0.11 * np.cos(face + b.box.ang - SUN_AZ)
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


def park_cars(cv: Canvas, slots: list[Slot], rng_e: Rng) -> None:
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
        rgb = np.asarray(CAR_RGB[rng_e.choice(len(CAR_RGB), p=CAR_P)], np.float32)
        if (p := patch(cv, b)) is None:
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


def paint_trees(cv: Canvas, trees: list[Tree], rng_e: Rng, epoch: int) -> None:
    """Stamp lumpy round crowns (domes, or cones for conifers); later epochs cut and grow some."""
    cut = rng_e.random(len(trees)) < (0.07 if epoch else 0.0)
    grow = rng_e.uniform(0.95, 1.15, len(trees)) if epoch else np.ones(len(trees))
    for (x, y, r, top, kind, tone), c, g in zip(trees, cut, grow, strict=True):
        if c or (p := patch(cv, Box(x, y, 0.0, r * g * 1.2, 0.0))) is None:
            continue
        sl, u, v = p
        d = np.sqrt(u * u + v * v) / np.float32(r * g) + 0.1 * cv.mid[sl] + 0.06 * cv.hi[sl]
        dome = np.sqrt(np.clip(1 - d * d, 0, 1))
        conifer = kind == len(LEAF_RGB) - 1
        hgt = top * ((1 - 0.55 * np.clip(d, 0, 1)) if conifer else (0.7 + 0.3 * dome))
        shade = tone * (0.7 + 0.4 * dome) * (1 + 0.2 * cv.hi[sl] + 0.06 * cv.mid[sl])
        col = np.asarray(LEAF_RGB[kind], np.float32) * shade[..., None]
        w = (d < 1) & (hgt > cv.height[sl])
        cv.rgb[sl][w], cv.height[sl][w] = col[w], hgt[w]


def finish(cv: Canvas, rng_e: Rng, epoch: int) -> npt.NDArray[np.uint8]:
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
