"""The position stage of the kernel localizer (paper III-C eq. 1-4, and III-D): weights to a fix.

One live code against the reference codes of a window of the map:

1. ``w = Y^T y``: inner products of the live code ``y`` (D,) with the window's codes
   ``Y`` (K, D). Codes are unit-norm, so the weights are cosine similarities.
2. Threshold. The paper sets "all values of the weights less than one standard
   deviation of the max weight to zero"; we read it as
   ``w_th,i = w_i if w_i >= max(w) - std(w) else 0``, with the population standard
   deviation (ddof = 0) of the window's K weights. Kept weights keep their value (a
   kept negative one, possible only when std(w) > max(w), becomes 0).
3. ``w_bar = w_th / sum(w_th)`` and ``(x, y) = sum_i w_bar_i x_i`` over the reference
   positions.
4. Covariance from the *original* weights (paper eq. 4),
   ``P = sum_i p_i (x_i - x_hat)(x_i - x_hat)^T``. The paper does not say how the
   original weights are scaled; we take ``p = max(w, 0) / sum(max(w, 0))`` (negative
   similarities clipped to 0, then normalised to sum 1), so P is a proper weighted
   second moment about the thresholded mean, in m^2, independent of the code scale.
5. Reject (III-D) when sigma_x or sigma_y (world axes) exceeds `reject_sigma_m`.

   With step 4's normalisation P is bounded by the window's geometry: for the
   paper's +-4 m window and +-5 m grid, sigma_along <= 8 m and only exceeds 5 m when the
   thresholded mean sits far from the bulk of the weights (near an edge). Two equal
   peaks at the two along-track ends give sigma_along = 4 m, which the paper's 5 m does
   not reject, and a peak on the along-track edge is not rejected either unless the
   rest of the weights lie far from it. So, beside the paper's rule, a fix whose best
   reference lies on the first or last station of the window is `REJECTED_EDGE`
   (`LocalizerConfig.reject_edge`): its true peak may lie outside the window.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from geonav.localize.config import LocalizerConfig
from geonav.localize.fixes import FixStatus

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class KernelFix:
    """What the kernel makes of one window's weights (position only).

    Shape:
        world_xy: (2,). cov_xy_m2, cov_along_cross_m2: (2, 2).
    """

    status: FixStatus
    """Outcome of the position stage."""
    world_xy: FloatArray
    """Thresholded weighted mean of the reference positions, world frame [m]."""
    cov_xy_m2: FloatArray
    """Covariance from the original weights, world frame (ENU) [m^2]."""
    cov_along_cross_m2: FloatArray
    """The same in path axes (along the tangent, across it to the left) [m^2]."""
    tangent_yaw_rad: float
    """Path tangent the along/cross axes follow, CCW from east [rad]."""
    best: int
    """Window-local index of the largest weight (-1 when there is none)."""
    threshold: float
    """Weights below this were zeroed, max(w) - std(w) [-]."""
    kept: int
    """How many weights survived the threshold."""


def kernel_weights(codes: npt.ArrayLike, y: npt.ArrayLike) -> FloatArray:
    """Inner-product kernel of paper eq. 1, ``w = Y^T y``.

    Args:
        codes: Reference codes Y, one per row.
        y: The live code.

    Returns:
        The weights, float64.

    Shape:
        codes: (K, D). y: (D,). Output: (K,).
    """
    c = np.asarray(codes, dtype=np.float32)
    v = np.asarray(y, dtype=np.float32).reshape(-1)
    if c.ndim != 2 or c.shape[1] != v.shape[0]:
        raise ValueError(f"codes must be (K, {v.shape[0]}), got {c.shape}")
    return (c @ v).astype(np.float64)


def threshold_weights(w: npt.ArrayLike) -> FloatArray:
    """Zero the weights below max(w) - std(w) (paper III-C, our reading); keep the rest as is.

    std is the population standard deviation (ddof = 0) of all the weights given.
    Equal weights are all kept. Example: [1, 2, 3, 4] has max - std = 4 - 1.118 = 2.882,
    so it becomes [0, 0, 3, 4]. A kept weight that is negative (possible only when
    std > max) is also set to 0: a negative similarity is no evidence.

    Shape:
        w: (K,), K >= 1. Output: (K,).
    """
    v = np.asarray(w, dtype=np.float64).reshape(-1)
    if v.size == 0:
        raise ValueError("threshold_weights needs at least one weight")
    cut = float(v.max() - v.std())
    return np.where(v >= cut, np.clip(v, 0.0, None), 0.0)


def path_axes_R_world(tangent_yaw_rad: float) -> FloatArray:
    """Rotation taking world (east, north) vectors to path axes (along, cross-left), 2x2."""
    c, s = math.cos(tangent_yaw_rad), math.sin(tangent_yaw_rad)
    return np.array([[c, s], [-s, c]])


def covariance_ok(cov: FloatArray) -> bool:
    """True when a covariance is finite, symmetric and passes Cholesky (positive definite)."""
    if not np.all(np.isfinite(cov)):
        return False
    scale = max(float(np.abs(cov).max()), 1e-300)
    if not np.allclose(cov, cov.T, rtol=0.0, atol=1e-9 * scale):
        return False
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return False
    return True


def nan_xy() -> FloatArray:
    """A position that is not known: (2,) NaN [m]."""
    return np.full(2, np.nan)


def nan_cov() -> FloatArray:
    """A covariance that is not known: (2, 2) NaN [m^2]."""
    return np.full((2, 2), np.nan)


def localize_weights(
    w: npt.ArrayLike,
    ref_xyyaw: npt.ArrayLike,
    config: LocalizerConfig | None = None,
    ref_station_m: npt.ArrayLike | None = None,
    tangent_yaw_rad: float | None = None,
) -> KernelFix:
    """Position and covariance from kernel weights (paper III-C eq. 2-4, III-D); pure.

    Args:
        w: Kernel weights of the window's references.
        ref_xyyaw: Their poses in the world frame: x, y [m], yaw CCW from east [rad].
        config: Rejection settings.
        ref_station_m: Their along-track stations [m], for the edge rule; None uses the
            positions projected on the tangent.
        tangent_yaw_rad: Path tangent for the along/cross covariance, CCW from east
            [rad]; None uses the best reference's yaw (the tangent on a tangent grid).

    Returns:
        The position fix; its status is `OFF_MAP` for an empty window, `DEGENERATE_COV`
        for non-finite weights or a covariance that fails the checks, `LOW_PEAK`,
        `REJECTED_SIGMA` or `REJECTED_EDGE` as the module docstring says, else `OK`.

    Shape:
        w: (K,). ref_xyyaw: (K, 3). ref_station_m: (K,).
    """
    cfg = config or LocalizerConfig()
    wv = np.asarray(w, dtype=np.float64).reshape(-1)
    poses = np.asarray(ref_xyyaw, dtype=np.float64).reshape(-1, 3)
    if poses.shape[0] != wv.shape[0]:
        raise ValueError(f"{wv.shape[0]} weights for {poses.shape[0]} reference poses")
    nan_t = math.nan if tangent_yaw_rad is None else float(tangent_yaw_rad)
    if wv.size == 0:
        return KernelFix(FixStatus.OFF_MAP, nan_xy(), nan_cov(), nan_cov(), nan_t, -1, math.nan, 0)
    if not np.all(np.isfinite(wv)):
        return KernelFix(
            FixStatus.DEGENERATE_COV, nan_xy(), nan_cov(), nan_cov(), nan_t, -1, math.nan, 0
        )
    best = int(np.argmax(wv))
    tangent = float(poses[best, 2]) if tangent_yaw_rad is None else float(tangent_yaw_rad)
    xy_ref = poses[:, :2]
    if wv[best] <= cfg.min_peak_weight:
        return KernelFix(
            FixStatus.LOW_PEAK,
            xy_ref[best].copy(),
            nan_cov(),
            nan_cov(),
            tangent,
            best,
            math.nan,
            0,
        )
    cut = float(wv.max() - wv.std())
    w_th = threshold_weights(wv)
    w_bar = w_th / w_th.sum()  # > 0: the best weight is kept and > min_peak_weight >= 0
    xy = w_bar @ xy_ref
    p = np.clip(wv, 0.0, None)
    p /= p.sum()
    d = xy_ref - xy
    cov = (p[:, None] * d).T @ d
    cov = (cov + cov.T) / 2
    R = path_axes_R_world(tangent)
    cov_ac = R @ cov @ R.T
    kept = int(np.count_nonzero(w_th))
    status = FixStatus.OK
    if not covariance_ok(cov):
        status = FixStatus.DEGENERATE_COV
    elif max(cov[0, 0], cov[1, 1]) > cfg.reject_sigma_m**2:
        status = FixStatus.REJECTED_SIGMA
    elif cfg.reject_edge:
        if ref_station_m is None:
            along = d @ R[0]
        else:
            along = np.asarray(ref_station_m, dtype=np.float64).reshape(-1)
            if along.shape != wv.shape:
                raise ValueError(f"ref_station_m must be ({wv.size},), got {along.shape}")
        lo, hi = float(along.min()), float(along.max())
        tol = 1e-6 * max(1.0, hi - lo)
        if hi - lo > tol and (along[best] <= lo + tol or along[best] >= hi - tol):
            status = FixStatus.REJECTED_EDGE
    return KernelFix(status, xy, cov, cov_ac, tangent, best, cut, kept)


NULL_VIEWS = 400
"""Reference views whose best weight elsewhere makes the null (`null_peak_weight`)."""


def null_quantiles(
    codes: npt.ArrayLike,
    station_m: npt.ArrayLike,
    far_m: float,
    quantile: float,
    n: int = NULL_VIEWS,
    seed: int = 0,
    per_view: int | None = None,
) -> tuple[float, float]:
    """(q, median) of the map's null: its `quantile` and its median.

    The null is the best weight a view gets from references that do not show it (see
    `null_peak_weight`): from all of them, or with `per_view` from one window of that
    many consecutive references at a random place (seeded), what the kernel compares a
    live view with when the prediction is elsewhere. On an area map, whose references are
    many times a window, the best of all of them is near 1 wherever the ground repeats
    (and so is the best of as many drawn one by one, neighbours in a window being alike),
    and no fix could pass. NaNs when no reference is `far_m` from another.
    """
    y = np.asarray(codes, dtype=np.float32)
    st = np.asarray(station_m, dtype=np.float64)
    if st.ndim == 1:
        far_any = (st - st.min() >= far_m) | (st.max() - st >= far_m)
    else:  # positions: the farthest corner of their box bounds the distance
        lo, hi = st.min(axis=0), st.max(axis=0)
        far_any = np.hypot(*np.maximum(st - lo, hi - st).T) >= far_m
    candidates = np.flatnonzero(far_any)
    if not len(candidates):
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    idx = rng.choice(candidates, min(n, len(candidates)), replace=False)
    if per_view is not None and per_view < len(y):  # each view against one window
        starts = rng.integers(0, len(y) - per_view + 1, len(idx))
        null = np.array([
            _best_far_weights(y, st, idx[k : k + 1], y[s : s + per_view], st[s : s + per_view],
                              far_m)[0]
            for k, s in enumerate(starts)
        ])  # fmt: skip
        null = null[np.isfinite(null)]
        if not null.size:
            return math.nan, math.nan
    else:
        null = _best_far_weights(y, st, idx, y, st, far_m)
    return float(np.quantile(null, quantile)), float(np.median(null))


def _best_far_weights(
    y: npt.NDArray[np.float32],
    st: npt.NDArray[np.float64],
    idx: npt.NDArray[np.intp],
    others: npt.NDArray[np.float32],
    others_st: npt.NDArray[np.float64],
    far_m: float,
) -> npt.NDArray[np.float64]:
    """Per code y[idx], its largest inner product with `others` `far_m` or more away.

    Distances are along the path (`st` (N,) stations) or in the world (`st` (N, 2)
    positions); -inf where no other is that far.
    """
    peaks = [np.zeros(0)]
    for chunk in np.array_split(idx, max(1, len(idx) // 100)):
        w = y[chunk] @ others.T
        d = st[chunk][:, None] - others_st[None, :]
        far = (np.abs(d) if d.ndim == 2 else np.sqrt(np.sum(d * d, axis=-1))) >= far_m
        peaks.append(np.where(far, w, -np.inf).max(axis=1))
    return np.concatenate(peaks).astype(np.float64)


def turned_null_peaks(
    codes: npt.ArrayLike,
    station_m: npt.ArrayLike,
    turned_codes: npt.ArrayLike,
    turned_station_m: npt.ArrayLike,
    far_m: float,
    n: int = NULL_VIEWS,
    seed: int = 0,
) -> npt.NDArray[np.float64]:
    """The best weight each of up to `n` references gets from views of other ground, turned.

    `turned_codes` are codes of views of the map's ground at random headings: the null of
    `null_quantiles` looks along the path only, so it misses codes that match wherever a
    view shows a line (a road, a field border) at the reference's angle. Per sampled
    reference, the largest inner product with the turned views at least `far_m` away along
    the path; empty when none is.

    Args:
        codes: Unit-norm reference codes (K, D).
        station_m: Their stations along the path (K,) [m].
        turned_codes: Unit-norm codes of the turned views (M, D).
        turned_station_m: The stations the turned views were taken at (M,) [m].
        far_m: How far along the path a view must be to show other ground [m].
        n: Most references sampled.
        seed: Seed of the sample.
    """
    y = np.asarray(codes, dtype=np.float32)
    st = np.asarray(station_m, dtype=np.float64)
    t = np.asarray(turned_codes, dtype=np.float32)
    tst = np.asarray(turned_station_m, dtype=np.float64)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(y), min(n, len(y)), replace=False)
    best = _best_far_weights(y, st, idx, t, tst, far_m)
    return best[np.isfinite(best)]


def null_peak_weight(
    codes: npt.ArrayLike,
    station_m: npt.ArrayLike,
    far_m: float,
    quantile: float,
    n: int = NULL_VIEWS,
    seed: int = 0,
    margin: float = 0.0,
    per_view: int | None = None,
) -> float:
    """The `quantile` of the best weight a view gets from references that do not show it.

    For up to `n` references (seeded), the largest inner product of its code with the
    codes of the references at least `far_m` away along the path: what the kernel's
    peak is when the live view shows somewhere else. NaN when no reference has one that
    far (a path shorter than `far_m`).

    Args:
        codes: Unit-norm reference codes (K, D).
        station_m: Their stations along the path (K,) [m], or their world positions
            (K, 2) [m] (`geonav.refmap.store.ReferenceMap.null_positions`).
        far_m: How far along the path a reference must be to show other ground [m].
        quantile: In (0, 1].
        n: Most views sampled.
        seed: Seed of the sample.
        margin: Return q + margin (q - median) instead, q the quantile, median the
            null's median.
        per_view: Compare each view with one window of this many consecutive references
            at a random place, not with all of them (`null_quantiles`).
    """
    q, median = null_quantiles(codes, station_m, far_m, quantile, n, seed, per_view)
    return q + margin * (q - median)


def null_by_search_size(
    codes: npt.ArrayLike,
    world_xy: npt.ArrayLike,
    far_m: float,
    quantile: float,
    sizes: Sequence[int],
    n: int = NULL_VIEWS,
    seed: int = 0,
    margin: float = 0.0,
) -> dict[int, float]:
    """The null of searches of each size: q + margin (q - median) per number of references.

    A search of S consecutive references (a window, or a coarse search along an area map's
    tracks) compares the live view with S references: the more it compares, the higher the
    best of them at the wrong place. Per size, for up to `n` views (seeded), the largest
    inner product with one run of S consecutive references at a random place, those at
    least `far_m` away in the world (`null_quantiles` with ``per_view=S``, all sizes from
    one product of the views' codes with the map's).

    Args:
        codes: Unit-norm reference codes (K, D), in the grid's order.
        world_xy: Their world positions (K, 2) [m].
        far_m: How far a reference must be to show other ground [m].
        quantile: In (0, 1].
        sizes: Search sizes [references]; each is clipped to K.
        n: Most views sampled.
        seed: Seed of the sample and of the searches' places.
        margin: As `null_peak_weight`'s.
    """
    y = np.asarray(codes, dtype=np.float32)
    xy = np.asarray(world_xy, dtype=np.float64)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(y), min(n, len(y)), replace=False)
    sizes = sorted({max(1, min(int(s), len(y))) for s in sizes})
    starts = {s: rng.integers(0, len(y) - s + 1, len(idx)) for s in sizes}
    best = {s: np.full(len(idx), -np.inf) for s in sizes}
    for chunk in np.array_split(np.arange(len(idx)), max(1, len(idx) // 20)):
        w = y[idx[chunk]] @ y.T  # (views, K)
        d = xy[idx[chunk]][:, None, :] - xy[None, :, :]
        w[np.einsum("vkc,vkc->vk", d, d) < far_m**2] = -np.inf
        for s in sizes:
            for row, v in enumerate(chunk):
                a = starts[s][v]
                best[s][v] = w[row, a : a + s].max()
    out = {}
    for s in sizes:
        v = best[s][np.isfinite(best[s])]
        if not v.size:
            out[s] = math.nan
            continue
        q, med = float(np.quantile(v, quantile)), float(np.median(v))
        out[s] = q + margin * (q - med)
    return out
