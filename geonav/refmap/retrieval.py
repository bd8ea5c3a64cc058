"""Do the codes discriminate? Best-match retrieval of live views against a map's references.

A live view is rendered at a random pose between the grid points (along track anywhere,
lateral within +-4 m, yaw jittered); its code is compared with every reference code in the
+-4 m window around its true station, and the retrieval is a hit when the best match lies
within 0.5 m of the true position (the grid spacing is 0.5 m, so the nearest reference is at
most 0.35 m away). This is the figure of the codes issue, used both to choose the epoch of a
training run (on held-out stations) and by ``bench/codes.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from geonav.geo.path import PathPolyline
from geonav.refmap.grid import ReferenceGrid

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]
HIT_RADIUS_M = 0.5
"""A best match within this distance of the truth is a hit [m]."""


def random_live_poses(
    path: PathPolyline,
    n: int,
    seed: int,
    lateral_m: float = 4.0,
    yaw_sigma_deg: float = 0.5,
    station_ranges_m: list[tuple[float, float]] | None = None,
    margin_m: float = 4.0,
) -> tuple[F64, F64]:
    """Random poses near the path: (n, 3) world (x, y, yaw) and their stations (n,).

    Args:
        path: The planned path (world frame).
        n: Number of poses.
        seed: Seed of the draw.
        lateral_m: Lateral offsets are uniform in +-lateral_m [m].
        yaw_sigma_deg: Standard deviation of the yaw jitter about the tangent [deg].
        station_ranges_m: Draw stations only inside these [start, end] ranges (held-out
            stations), each chosen in proportion to its length; default: the whole path.
        margin_m: Keep stations this far from the path's ends [m].
    """
    rng = np.random.default_rng(seed)
    lo, hi = margin_m, path.length_m - margin_m
    if hi <= lo:
        raise ValueError(f"path of {path.length_m:.1f} m is too short for a {margin_m} m margin")
    ranges = [(lo, hi)] if station_ranges_m is None else station_ranges_m
    clipped = np.array([(max(a, lo), min(b, hi)) for a, b in ranges], dtype=float).reshape(-1, 2)
    clipped = clipped[clipped[:, 1] > clipped[:, 0]]
    if len(clipped) == 0:
        raise ValueError("no station range lies inside the path's margins")
    lengths = clipped[:, 1] - clipped[:, 0]
    pick = rng.choice(len(clipped), size=n, p=lengths / lengths.sum())
    s = clipped[pick, 0] + rng.uniform(0.0, 1.0, n) * lengths[pick]
    lat = rng.uniform(-lateral_m, lateral_m, n)
    yaw = path.tangent_yaw_at(s)
    left = np.column_stack([-np.sin(yaw), np.cos(yaw)])
    xy = path.point_at(s) + lat[:, None] * left
    yaw = yaw + np.radians(rng.normal(0.0, yaw_sigma_deg, n))
    return np.column_stack([xy, yaw]), s


def station_ranges(
    stations_m: npt.ArrayLike, spacing_m: float, gap_m: float | None = None
) -> list[tuple[float, float]]:
    """Stations (any order, repeats allowed) as [start, end] ranges.

    Each range is widened by half a grid spacing; stations closer than `gap_m` (default 1.5
    spacings) share a range.
    """
    st = np.unique(np.asarray(stations_m, dtype=float))
    if len(st) == 0:
        return []
    gap = 1.5 * spacing_m if gap_m is None else gap_m
    breaks = np.flatnonzero(np.diff(st) > gap) + 1
    return [
        (float(b[0]) - spacing_m / 2, float(b[-1]) + spacing_m / 2) for b in np.split(st, breaks)
    ]


@dataclass(frozen=True)
class RetrievalResult:
    """Best-match retrieval over a set of live views."""

    hit_rate: float
    """Share of live views whose best match is within `HIT_RADIUS_M` of the truth [-]."""
    median_error_m: float
    """Median distance between the best match and the truth [m]."""
    errors_m: F64
    """Per live view, that distance (n,) [m]."""


def best_match(
    ref_codes: F32,
    grid: ReferenceGrid,
    live_codes: F32,
    live_xyyaw: F64,
    live_station_m: F64,
    half_width_m: float = 4.0,
    ref_index: npt.NDArray[np.intp] | None = None,
) -> RetrievalResult:
    """Match each live code against the references in its +-half_width window.

    Args:
        ref_codes: Codes of the grid references `ref_index` (K, D); every window must be
            among them.
        grid: The map's reference grid.
        live_codes: (n, D) codes of the live views.
        live_xyyaw: (n, 3) true world poses of the live views.
        live_station_m: (n,) their true stations [m].
        half_width_m: Window half-width along track [m].
        ref_index: Sorted grid indices of the rows of `ref_codes`; default: all of the grid.
    """
    index = np.arange(len(grid)) if ref_index is None else np.asarray(ref_index, np.intp)
    if len(index) != len(ref_codes):
        raise ValueError(f"{len(ref_codes)} reference codes for {len(index)} indices")
    errors = np.empty(len(live_codes))
    for k in range(len(live_codes)):
        sl = grid.window(float(live_station_m[k]), half_width_m)
        lo, hi = np.searchsorted(index, [sl.start, sl.stop])
        if hi - lo != sl.stop - sl.start or hi <= lo:
            raise ValueError(f"window {sl} of live view {k} is not among the references given")
        j = int(index[lo + int(np.argmax(ref_codes[lo:hi] @ live_codes[k]))])
        errors[k] = float(np.hypot(*(grid.world_xyyaw[j, :2] - live_xyyaw[k, :2])))
    return RetrievalResult(
        hit_rate=float(np.mean(errors <= HIT_RADIUS_M)) if len(errors) else float("nan"),
        median_error_m=float(np.median(errors)) if len(errors) else float("nan"),
        errors_m=errors,
    )


@dataclass(frozen=True)
class HeldOutRetrieval:
    """Live views at held-out stations and the references their windows cover.

    Built once before training; `score` then rates any encoder on it. References are the
    grid views (the map's own), so a hit means the nearest held-out reference was found
    among its neighbours, none of which the model was trained on within 0.5 m.
    """

    grid: ReferenceGrid
    ref_index: npt.NDArray[np.intp]
    """Sorted grid indices of every reference some window covers."""
    live_views: U8
    live_xyyaw: F64
    live_station_m: F64
    half_width_m: float = 4.0

    @classmethod
    def build(
        cls,
        grid: ReferenceGrid,
        path: PathPolyline,
        render: Callable[[F64], U8],
        val_stations_m: npt.ArrayLike,
        n: int = 300,
        seed: int = 1,
        block_m: float = 4.0,
        half_width_m: float = 4.0,
    ) -> HeldOutRetrieval:
        """Draw `n` live poses inside the held-out blocks and render them.

        Lateral offsets are uniform within +-4 m, or the grid's lateral extent if smaller.

        Args:
            grid: The map's grid.
            path: Its planned path.
            render: Renders (n, 3) world poses into uint8 (n, H, W) views.
            val_stations_m: Stations of the held-out views [m] (any order, repeats allowed).
            n: Live views to draw.
            seed: Seed of the draw.
            block_m: Held-out stations closer than this merge into one range [m].
            half_width_m: Window half-width along track [m].
        """
        spacing = grid.config.spacing_m
        ranges = station_ranges(val_stations_m, spacing, min(block_m, 1.5 * spacing))
        if not ranges:
            raise ValueError("no held-out stations")
        lateral = min(4.0, grid.config.lateral_m)  # live views stay inside the grid
        poses, stations = random_live_poses(
            path, n, seed, lateral_m=lateral, station_ranges_m=ranges, margin_m=half_width_m
        )
        windows = [grid.window(float(s), half_width_m) for s in stations]
        index = np.unique(np.concatenate([np.arange(w.start, w.stop) for w in windows]))
        return cls(grid, index, render(poses), poses, stations, half_width_m)

    def score(self, encode: Callable[[U8], F32], ref_views: U8) -> float:
        """Hit rate of an encoder.

        Args:
            encode: uint8 views (B, H, W) -> unit codes (B, D).
            ref_views: The grid views of `ref_index`, uint8 (K, H, W).
        """
        return best_match(
            encode(ref_views),
            self.grid,
            encode(self.live_views),
            self.live_xyyaw,
            self.live_station_m,
            self.half_width_m,
            ref_index=self.ref_index,
        ).hit_rate
