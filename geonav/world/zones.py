"""The procedural world's land use: fields, and the zones round the crossroads.

`paint_fields` lays a jittered grid of fields with crop rows over the whole world; the
zones (`suburb`, `shop`, `farm`, `woods`) each take one quadrant of the main crossroads,
paint their ground and return what stands on it (buildings, parking slots, trees) for
`geonav.world.stamps` to stamp later, with the zone's outline [m]; `tree_rows` adds
hedgerows, an avenue and lone trees off the roads and zones.
"""

from __future__ import annotations

import math

import numpy as np

from geonav.world.canvas import (
    ASPHALT,
    CONCRETE,
    CROPS,
    F64,
    GRASS,
    GRAVEL,
    ROOF_RGB,
    VERGE,
    Box,
    Building,
    Canvas,
    Rng,
    Slot,
    Tree,
    Xy,
    Zone,
    corners,
    normals,
    paint_surface,
    region,
    resample,
)


def _tree(rng: Rng, x: float, y: float, r: tuple[float, float], top: tuple[float, float]) -> Tree:
    """A tree at (x, y) [m] with crown radius and top height [m] drawn from the given ranges."""
    return x, y, rng.uniform(*r), rng.uniform(*top), int(rng.integers(4)), rng.normal(1, 0.06)


def paint_fields(cv: Canvas, rng: Rng, rng_e: Rng, epoch: int, size: Xy) -> list[F64]:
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
        crop, turn, tone = int(rng.integers(len(CROPS))), rng.random() < 0.5, rng.normal(1, 0.06)
        if epoch > 0 and rng_e.random() < 0.3:  # resown, turned or another season
            crop, turn = int(rng_e.integers(len(CROPS))), rng_e.random() < 0.5
            tone = rng_e.normal(1, 0.06)
        _crop(cv, poly, crop, math.atan2(*(poly[1] - poly[0])[::-1]) + math.pi / 2 * turn, tone)
    for poly in polys:
        paint_surface(cv, [np.vstack([poly, poly[:1]])], VERGE, 0.14, width_m=rng.uniform(1.5, 3.5))
    return polys


def _crop(cv: Canvas, poly: F64, crop: int, ang: float, tone: float) -> None:
    """Rows of plants across `ang` [rad], tramline wheel tracks, tone drifting in the field."""
    if (reg := region(cv, [poly])) is None:
        return
    ((rs, cs), m), (ca, cb, period, sharp, bias, tram) = reg, CROPS[crop]
    xs = ((np.arange(cs.start, cs.stop, dtype=np.float32) + 0.5) * cv.gsd)[None, :]
    ys = ((np.arange(rs.start, rs.stop, dtype=np.float32) + 0.5) * cv.gsd)[:, None]
    s = ys * math.cos(ang) - xs * math.sin(ang) + 0.12 * cv.mid[rs, cs]  # across rows [m]
    t = np.clip(sharp * (np.cos(s * np.float32(2 * math.pi / period)) + bias), -1, 1) * 0.5 + 0.5
    if tram > 0:
        t = np.where(np.abs(np.abs(np.mod(s, tram) - tram / 2) - 0.9) < 0.25, -0.4, t)
    c0, c1 = np.asarray(cb, np.float32), np.asarray(ca, np.float32)
    gain = tone * (1 + 0.07 * cv.lo[rs, cs] + 0.05 * cv.mid[rs, cs] + 0.06 * cv.hi[rs, cs])
    cv.rgb[rs, cs][m] = ((c0 + (c1 - c0) * t[..., None]) * gain[..., None])[m]


def suburb(cv: Canvas, rng: Rng, cross: Xy, q: Xy, road_a: F64, scale: float) -> Zone:
    """Streets off road A with sidewalks, parked cars and houses with gardens."""
    (xc, yc), (sx, sy), (w, h) = cross, q, cv.height.shape[::-1]
    ext_x = min(260.0 * scale, (w * cv.gsd - xc if sx > 0 else xc) - 10)
    ext_y = min(150.0 * scale, (h * cv.gsd - yc if sy > 0 else yc) - 5)
    streets = [xc + sx * d for d in np.arange(34.0, ext_x - 25, 62.0)]
    x0, x1, y1 = xc + sx * 8, (streets[-1] if streets else xc) + sx * 31, yc + sy * ext_y
    rect = np.array([[x0, yc], [x1, yc], [x1, y1], [x0, y1]])
    paint_surface(cv, [rect], ((66, 84, 46), (96, 106, 62)), 0.1)  # shows between the lots
    bldgs: list[Building] = []
    slots: list[Slot] = []
    trees: list[Tree] = []
    for x in streets:
        y0 = float(np.interp(x, road_a[:, 0], road_a[:, 1]))
        for pal, wd in ((CONCRETE, 14.0), (VERGE, 11.0), (ASPHALT, 6.0)):
            ends = np.array([[x, y0 + sy * wd / 2], [x, y1 - sy * 4]])  # round caps stop at road A
            paint_surface(cv, [ends], pal, 0.07, width_m=wd)
        slots += [
            (Box(x + side * 2.0, y0 + sy * d, math.pi / 2, 2.3, 0.9), 0.25)
            for d in np.arange(16.0, ext_y - 6, 6.5)
            for side in (-1, 1)
        ]
        for d in np.arange(16.0, ext_y - 10, rng.uniform(17, 21)):
            for side in (-1, 1):
                _house(cv, rng, x + side * 7, y0 + sy * d, side, bldgs, slots, trees)
    return bldgs, slots, trees, rect


def _house(
    cv: Canvas,
    rng: Rng,
    x: float,
    y: float,
    side: int,
    bldgs: list[Building],
    slots: list[Slot],
    trees: list[Tree],
) -> None:
    """A house on a lot whose street edge is at (x, y) [m], facing west (side 1) or east (-1)."""
    lot = Box(x + side * 12, y, 0.0, 11.7, 8.2)
    lawn = np.multiply(GRASS, rng.uniform(0.97, 1.03, 3)) * rng.uniform(0.9, 1.08)
    paint_surface(cv, [corners(lot)], lawn, 0.12)
    hl, hw, along_x = rng.uniform(4.5, 7), rng.uniform(3.5, 4.8), rng.random() < 0.5
    (ex, ey), eave = ((hl, hw) if along_x else (hw, hl)), rng.uniform(2.8, 6)
    front = x + side * rng.uniform(3, 6)  # setback behind the sidewalk
    box = Box(front + side * ex, y, (0 if along_x else math.pi / 2) + rng.normal(0, 0.03), hl, hw)
    roof, color = 1 + int(rng.random() < 0.4), ROOF_RGB[int(rng.integers(5))]
    state = 2 if rng.random() < 0.08 else 1
    bldgs.append(
        Building(
            box, eave, eave + hw * rng.uniform(0.45, 0.8), roof, color, state, rng.random() < 0.2
        )
    )
    drive = Box(
        (x - side * 4 + front) / 2,
        y + (ey - 1.6) * rng.choice((-1, 1)),
        0.0,
        (abs(front - x) + 4) / 2,
        1.5,
    )
    paint_surface(cv, [corners(drive)], CONCRETE, 0.05)
    slots.append((Box(front - side * 2.8, drive.y, 0.0, 2.3, 0.9), 0.5))
    back = front + side * 2 * ex
    trees += [
        _tree(rng, back + side * rng.uniform(4, 11), y + rng.uniform(-8, 8), (2, 4.5), (4, 10))
        for _ in range(int(rng.integers(0, 3)))
    ]


def shop(cv: Canvas, rng: Rng, cross: Xy, q: Xy, road_a: F64, scale: float) -> Zone:
    """A flat-roofed shop with rooftop plant behind a striped car park."""
    hl, hw = rng.uniform(18, 30) * scale, rng.uniform(11, 17) * scale
    x = cross[0] + q[0] * (16 + hl + rng.uniform(0, 15))
    lot = Box(x, float(np.interp(x, road_a[:, 0], road_a[:, 1])) + q[1] * 19, 0.0, hl, 9.5)
    main = Box(x, lot.y + q[1] * (hw + 13), 0.0, hl, hw)
    rect = corners(Box(x, (lot.y + main.y) / 2, 0.0, hl + 8, hw + 18))
    paint_surface(cv, [rect], GRASS, 0.1)
    paint_surface(cv, [corners(lot)], ASPHALT, 0.06)
    paint_surface(cv, [corners(main, 3.0)], CONCRETE, 0.05)
    stalls = np.arange(x - hl + 1.3, x + hl - 1.2, 2.6)
    lines = [
        np.array([[u, lot.y + v], [u, lot.y + v + 5]]) for u in stalls - 1.3 for v in (-9.5, 4.5)
    ]
    paint_surface(cv, lines, ((215, 215, 210), (232, 232, 228)), 0.03, width_m=0.15)
    eave = rng.uniform(7, 12)
    bldgs = [Building(main, eave, eave, 0, (150, 150, 148), 0, False)]
    bldgs += [
        Building(
            Box(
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
    slots = [(Box(u, lot.y + v, math.pi / 2, 2.3, 0.9), 0.6) for u in stalls for v in (-7, 7)]
    return bldgs, slots, trees, rect


def farm(cv: Canvas, rng: Rng, cross: Xy, q: Xy, road_a: F64, scale: float) -> Zone:
    """A gravel farmyard reached by a lane, with a row of barns and a farmhouse."""
    yard = Box(cross[0] + q[0] * rng.uniform(60, 110) * scale, 0.0, 0.0, 32 * scale, 22 * scale)
    y_road = float(np.interp(yard.x, road_a[:, 0], road_a[:, 1]))
    yard = yard._replace(y=y_road + q[1] * (yard.hw + rng.uniform(25, 60) * scale))
    paint_surface(cv, [np.array([[yard.x, y_road], [yard.x, yard.y]])], GRAVEL, 0.12, width_m=4.0)
    paint_surface(cv, [corners(yard, 6)], GRASS, 0.12)
    paint_surface(cv, [corners(yard)], GRAVEL, 0.12)
    bldgs, x = [], yard.x - yard.hl + 2
    while x + 2 * (bw := rng.uniform(6, 10) * scale) < yard.x + yard.hl - 2:
        bl, eave = rng.uniform(12, 20) * scale, rng.uniform(4, 7)
        rgb = ((168, 170, 172), (120, 70, 56), (96, 104, 98))[int(rng.integers(3))]
        barn = Box(x + bw, yard.y + q[1] * (yard.hw - bl - 1), math.pi / 2, bl, bw)
        bldgs.append(
            Building(barn, eave, eave + bw * rng.uniform(0.3, 0.5), 1, rgb, 0, rng.random() < 0.3)
        )
        x += 2 * bw + rng.uniform(4, 9)
    house = Box(yard.x + q[0] * (yard.hl + 12), yard.y - q[1] * yard.hw / 2, 0.0, 6.5, 5.0)
    bldgs.append(Building(house, 5.5, 9.0, 2, ROOF_RGB[int(rng.integers(2))], 0, False))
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
    return bldgs, [(Box(yard.x, yard.y, 0.3, 2.4, 1.0), 0.8)], trees, corners(yard, 20)


def woods(cv: Canvas, rng: Rng, cross: Xy, q: Xy, road_a: F64, scale: float) -> Zone:
    """A woodlot: a dense clump of crowns over dark forest floor."""
    rad = rng.uniform(25, 45) * scale
    cx = cross[0] + q[0] * (rad + rng.uniform(20, 60) * scale)
    cy = cross[1] + q[1] * (rad + rng.uniform(20, 40) * scale)
    a = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    rr = rad * (1 + 0.15 * np.sin(3 * a + rng.uniform(0, 6)))
    paint_surface(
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
    return [], [], trees, corners(Box(cx, cy, 0.0, rad, 0.8 * rad))


def tree_rows(
    rng: Rng, polys: list[F64], roads: list[tuple[F64, float]], rects: list[F64], size: Xy
) -> list[Tree]:
    """Hedgerows on some field edges, an avenue along road B, lone trees; off roads and zones."""
    cand = [
        (*(p + rng.normal(0, 0.8, 2)), rng.uniform(1.8, 3.5), rng.uniform(4, 9))
        for poly in polys
        for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True)
        if rng.random() < 0.15
        for p in resample(np.array([a, b]), rng.uniform(4, 6))
    ]
    res = resample(roads[1][0], 10.0)
    cand += [
        (*(p + side * (roads[1][1] / 2 + 4) * n), rng.uniform(3, 5), rng.uniform(8, 14))
        for side in (-1, 1)
        for p, n in zip(res, normals(res), strict=True)
        if rng.random() < 0.7
    ]
    n_lone = int(size[0] * size[1] / 5000)
    cand += [(*rng.uniform((0, 0, 3, 8), (*size, 6, 15)),) for _ in range(n_lone)]
    xy, r = np.array([c[:2] for c in cand]).reshape(-1, 2), np.array([c[2] for c in cand])
    ok = np.ones(len(cand), bool)
    for pts, wd in roads:
        d = np.hypot(*(xy[:, None, :] - resample(pts, 1.0)[None]).transpose(2, 0, 1)).min(1)
        ok &= d > wd / 2 + r + 1.5
    for rect in rects:
        ok &= ~np.all((xy > rect.min(0)) & (xy < rect.max(0)), axis=1)
    out = []
    for i in np.flatnonzero(ok):
        x, y, radius, height = (float(v) for v in cand[i][:4])
        out.append((x, y, radius, height, int(rng.integers(4)), float(rng.normal(1, 0.07))))
    return out
