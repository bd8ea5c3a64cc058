"""The mutual-information baseline (Patel et al. 2020, as paper II describes it): NID.

The normalised information distance of two images A, B from their joint
intensity histogram (`bins` bins per image, pixels outside a mask ignored),

    NID(A, B) = (H(A, B) - I(A; B)) / H(A, B) = 2 - (H(A) + H(B)) / H(A, B),

is 0 for images that determine each other and 1 for independent ones. The
localizer compares the live image with every reference view in the +-4 m window
(rendered, or read from the map's view cache), takes the lowest NID as the best
match, and then aligns the live image to that reference by a rigid warp (a shift
du, dv in pixels and a rotation a, CCW on the screen, about the image centre)
that minimises NID: a coarse grid over (du, dv, a), then a compass (pattern)
search that halves its steps down to `refine_tol_px` (the original used
numerical Jacobians of NID; a derivative-free search needs no step-size tuning).
During the alignment the live image is warped in float and its intensities are
binned linearly between neighbouring bins (partial-volume binning), so NID
varies smoothly with sub-pixel shifts.

Warp to pose: the warp maps live pixel q to reference pixel M q, so the live image
centre (the point under the body) lands at reference pixel c + (du, dv); with the
ground sample distance g of the map altitude that is (forward, left) =
(-dv g, -du g) in the reference's body frame, rotated into the world by the
reference yaw beta. The yaw is beta + a (the sign argument of `geonav.localize.localizer`).

Covariance: NID is not a likelihood, so the fix carries a fixed, configured
covariance (`NidConfig.sigma_xy_m`, `sigma_yaw_deg`), isotropic in the world frame.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.refmap.store import ReferenceMap

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class NidConfig:
    """Settings of the NID localizer."""

    window_half_m: float = 4.0
    """Half length of the reference window along the path [m]."""
    bins: int = 32
    """Histogram bins per image [-]."""
    ref_stride: int = 1
    """Compare every n-th reference of the window (1 = all) [-]."""
    refine: bool = True
    """Align the live image to the best reference (else: the reference pose itself)."""
    coarse_shift_px: tuple[float, ...] = (-1.0, 0.0, 1.0)
    """Coarse grid of the shifts du and dv [px]."""
    coarse_angle_deg: tuple[float, ...] = (-4.0, -2.0, 0.0, 2.0, 4.0)
    """Coarse grid of the rotation, CCW on the screen [deg]."""
    refine_step_px: float = 0.5
    """First step of the pattern search in du and dv [px] (the angle step is in degrees)."""
    refine_tol_px: float = 0.02
    """The search stops when its step falls below this [px]."""
    max_evals: int = 200
    """Most NID evaluations of one alignment [-]."""
    sigma_xy_m: float = 1.0
    """Fixed standard deviation of the position fix, each world axis [m]."""
    sigma_yaw_deg: float = 1.0
    """Fixed standard deviation of the heading [deg]."""
    top_k: int = 10
    """Best matches kept in the frame record."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_half_m) and self.window_half_m > 0):
            raise ValueError(f"window_half_m must be positive, got {self.window_half_m=}")
        if not 2 <= self.bins <= 256:
            raise ValueError(f"bins must be in [2, 256], got {self.bins=}")
        if self.ref_stride < 1:
            raise ValueError(f"ref_stride must be >= 1, got {self.ref_stride=}")
        if not (self.refine_step_px > self.refine_tol_px > 0):
            raise ValueError(
                f"need refine_step_px > refine_tol_px > 0, got {self.refine_step_px=}, "
                f"{self.refine_tol_px=}"
            )
        if not (self.sigma_xy_m > 0 and self.sigma_yaw_deg > 0):
            raise ValueError(
                f"sigmas must be positive, got {self.sigma_xy_m=}, {self.sigma_yaw_deg=}"
            )
        for name in ("coarse_shift_px", "coarse_angle_deg"):
            vals = tuple(float(v) for v in getattr(self, name))
            if not vals or not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{name} must be a non-empty tuple of finite numbers")
            object.__setattr__(self, name, vals)


def _bins_of(img: npt.ArrayLike, bins: int) -> npt.NDArray[np.intp]:
    a = np.asarray(img)
    if a.dtype != np.uint8:
        raise ValueError(f"images must be uint8, got {a.dtype}")
    return (a.astype(np.intp) * bins) >> 8


def nid_from_joint(joint: npt.ArrayLike) -> FloatArray:
    """NID from joint histograms (counts or weights), 2 - (H(A) + H(B)) / H(A, B).

    A pair whose joint entropy is 0 (both images constant, or nothing counted) gets 1.

    Shape:
        joint: (..., bins_a, bins_b). Output: (...).
    """
    j = np.asarray(joint, dtype=np.float64)
    total = j.sum(axis=(-2, -1), keepdims=True)
    p = np.divide(j, total, out=np.zeros_like(j), where=total > 0)

    def ent(q: FloatArray, axes: tuple[int, ...]) -> FloatArray:
        logq = np.log(q, out=np.zeros_like(q), where=q > 0)
        return np.asarray(-(q * logq).sum(axis=axes))

    h_ab = ent(p, (-2, -1))
    h_a = ent(p.sum(axis=-1), (-1,))
    h_b = ent(p.sum(axis=-2), (-1,))
    safe = np.where(h_ab > 1e-12, h_ab, 1.0)
    return np.where(h_ab > 1e-12, 2.0 - (h_a + h_b) / safe, 1.0)


def nid(
    a_u8: npt.ArrayLike, b_u8: npt.ArrayLike, bins: int = 32, mask: npt.ArrayLike | None = None
) -> float:
    """Normalised information distance of two greyscale images, in [0, 1].

    Args:
        a_u8: First image, uint8.
        b_u8: Second image, uint8, the same shape.
        bins: Histogram bins per image (intensity // (256 / bins)).
        mask: Pixels to count (True); None counts all.

    Shape:
        a_u8, b_u8, mask: (H, W).
    """
    return float(nid_many(a_u8, np.asarray(b_u8)[None], bins, mask)[0])


def nid_many(
    live_u8: npt.ArrayLike,
    refs_u8: npt.ArrayLike,
    bins: int = 32,
    mask: npt.ArrayLike | None = None,
    chunk: int = 32,
) -> FloatArray:
    """NID of one image against each of many (one bincount per chunk of references).

    Args:
        live_u8: The live image, uint8.
        refs_u8: Reference views, uint8.
        bins: Histogram bins per image.
        mask: Live pixels to count (True); None counts all.
        chunk: References histogrammed together.

    Shape:
        live_u8, mask: (H, W). refs_u8: (K, H, W). Output: (K,).
    """
    live = np.asarray(live_u8)
    refs = np.asarray(refs_u8)
    if refs.ndim != 3 or refs.shape[1:] != live.shape:
        raise ValueError(f"refs must be (K, {live.shape[0]}, {live.shape[1]}), got {refs.shape}")
    lb = _bins_of(live, bins).reshape(-1)
    keep: npt.NDArray[np.intp] | None = None
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != live.shape:
            raise ValueError(f"mask must be {live.shape}, got {m.shape}")
        keep = np.flatnonzero(m.reshape(-1))
        lb = lb[keep]
    nb2 = bins * bins
    out = np.empty(len(refs), np.float64)
    for s in range(0, len(refs), chunk):
        rb = _bins_of(refs[s : s + chunk], bins).reshape(len(refs[s : s + chunk]), -1)
        if keep is not None:
            rb = rb[:, keep]
        k = len(rb)
        idx = (lb[None, :] * bins + rb) + (np.arange(k) * nb2)[:, None]
        joint = np.bincount(idx.reshape(-1), minlength=k * nb2).reshape(k, bins, bins)
        out[s : s + k] = nid_from_joint(joint)
    return out


def warp_live(
    live_u8: npt.ArrayLike, du_px: float, dv_px: float, angle_deg: float
) -> tuple[npt.NDArray[np.float32], BoolArray]:
    """The live image rotated CCW (on the screen) about its centre, then shifted.

    Live pixel q lands at ``R(angle) (q - c) + c + (du, dv)``; c is the image centre.

    Returns:
        The warped image in float32 (bilinear) and the mask of pixels it covers.

    Shape:
        live_u8: (H, W) uint8. Outputs: (H, W).
    """
    img = np.asarray(live_u8)
    h, w = img.shape
    M = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), float(angle_deg), 1.0)
    M[:, 2] += np.array([du_px, dv_px])
    warped = cv2.warpAffine(img.astype(np.float32), M, (w, h), flags=cv2.INTER_LINEAR)
    # Pixels that mix in any of the (zero) border are left out.
    cover = cv2.warpAffine(np.ones((h, w), np.float32), M, (w, h), flags=cv2.INTER_LINEAR)
    return np.asarray(warped, np.float32), np.asarray(cover >= 1.0 - 1e-4)


def soft_nid(
    live_f32: npt.ArrayLike, ref_u8: npt.ArrayLike, valid: npt.ArrayLike, bins: int = 32
) -> float:
    """NID with the live intensities binned linearly between neighbouring bins.

    A live value v in [0, 255] sits at bin position v * bins / 256 - 1/2; it counts
    (1 - f) in the bin below and f in the bin above (clamped at the ends), so that NID
    varies smoothly as the live image moves by sub-pixel amounts. The reference is
    binned as in `nid`.

    Shape:
        live_f32, ref_u8, valid: (H, W).
    """
    m = np.asarray(valid, dtype=bool).reshape(-1)
    v = np.asarray(live_f32, dtype=np.float32).reshape(-1)[m]
    rb = _bins_of(np.asarray(ref_u8).reshape(-1)[m], bins)
    pos = np.clip(v * (bins / 256.0) - 0.5, 0.0, bins - 1.0)
    lo = np.minimum(pos.astype(np.intp), bins - 2)
    f = (pos - lo).astype(np.float64)
    idx = lo * bins + rb
    nb2 = bins * bins
    joint = np.bincount(idx, weights=1.0 - f, minlength=nb2) + np.bincount(
        idx + bins, weights=f, minlength=nb2
    )
    return float(nid_from_joint(joint.reshape(bins, bins)))


@dataclass(frozen=True, slots=True)
class Alignment:
    """Rigid warp of the live image onto a reference (see `warp_live`)."""

    du_px: float
    """Shift right [px]."""
    dv_px: float
    """Shift down [px]."""
    angle_deg: float
    """Rotation, CCW on the screen [deg]."""
    nid: float
    """NID at the alignment [-]."""
    evals: int
    """NID evaluations spent."""


def refine_alignment(
    live_u8: npt.ArrayLike, ref_u8: npt.ArrayLike, config: NidConfig | None = None
) -> Alignment:
    """Find the warp of the live image that minimises NID against a reference.

    A coarse grid over (du, dv, angle), then a compass search from its best point: try a
    step either way along each parameter, move to the first improvement, halve all steps
    when none improves, stop below `refine_tol_px` or after `max_evals` evaluations.

    Shape:
        live_u8, ref_u8: (H, W) uint8.
    """
    cfg = config or NidConfig()
    ref = np.asarray(ref_u8)
    cache: dict[tuple[float, float, float], float] = {}

    def f(p: tuple[float, float, float]) -> float:
        key = (round(p[0], 6), round(p[1], 6), round(p[2], 6))
        if key not in cache:
            warped, valid = warp_live(live_u8, *key)
            cache[key] = soft_nid(warped, ref, valid, cfg.bins) if valid.any() else 1.0
        return cache[key]

    best = (0.0, 0.0, 0.0)
    best_f = f(best)
    for a in cfg.coarse_angle_deg:
        for dv in cfg.coarse_shift_px:
            for du in cfg.coarse_shift_px:
                val = f((du, dv, a))
                if val < best_f:
                    best, best_f = (du, dv, a), val
    # The angle's step in degrees equals the shift's in pixels: 1 deg moves the corners
    # of a 320 x 160 view by about 3 px, so the angle is searched a little more finely.
    steps = np.full(3, cfg.refine_step_px)
    while steps[0] >= cfg.refine_tol_px and len(cache) < cfg.max_evals:
        moved = False
        for axis in range(3):
            for sign in (1.0, -1.0):
                cand = list(best)
                cand[axis] += sign * steps[axis]
                c = (cand[0], cand[1], cand[2])
                val = f(c)
                if val < best_f:
                    best, best_f, moved = c, val, True
                    break
            if len(cache) >= cfg.max_evals:
                break
        if not moved:
            steps = steps / 2
    return Alignment(best[0], best[1], best[2], best_f, len(cache))


class NidLocalizer:
    """The NID baseline over a reference map, behind the localizer's interface.

    Reference views come from the map (its view cache, or rendered on demand); the views
    of the previous window are kept so that consecutive frames render only what is new.

    Args:
        refmap: An opened map (codes are not needed).
        config: NID settings.
    """

    def __init__(self, refmap: ReferenceMap, config: NidConfig | None = None) -> None:
        self.refmap = refmap
        self.config = config or NidConfig()
        cam = refmap.camera
        self._hw = (cam.height_px, cam.width_px)
        self.gsd_m = cam.gsd_m(refmap.altitude_m)
        self._cache_idx = np.zeros(0, np.intp)
        self._cache_views = np.zeros((0, *self._hw), np.uint8)

    def _views(self, idx: npt.NDArray[np.intp]) -> U8:
        have = np.isin(idx, self._cache_idx)
        out = np.empty((len(idx), *self._hw), np.uint8)
        if have.any():
            pos = np.searchsorted(self._cache_idx, idx[have])
            out[have] = self._cache_views[pos]
        if (~have).any():
            out[~have] = self.refmap.views(idx[~have])
        self._cache_idx, self._cache_views = idx.copy(), out
        return out

    def localize(self, live_u8: npt.ArrayLike, station_m: float, t_ns: int = 0) -> LocalizerFix:
        """Localize a live image in the window around a predicted station.

        Args:
            live_u8: The live image, uint8 (H, W) at the map camera's size.
            station_m: Predicted along-track station [m].
            t_ns: Frame time [ns].
        """
        t0 = time.perf_counter_ns()
        window = self.refmap.window(station_m, self.config.window_half_m)
        return self.localize_window(live_u8, window, t_ns, float(station_m), t0)

    def localize_window(
        self,
        live_u8: npt.ArrayLike,
        window: slice,
        t_ns: int = 0,
        station_m: float = math.nan,
        t0_ns: int | None = None,
    ) -> LocalizerFix:
        """Localize a live image against an explicit window of the map (a slice).

        Args:
            live_u8: The live image, uint8 (H, W).
            window: Reference indices to compare.
            t_ns: Frame time [ns].
            station_m: The station the window stands for, recorded as given [m].
            t0_ns: Start of the frame's clock (`time.perf_counter_ns`); default now.
        """
        cfg = self.config
        t0 = time.perf_counter_ns() if t0_ns is None else t0_ns
        live = np.asarray(live_u8)
        if live.dtype != np.uint8 or live.shape != self._hw:
            raise ValueError(f"live image must be uint8 {self._hw}, got {live.dtype} {live.shape}")
        start, stop, _ = window.indices(len(self.refmap))
        stop = max(start, stop)
        tm = dict.fromkeys(("views", "search", "refine", "rest"), 0.0)
        nan2, nan22 = np.full(2, np.nan), np.full((2, 2), np.nan)
        if stop == start:
            tm["total"] = (time.perf_counter_ns() - t0) / 1e6
            return LocalizerFix(
                status=FixStatus.OFF_MAP,
                world_xy=nan2,
                yaw_rad=math.nan,
                cov_xy_m2=nan22,
                std_yaw_rad=math.nan,
                cov_along_cross_m2=nan22,
                window=(start, stop),
                station_m=station_m,
                t_ns=int(t_ns),
                timings_ms=tm,
                method="nid",
            )
        idx = np.arange(start, stop, cfg.ref_stride, dtype=np.intp)
        ta = time.perf_counter_ns()
        views = self._views(idx)
        tb = time.perf_counter_ns()
        d = nid_many(live, views, cfg.bins)
        tc = time.perf_counter_ns()
        tm["views"], tm["search"] = (tb - ta) / 1e6, (tc - tb) / 1e6
        order = np.argsort(np.where(np.isfinite(d), d, np.inf), kind="stable")[: cfg.top_k]
        b = int(order[0])
        pose = self.refmap.grid.world_xyyaw[idx[b]]
        status = FixStatus.OK if np.isfinite(d[b]) else FixStatus.DEGENERATE_COV
        ta = time.perf_counter_ns()
        if cfg.refine and status is FixStatus.OK:
            al = refine_alignment(live, views[b], cfg)
        else:
            al = Alignment(0.0, 0.0, 0.0, float(d[b]), 0)
        tm["refine"] = (time.perf_counter_ns() - ta) / 1e6
        ta = time.perf_counter_ns()
        fwd, left = -al.dv_px * self.gsd_m, -al.du_px * self.gsd_m
        beta = float(pose[2])
        c, s = math.cos(beta), math.sin(beta)
        xy = np.array([pose[0] + c * fwd - s * left, pose[1] + s * fwd + c * left])
        yaw = beta + math.radians(al.angle_deg)
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        cov = np.eye(2) * cfg.sigma_xy_m**2
        tm["rest"] = (time.perf_counter_ns() - ta) / 1e6
        tm["total"] = (time.perf_counter_ns() - t0) / 1e6
        return LocalizerFix(
            status=status,
            world_xy=xy,
            yaw_rad=yaw,
            cov_xy_m2=cov,
            std_yaw_rad=math.radians(cfg.sigma_yaw_deg),
            cov_along_cross_m2=cov.copy(),
            tangent_yaw_rad=beta,
            best_index=int(idx[b]),
            top_index=idx[order],
            top_weight=1.0 - d[order],
            window=(start, stop),
            station_m=station_m,
            t_ns=int(t_ns),
            timings_ms=tm,
            method="nid",
        )
