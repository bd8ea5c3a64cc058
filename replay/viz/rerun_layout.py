"""How geonav's Rerun recording looks: the default blueprint and the drawing helpers.

`default_blueprint` lays the viewer out: the world (ENU, top-down) on the left; on the right
the live image over its best reference, beside the kernel-weight heat map, and below them
the time series (errors, timings, IMU) in tabs. The helpers turn a covariance into its
3-sigma ring and kernel weights into colours and a heat-map image; the constants are the
drawing heights and colours of the world view's layers.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.api import VisualizerLike
from rerun.encodings import EntityPathLike

from replay.viz import rerun_paths as P

FloatArray = npt.NDArray[np.float64]


# Drawing heights above the orthophoto [m], bottom to top, so that layers never z-fight.
Z_GRID, Z_PATH, Z_TRUTH, Z_WINDOW, Z_FIX, Z_FUSED = 0.05, 0.1, 0.2, 0.3, 0.4, 0.5


GREEN, RED, BLUE, MAGENTA = (40, 200, 60), (230, 40, 40), (30, 140, 255), (230, 60, 230)


PATH_COLOUR, GRID_COLOUR = (255, 210, 0), (190, 190, 200)


def xyz(xy: npt.ArrayLike, z: float) -> FloatArray:
    """Points (N, 3) [m] of horizontal positions (N, 2) [m] drawn at height `z` [m]."""
    a = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([a, np.full(len(a), z)])


def decimate(n: int, max_n: int) -> npt.NDArray[np.intp]:
    """Indices of at most max_n of n items, evenly spread, first and last kept."""
    if n <= max_n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_n).round().astype(np.intp))


def timestamps(t_ns: npt.ArrayLike) -> npt.NDArray[np.datetime64]:
    """Times [ns] as numpy datetimes, for Rerun's timestamp timelines."""
    return np.asarray(t_ns, dtype=np.int64).astype("datetime64[ns]")


def ellipse_xy(
    centre: npt.ArrayLike, cov: npt.ArrayLike, k_sigma: float = 3.0, n: int = 48
) -> FloatArray | None:
    """Points (n+1, 2) of the k-sigma ellipse of a 2x2 covariance, or None if not finite.

    Args:
        centre: Centre (2,), same frame and unit as the covariance's square root.
        cov: Covariance (2, 2).
        k_sigma: Half axes are k_sigma x the standard deviations along the eigenvectors.
        n: Segments of the closed ring.
    """
    centre = np.asarray(centre, dtype=np.float64).reshape(2)
    cov = np.asarray(cov, dtype=np.float64).reshape(2, 2)
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(centre))):
        return None
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    half = k_sigma * np.sqrt(np.clip(vals, 0.0, None))
    t = np.linspace(0.0, 2.0 * math.pi, n + 1)
    unit = np.stack([np.cos(t), np.sin(t)])  # (2, n+1)
    ring: FloatArray = centre[None, :] + (vecs @ (half[:, None] * unit)).T
    return ring


def sigma3(cov: npt.ArrayLike) -> float:
    """3 x the largest standard deviation of a 2x2 covariance [same unit as sqrt(cov)]."""
    cov = np.asarray(cov, dtype=np.float64).reshape(2, 2)
    if not np.all(np.isfinite(cov)):
        return math.nan
    return 3.0 * math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (cov + cov.T))[-1]), 0.0))


def viridis_rgb(values: FloatArray) -> npt.NDArray[np.uint8]:
    """RGB (..., 3) of values in [0, 1] (NaN: dark grey) through matplotlib's viridis."""
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    finite = np.isfinite(values)
    rgb = (np.asarray(cmap(np.where(finite, np.clip(values, 0, 1), 0.0)))[..., :3] * 255).round()
    rgb[~finite] = 40
    return rgb.astype(np.uint8)


def weight_heatmap(
    weights: npt.ArrayLike, station_m: npt.ArrayLike, lateral_index: npt.ArrayLike
) -> npt.NDArray[np.uint8]:
    """The kernel weights over a window as an RGB image.

    Rows are stations, the furthest ahead on top; columns are lateral indices, the
    leftmost (largest index: offsets are positive to the left) on the left, so that the
    picture is oriented like the live image (up = forward). Weights are scaled by their
    maximum; cells without a reference are dark grey.

    Shape:
        weights, station_m, lateral_index: (K,). Returns (S, L, 3) uint8 for S distinct
        stations and L = max - min lateral index + 1.
    """
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    s = np.round(np.asarray(station_m, dtype=np.float64).reshape(-1), 6)
    lat = np.asarray(lateral_index, dtype=np.int64).reshape(-1)
    if not (len(w) == len(s) == len(lat)) or len(w) == 0:
        raise ValueError(f"weights {w.shape}, station_m {s.shape}, lateral_index {lat.shape}")
    stations = np.unique(s)
    rows = len(stations) - 1 - np.searchsorted(stations, s)
    cols = lat.max() - lat
    grid = np.full((len(stations), int(lat.max() - lat.min()) + 1), np.nan)
    top = np.nanmax(w) if np.any(np.isfinite(w)) else math.nan
    grid[rows, cols] = w / top if top > 0 else w
    return viridis_rgb(grid)


def ground_quad(img: npt.NDArray[np.uint8], bounds: tuple[float, float, float, float]) -> rr.Mesh3D:
    """An image of the ground (north up) as a textured quad at z = 0.

    `bounds` is (x0, x1, y0, y1) in the world frame [m].
    """
    x0, x1, y0, y1 = bounds
    rgb = np.repeat(img[:, :, None], 3, axis=2) if img.ndim == 2 else img[:, :, :3]
    h, w = rgb.shape[:2]
    u0, v0 = 0.5 / w, 0.5 / h  # half a pixel in, so edges do not wrap
    return rr.Mesh3D(
        # Image top is north (y1): top-left, top-right, bottom-right, bottom-left.
        vertex_positions=[[x0, y1, 0.0], [x1, y1, 0.0], [x1, y0, 0.0], [x0, y0, 0.0]],
        vertex_texcoords=[[u0, v0], [1 - u0, v0], [1 - u0, 1 - v0], [u0, 1 - v0]],
        triangle_indices=[[0, 2, 1], [0, 3, 2]],
        vertex_normals=[[0.0, 0.0, 1.0]] * 4,
        albedo_texture=np.ascontiguousarray(rgb),
    )


def default_blueprint(map_box_xy: npt.ArrayLike | None = None) -> rrb.Blueprint:
    """The layout: the world on the left; images, heat map and plots on the right.

    Args:
        map_box_xy: (x_min, y_min, x_max, y_max) of the area to look at [m], world frame;
            the 3-D eye starts above its centre looking straight down, north up.
    """
    eye = None
    if map_box_xy is not None:
        x0, y0, x1, y1 = (float(v) for v in np.asarray(map_box_xy, dtype=np.float64))
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        # The view is about 1.3 x wider than high; its vertical field of view is ~ 60 deg.
        h = 0.9 * max((x1 - x0) / 1.3, y1 - y0, 20.0)
        eye = rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital,
            position=[cx, cy - 1e-3 * h, h],
            look_target=[cx, cy, 0.0],
            eye_up=[0.0, 0.0, 1.0],
        )
    history = rrb.VisibleTimeRanges(
        [
            rrb.VisibleTimeRange(
                timeline,
                start=rrb.TimeRangeBoundary.infinite(),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            )
            for timeline in (P.TIMELINE_TIME, P.TIMELINE_FRAME)
        ]
    )
    overrides: dict[EntityPathLike, VisualizerLike | Iterable[VisualizerLike]]
    overrides = {path: history for path in P.HISTORY}
    overrides.update({path: rrb.EntityBehavior(interactive=False) for path in P.NON_INTERACTIVE})
    world = rrb.Spatial3DView(
        origin=P.WORLD,
        name="World (ENU)",
        line_grid=rrb.LineGrid3D(visible=False),
        eye_controls=eye,
        background=rrb.BackgroundKind.SolidColor,
        overrides=overrides,
    )
    images = rrb.Vertical(
        rrb.Spatial2DView(origin=P.LIVE_IMAGE, name="Live image"),
        rrb.Spatial2DView(origin=P.REFERENCE_IMAGE, name="Best reference"),
    )
    heat = rrb.Spatial2DView(origin=P.HEATMAP, name="Kernel weights")
    plots = rrb.Tabs(
        rrb.TimeSeriesView(origin=P.ERROR, name="Errors [m]", plot_legend=rrb.Corner2D.LeftTop),
        rrb.TimeSeriesView(origin=P.TIMING, name="Timings [ms]"),
        rrb.TimeSeriesView(origin=P.IMU_GYRO, name="Gyro [rad/s]"),
        rrb.TimeSeriesView(origin=P.IMU_ACCEL, name="Accel [m/s²]"),
    )
    right = rrb.Vertical(
        rrb.Horizontal(images, heat, column_shares=[3, 2]), plots, row_shares=[3, 2]
    )
    return rrb.Blueprint(
        rrb.Horizontal(world, right, column_shares=[3, 2]),
        rrb.TimePanel(timeline=P.TIMELINE_TIME, state="collapsed", play_state="following"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=True,
    )
