"""Which codes find the right reference across dates: retrieval by place, at given bytes.

For every shared cross-date place (the four LEVIR-CD pairs at 40 m, the ten SZTAKI
AirChange places at 300 m; B co-registered onto A by phase correlation,
`replay.runs.image_pairs.coregister`), --queries views of B at random poses and headings
inside the image, each against the views of A at the same heading on a 9 x 9 grid of
offsets out to the localizer's window (+-4 m at 40 m, +-30 m at 300 m: `map_scale`). A
view is the map camera's (320 x 160, 90 deg), normalised as the encoders normalise it
(`grad` or `unit`) and shrunk to 40 x 80 as `PcaEncoder` shrinks it. Scored per place: the
share of queries whose most similar reference lies within one grid step of the truth
("success"), the mean distance of that reference from the truth, and the share of
queries whose best similarity beats the 99% quantile of the place's null ("above_null_99":
each query's best similarity to 20 views of A a footprint or more away, at its heading;
the localizer refuses a fix under its map's null, `null_peak_weight`).

Codes compared (bytes per reference image in brackets):

- ``full``: the shrunk normalised view itself, 3,200 values (its NCC; no compression);
- ``pca-grad-D`` and ``pca-unit-D``: PCA fitted on 600 views of the place's own A
  (what `geonav map train --encoder pca` fits), D = 64, 128, 256 (2 D in float16);
- ``rp-D``: D random projections of the standardised view (2 D);
- ``bits-N``: the signs of N random projections (N / 8), compared by agreement;
- ``learned-D``: a linear code trained with a matching objective on the *other* places
  (`--folds` folds of places, each held out in turn, plus procedural worlds of two
  epochs): a view of one date must score highest against the same pose's view of the
  other date among displaced ones (soft targets exp(-d^2 / 2 s^2), s = altitude / 80).
  Needs torch.

Prints one JSON object: per place and code, success and mean error; pooled per set.
Run: `.venv/bin/python bench/code_retrieval.py [--queries 100] [--skip-learned]`
(about 4 minutes on 2 cores, most of it rendering).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geonav.codes.encoder import preprocess
from replay.runs.image_pairs import coregister, find_pairs, read_gray

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
W, H = 320, 160
SMALL = (80, 40)
NULL_VIEWS = 20
"""Views of other ground per query: its null peak is the best of their similarities."""
Codes = Callable[[np.ndarray], np.ndarray]


class Place:
    """Two dates of one place as grey images on one pixel grid, and nadir views of them."""

    def __init__(self, name: str, a: np.ndarray, b: np.ndarray, gsd_m: float, alt_m: float):
        self.name, self.a, self.b, self.gsd, self.alt = name, a, b, gsd_m, alt_m
        self.window = 4.0 * max(1.0, alt_m / 40.0)  # the localizer's, LocalizerConfig.for_map
        self.g = 2.0 * alt_m / W  # view ground pixel, 90 deg across 320 px [m]
        self.size_m = (a.shape[1] * gsd_m, a.shape[0] * gsd_m)

    def view(self, img: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
        """The level nadir view at (x, y) [m, from the image's bottom left], body forward =
        yaw from east, as a similarity warp of the image (exact for a flat orthophoto)."""
        g, s, c, sn = self.g, self.gsd, math.cos(yaw), math.sin(yaw)
        # view (u, v) -> ground: forward (H/2 - v - 0.5) g, right (u - W/2 + 0.5) g
        ex = np.array([g * sn, -g * c, x + (H / 2 - 0.5) * g * c - (W / 2 - 0.5) * g * sn])
        ey = np.array([-g * c, -g * sn, y + (H / 2 - 0.5) * g * sn + (W / 2 - 0.5) * g * c])
        m = np.stack([ex / s, -ey / s])
        m[0, 2] -= 0.5
        m[1, 2] += self.a.shape[0] - 0.5
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        return cv2.warpAffine(img, m, (W, H), flags=flags)

    def fits(self, x: float, y: float, yaw: float, margin_m: float) -> bool:
        """Whether the view at the pose, grown by `margin_m`, lies inside the image."""
        hw, hh = W / 2 * self.g + margin_m, H / 2 * self.g + margin_m
        c, sn = abs(math.cos(yaw)), abs(math.sin(yaw))
        ex, ey = hh * c + hw * sn, hh * sn + hw * c
        return ex < x < self.size_m[0] - ex and ey < y < self.size_m[1] - ey

    def pose(self, rng: np.random.Generator, margin_m: float) -> tuple[float, float, float]:
        """A random pose whose view, grown by `margin_m`, lies inside the image."""
        for _ in range(100_000):
            x, y = rng.uniform(0, self.size_m[0]), rng.uniform(0, self.size_m[1])
            yaw = rng.uniform(-math.pi, math.pi)
            if self.fits(x, y, yaw, margin_m):
                return x, y, yaw
        raise RuntimeError(f"{self.name}: no view fits inside the image")


def small(view: np.ndarray, norm: str) -> np.ndarray:
    """A view as PCA sees it: normalised, shrunk to 40 x 80 (float32)."""
    x = preprocess(view, norm)[0, 0]
    return cv2.resize(x, SMALL, interpolation=cv2.INTER_AREA)


def places(root: Path) -> list[Place]:
    out = []
    for sub, gsd, alt in (("levir_cd", 0.5, 40.0), ("sztaki", 1.5, 300.0)):
        for p in find_pairs(root / sub):
            a, b = read_gray(p.a), read_gray(p.b)
            dx, dy, _ = coregister(a, b)  # B(c + dx, r + dy) shows A(c, r)
            shift = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
            flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
            b = cv2.warpAffine(b, shift, b.shape[::-1], flags=flags, borderMode=cv2.BORDER_REFLECT)
            out.append(Place(p.name.split("_0")[0], a, b, gsd, alt))
    return out


def synth_places(seeds: range) -> list[Place]:
    from geonav.world.synth import synth_world

    out = []
    for s in seeds:
        a, b = (
            cv2.cvtColor(synth_world((400.0, 300.0), s, 0.25, epoch=e).rgb, cv2.COLOR_RGB2GRAY)
            for e in (0, 1)
        )
        out.append(Place(f"synth{s}", a, b, 0.25, 40.0))
    return out


def query_set(p: Place, n: int, norm: str, seed: int) -> dict[str, np.ndarray]:
    """n queries of B, each with its 81 references of A; 600 views of A to fit PCA on."""
    rng = np.random.default_rng(seed)
    step = p.window / 4
    g = np.arange(-4, 5) * step
    off = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    live = np.empty((n, SMALL[1], SMALL[0]), np.float32)
    refs = np.empty((n, len(off), SMALL[1], SMALL[0]), np.float32)
    poses = [p.pose(rng, p.window * 1.5) for _ in range(n)]
    for i, (x, y, yaw) in enumerate(poses):
        live[i] = small(p.view(p.b, x, y, yaw), norm)
        for j, (ox, oy) in enumerate(off):
            refs[i, j] = small(p.view(p.a, x + ox, y + oy, yaw), norm)
    fit = np.stack([small(p.view(p.a, *p.pose(rng, 0.0)), norm) for _ in range(600)])
    # Other ground of the same map: views of A a footprint or more from the query's pose
    # (the localizer's null, `null_peak_weight`), at the query's heading where one fits.
    far = np.zeros((n, NULL_VIEWS, SMALL[1], SMALL[0]), np.float32)
    has_far = np.zeros(n, bool)
    rng = np.random.default_rng(seed + 1)
    for i, (x, y, yaw) in enumerate(poses):
        got = []
        for _ in range(2000):
            if len(got) == NULL_VIEWS:
                break
            fx, fy, _ = p.pose(rng, 0.0)
            if math.hypot(fx - x, fy - y) >= H * p.g and p.fits(fx, fy, yaw, 0.0):
                got.append(small(p.view(p.a, fx, fy, yaw), norm))
        if len(got) == NULL_VIEWS:
            far[i], has_far[i] = np.stack(got), True
    return {
        "live": live,
        "refs": refs,
        "off": off,
        "fit": fit,
        "step": np.float64(step),
        "far": far[has_far],
        "far_of": np.flatnonzero(has_far),
    }


def standardised(v: np.ndarray) -> np.ndarray:
    x = v.reshape(len(v), -1).astype(np.float64)
    x = x - x.mean(axis=1, keepdims=True)
    return x / (x.std(axis=1, keepdims=True) + 1e-9)


def unit_rows(c: np.ndarray) -> np.ndarray:
    return c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12)


def pca_codes(fit: np.ndarray, dim: int) -> Codes:
    x = standardised(fit)
    mean = x.mean(axis=0)
    vt = np.linalg.svd(x - mean, full_matrices=False)[2][:dim]
    return lambda v: unit_rows((standardised(v) - mean) @ vt.T)


def projection_codes(dim: int, bits: bool, seed: int = 0) -> Codes:
    proj = np.random.default_rng(seed).normal(size=(SMALL[0] * SMALL[1], dim))
    if bits:  # sign agreement, as +-1 / sqrt(N): the inner product is 1 - 2 (Hamming / N)
        return lambda v: np.where(standardised(v) @ proj > 0, 1.0, -1.0) / math.sqrt(dim)
    return lambda v: unit_rows(standardised(v) @ proj)


def score(codes: Codes, q: dict[str, np.ndarray]) -> dict[str, float]:
    n, m = q["refs"].shape[:2]
    zl = codes(q["live"])
    zr = codes(q["refs"].reshape(n * m, *q["refs"].shape[2:])).reshape(n, m, -1)
    sim = np.einsum("nd,nmd->nm", zl, zr)
    best = sim.argmax(axis=1)
    err = np.linalg.norm(q["off"][best], axis=1)
    out = {
        "success": round(float(np.mean(err <= q["step"] * math.sqrt(2) + 1e-6)), 3),
        "mean_err_m": round(float(err.mean()), 2),
    }
    if len(q["far_of"]):  # the true peak against the place's null peaks, at 1% false alarm
        far = q["far"]
        zf = codes(far.reshape(-1, *far.shape[2:])).reshape(len(far), far.shape[1], -1)
        null = np.einsum("nd,nmd->nm", zl[q["far_of"]], zf).max(axis=1)
        out["above_null_99"] = round(float(np.mean(sim.max(axis=1) > np.quantile(null, 0.99))), 3)
    return out


def pairs_for_training(p: Place, n: int, k: int, seed: int) -> tuple[np.ndarray, ...]:
    """n poses: a view of one date (either) and k views of the other, the first at the
    pose, two within a quarter window, the rest anywhere in the window; their offsets."""
    rng = np.random.default_rng(seed)
    live = np.empty((n, SMALL[1], SMALL[0]), np.float32)
    refs = np.empty((n, k, SMALL[1], SMALL[0]), np.float32)
    off = rng.uniform(-p.window, p.window, (n, k, 2))
    off[:, 0] = 0.0
    off[:, 1:3] *= 0.25
    for i in range(n):
        x, y, yaw = p.pose(rng, p.window * 1.5)
        qi, ri = (p.b, p.a) if i % 2 == 0 else (p.a, p.b)
        live[i] = small(p.view(qi, x, y, yaw), "grad")
        for j in range(k):
            refs[i, j] = small(p.view(ri, x + off[i, j, 0], y + off[i, j, 1], yaw), "grad")
    return live, refs, off, np.full(n, p.alt / 80.0)


def learned_codes(parts: list[tuple[np.ndarray, ...]], dim: int, steps: int, seed: int) -> Codes:
    """A linear code trained to match across dates on the places' `pairs_for_training`."""
    import torch
    import torch.nn.functional as F

    torch.manual_seed(seed)
    torch.set_num_threads(2)
    live, refs, off, sig = (np.concatenate(c) for c in zip(*parts, strict=True))
    k = refs.shape[1]
    lin = torch.nn.Linear(SMALL[0] * SMALL[1], dim)
    opt = torch.optim.AdamW(lin.parameters(), lr=2e-3, weight_decay=1e-4)
    rng = np.random.default_rng(seed)

    def embed(x: np.ndarray) -> torch.Tensor:
        return F.normalize(lin(torch.from_numpy(standardised(x).astype(np.float32))), dim=1)

    for _ in range(steps):
        idx = rng.choice(len(live), 32, replace=False)
        zl, zr = embed(live[idx]), embed(refs[idx].reshape(-1, SMALL[1], SMALL[0]))
        logits = zl @ zr.T / 0.07
        target = np.zeros((32, 32 * k))
        w = np.exp(-(off[idx] ** 2).sum(-1) / (2 * sig[idx, None] ** 2))
        for i in range(32):
            target[i, i * k : (i + 1) * k] = w[i] / w[i].sum()
        loss = -(torch.from_numpy(target).float() * F.log_softmax(logits, 1)).sum(1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return lambda v: embed(v).detach().numpy().astype(np.float64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=SHARED, help="folder with levir_cd/, sztaki/")
    ap.add_argument("--queries", type=int, default=100, help="queries per place")
    ap.add_argument("--folds", type=int, default=3, help="folds of places for learned codes")
    ap.add_argument("--steps", type=int, default=1500, help="training steps per fold")
    ap.add_argument("--skip-learned", action="store_true", help="no learned codes (no torch)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    if not (args.data / "levir_cd").is_dir() or not (args.data / "sztaki").is_dir():
        sys.exit(f"{args.data}: expected folders levir_cd/ and sztaki/ (the shared data)")
    t0 = time.perf_counter()
    every = places(args.data)
    out: dict[str, Any] = {"bench": "code_retrieval", "queries": args.queries, "places": {}}
    learned: dict[str, Codes] = {}
    if not args.skip_learned:
        synth = synth_places(range(100, 106))
        data = {p.name: pairs_for_training(p, 300, 8, i) for i, p in enumerate(every + synth)}
        for f in range(args.folds):
            held = every[f :: args.folds]
            rest = [data[p.name] for p in every + synth if p not in held]
            for d in (64, 256):
                codes = learned_codes(rest, d, args.steps, seed=f)
                for p in held:
                    learned[f"{p.name}/{d}"] = codes
    for p in every:
        qg = query_set(p, args.queries, "grad", args.seed)
        qu = query_set(p, args.queries, "unit", args.seed)
        row = {"full": score(lambda v: unit_rows(standardised(v)), qg)}
        for d in (64, 128, 256):
            row[f"pca-grad-{d}"] = score(pca_codes(qg["fit"], d), qg)
            row[f"pca-unit-{d}"] = score(pca_codes(qu["fit"], d), qu)
        row["rp-128"] = score(projection_codes(128, False), qg)
        row["bits-2048"] = score(projection_codes(2048, True), qg)
        row["bits-1024"] = score(projection_codes(1024, True), qg)
        for d in (64, 256):
            if f"{p.name}/{d}" in learned:
                row[f"learned-{d}"] = score(learned[f"{p.name}/{d}"], qg)
        out["places"][p.name] = row
        print(p.name, json.dumps(row), file=sys.stderr, flush=True)
    pooled: dict[str, dict[str, dict[str, float]]] = {}
    for set_name, alt in (("levir_40m", 40.0), ("sztaki_300m", 300.0)):
        rows = [out["places"][p.name] for p in every if p.alt == alt]
        pooled[set_name] = {
            code: {
                m: round(float(np.mean([r[code][m] for r in rows if m in r[code]])), 3)
                for m in ("success", "mean_err_m", "above_null_99")
            }
            for code in rows[0]
        }
    out["pooled"] = pooled
    out["bytes_per_reference"] = {
        "full": 3200,
        **{f"pca-{n}-{d}": 2 * d for n in ("grad", "unit") for d in (64, 128, 256)},
        "rp-128": 256,
        "bits-2048": 256,
        "bits-1024": 128,
        "learned-64": 128,
        "learned-256": 512,
    }
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
