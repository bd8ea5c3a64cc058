"""PNG plots of a run: the track over the map, and errors against time.

The track over the map is the paper's Fig. 6; errors with their 3-sigma envelope against
time its Fig. 5. matplotlib with the Agg backend: no display needed.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.evaluate import truth_at
from geonav.files import atomic_file
from geonav.imaging.camera import NadirCamera
from geonav.localize.fixes import LocalizerFix
from replay.flight.reader import Flight

logger = logging.getLogger(__name__)

STATUS_COLOURS = {
    "ok": "tab:green",
    "rejected_sigma": "tab:red",
    "rejected_edge": "tab:orange",
    "low_peak": "tab:purple",
    "degenerate_cov": "tab:gray",
    "off_map": "black",
}


def pyplot() -> Any:
    """The pyplot module, on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def map_overview(
    map_dir: Path | str, box_xy: npt.ArrayLike, max_side_px: int = 1200
) -> tuple[npt.NDArray[np.uint8], tuple[float, float, float, float]] | None:
    """A greyscale picture of the map's orthophoto over a world box, north up.

    Rendered by the map's own renderer with a camera that sees the whole box from above.

    Args:
        map_dir: A map folder.
        box_xy: (x_min, y_min, x_max, y_max) in the world frame [m].
        max_side_px: Longer side of the picture [px].

    Returns:
        (image uint8 (H, W), extent (x_min, x_max, y_min, y_max) for imshow), or None when
        the map cannot be opened.
    """
    from geonav.errors import GeonavError
    from geonav.imaging.render import Renderer
    from geonav.refmap.store import ReferenceMap

    x0, y0, x1, y1 = (float(v) for v in np.asarray(box_xy, dtype=np.float64))
    w_m, h_m = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
    scale = max_side_px / max(w_m, h_m)
    w_px, h_px = max(16, round(w_m * scale)), max(16, round(h_m * scale))
    cam = NadirCamera(width_px=w_px, height_px=h_px, hfov_deg=90.0)
    try:
        m = ReferenceMap.open(map_dir)
    except (GeonavError, OSError) as exc:
        logger.warning("no map background: %s", exc)
        return None
    try:
        # hfov 90 deg: the footprint is 2 x altitude wide; yaw 90 deg puts north up.
        r = Renderer(m.ortho, cam, altitude_m=w_m / 2)
        img = r.render([(x0 + x1) / 2, (y0 + y1) / 2, math.pi / 2])
    finally:
        m.close()
    # The view's right is the body's right: east when facing north.
    return img, (x0, x0 + w_m, y0, y0 + h_px / w_px * w_m)


def plot_track(
    out: Path, fixes: list[LocalizerFix], flight: Flight, map_dir: str | None = None
) -> Path:
    """Ground truth and every fix coloured by status, over the map (paper Fig. 6)."""
    plt = pyplot()
    gt = flight.read_ground_truth()
    xy = np.array([f.world_xy for f in fixes]).reshape(-1, 2)
    status = np.array([f.status.value for f in fixes])
    pts = [xy[np.all(np.isfinite(xy), axis=1)]]
    if gt is not None:
        pts.append(gt.world_t_body[:, :2])
    allp = np.concatenate(pts) if pts else np.zeros((0, 2))
    fig, ax = plt.subplots(figsize=(9, 7), dpi=110)
    if len(allp):
        lo, hi = allp.min(axis=0) - 25.0, allp.max(axis=0) + 25.0
        bg = map_overview(map_dir, [*lo, *hi]) if map_dir else None
        if bg is not None:
            ax.imshow(bg[0], cmap="gray", extent=bg[1], origin="upper", alpha=0.8)
    if gt is not None:
        ax.plot(gt.world_t_body[:, 0], gt.world_t_body[:, 1], "m-", lw=1.5, label="truth")
    for s, colour in STATUS_COLOURS.items():
        sel = status == s
        if sel.any():
            ax.plot(xy[sel, 0], xy[sel, 1], ".", ms=3, color=colour, label=f"{s} ({sel.sum()})")
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("fixes by status over the map")
    return save_figure(fig, out)


def plot_errors(out: Path, fixes: list[LocalizerFix], flight: Flight) -> Path:
    """Along- and cross-track error of every fix against time, with its 3-sigma envelope.

    As the paper's Fig. 5; rejected fixes in red. Axes: the path tangent at each fix.
    """
    plt = pyplot()
    gt = flight.read_ground_truth()
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), dpi=110, sharex=True)
    if gt is None or not fixes:
        return save_figure(fig, out)
    t = np.array([f.t_ns for f in fixes], dtype=np.int64)
    tr = truth_at(gt, t)
    xy = np.array([f.world_xy for f in fixes]).reshape(-1, 2)
    tan = np.array([f.tangent_yaw_rad for f in fixes])
    tan = np.where(np.isfinite(tan), tan, tr.track_yaw)
    cov = np.array([f.cov_along_cross_m2 for f in fixes]).reshape(-1, 2, 2)
    ok = np.array([f.accepted for f in fixes])
    d = xy - tr.world_xy
    c, s = np.cos(tan), np.sin(tan)
    err = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    ts = (t - t[0]) / 1e9
    for k, (ax, name) in enumerate(zip(axes, ("along track", "cross track"), strict=True)):
        sig3 = 3 * np.sqrt(np.clip(cov[:, k, k], 0, None))
        ax.fill_between(ts, -sig3, sig3, color="tab:blue", alpha=0.2, label="3 sigma")
        ax.plot(ts[ok], err[ok, k], ".", ms=2, color="tab:green", label="accepted")
        ax.plot(ts[~ok], err[~ok, k], ".", ms=2, color="tab:red", label="rejected")
        ax.set_ylabel(f"{name} error [m]")
        finite = err[np.isfinite(err[:, k]), k]
        lim = max(2.0, float(np.percentile(np.abs(finite), 99)) * 1.2) if len(finite) else 2.0
        env = sig3[np.isfinite(sig3)]
        if len(env):  # show the envelope's edge too, within reason
            lim = max(lim, min(1.15 * float(np.median(env)), 25.0))
        ax.set_ylim(-lim, lim)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time [s]")
    return save_figure(fig, out)


def save_figure(fig: Any, out: Path) -> Path:
    """Lay out `fig`, write it to `out` as PNG (atomically) and close it."""
    fig.tight_layout()
    with atomic_file(out) as tmp:
        fig.savefig(tmp, format="png")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return out
