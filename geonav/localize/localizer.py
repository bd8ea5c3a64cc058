"""The kernel localizer of paper III-C and its outlier rejection (III-D).

One live image against the reference codes of a window of the map:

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
6. Heading: the live image is rotated by each of `heading_angles_deg` (CCW on the
   screen, about the image centre, `cv2.warpAffine`), encoded, and compared with the
   best reference's code: ``w_theta = Y_theta^T y_best``; the same threshold and
   normalisation as step 2-3 give ``theta_hat = sum x_theta w_bar_theta`` and
   ``yaw = beta + theta_hat``, beta the best reference's yaw.

   Sign: the camera's image up is body forward, u right. If the body is turned CCW by
   d from the reference's yaw, a ground feature straight ahead of the body lies d CCW
   of "up" in the reference view, so the live image is the reference view turned
   clockwise on the screen by d; rotating the live image CCW by a = d (positive
   `cv2.getRotationMatrix2D` angle) realigns it. Hence yaw = beta + theta_hat with
   theta_hat in the CCW-positive angles of cv2.

   With the paper's estimator the result is close to the midpoint of the kept angles, so
   it moves in half steps; ``heading_estimator="parabola"`` instead takes the vertex of
   the parabola through the best angle and its two neighbours (`bench/localizer.py`
   measures both).

   Heading sigma: the square root of the second moment of the rotation angles about
   theta_hat under the thresholded, normalised heading weights (those that made
   theta_hat), floored at step / sqrt(12) (the resolution of the angle list, step = the
   smallest spacing of the list).

Speed: the rotated live images do not depend on the best reference, so with
`single_batch` they are encoded in one batch with the live image itself (the 0 deg
rotation *is* the live image, so it is not encoded twice: 11 images for the paper's
-5..5 deg).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from geonav.codes.encoder import Encoder
from geonav.geo.path import PathPolyline
from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.refmap.store import ReferenceMap

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

HEADING_ESTIMATORS = ("paper", "parabola")
ALTITUDE_SCALE_RANGE = (0.5, 2.0)
"""Magnification of a live image to the map's altitude is clipped to this range [-]."""
_BORDERS = {"reflect": cv2.BORDER_REFLECT_101, "constant": cv2.BORDER_CONSTANT}


@dataclass(frozen=True, slots=True)
class LocalizerConfig:
    """Settings of the kernel localizer."""

    window_half_m: float = 4.0
    """Half length of the reference window along the path, each side of the prediction [m]."""
    reject_sigma_m: float = 5.0
    """Reject when sigma_x or sigma_y of the weight covariance exceeds this (paper III-D) [m]."""
    reject_edge: bool = True
    """Reject when the best reference is on the first or last station of the window."""
    min_peak_weight: float = 0.0
    """`LOW_PEAK` when the largest kernel weight is at or below this [-] (cosine)."""
    heading: bool = True
    """Estimate the heading by rotating the live image (paper III-C)."""
    heading_angles_deg: tuple[float, ...] = tuple(float(a) for a in range(-5, 6))
    """Rotations of the live image, CCW on the screen [deg]."""
    heading_estimator: str = "paper"
    """``paper``: thresholded weighted mean of the angles (eq. 6); ``parabola``: vertex of
    the parabola through the best angle and its two neighbours (sub-step interpolation)."""
    heading_border: str = "reflect"
    """How the rotated image's uncovered corners are filled: ``reflect`` or ``constant`` (0)."""
    single_batch: bool = True
    """Encode the live image and its rotations in one batch (else: live, kernel, rotations)."""
    top_k: int = 10
    """Largest weights kept in the frame record."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_half_m) and self.window_half_m > 0):
            raise ValueError(f"window_half_m must be positive, got {self.window_half_m=}")
        if not self.reject_sigma_m > 0:
            raise ValueError(f"reject_sigma_m must be positive, got {self.reject_sigma_m=}")
        angles = tuple(float(a) for a in self.heading_angles_deg)
        if self.heading and (
            len(angles) < 2
            or len(set(angles)) != len(angles)
            or not all(math.isfinite(a) and abs(a) < 90 for a in angles)
        ):
            raise ValueError(
                f"heading_angles_deg must be 2+ distinct finite angles in (-90, 90), got {angles}"
            )
        object.__setattr__(self, "heading_angles_deg", angles)
        if self.heading_border not in _BORDERS:
            raise ValueError(
                f"heading_border must be one of {sorted(_BORDERS)}, got {self.heading_border!r}"
            )
        if not (math.isfinite(self.min_peak_weight) and self.min_peak_weight >= 0):
            raise ValueError(f"min_peak_weight must be >= 0, got {self.min_peak_weight=}")
        if self.heading_estimator not in HEADING_ESTIMATORS:
            raise ValueError(
                f"heading_estimator must be one of {HEADING_ESTIMATORS}, "
                f"got {self.heading_estimator!r}"
            )
        if self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k=}")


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


@dataclass(frozen=True, slots=True)
class HeadingFix:
    """The heading search of paper III-C.

    Shape:
        angles_rad, weights: (A,).
    """

    theta_rad: float
    """Rotation of the live image onto the best reference, CCW [rad]."""
    yaw_rad: float
    """beta + theta, wrapped to (-pi, pi], CCW from east [rad]; NaN when no weight is > 0."""
    std_yaw_rad: float
    """Standard deviation of the heading (see the module docstring) [rad]."""
    angles_rad: FloatArray
    """The rotations tried [rad]."""
    weights: FloatArray
    """Kernel weight of each rotation against the best reference [-]."""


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


def _nan2() -> FloatArray:
    return np.full(2, np.nan)


def _nan22() -> FloatArray:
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
        return KernelFix(FixStatus.OFF_MAP, _nan2(), _nan22(), _nan22(), nan_t, -1, math.nan, 0)
    if not np.all(np.isfinite(wv)):
        return KernelFix(
            FixStatus.DEGENERATE_COV, _nan2(), _nan22(), _nan22(), nan_t, -1, math.nan, 0
        )
    best = int(np.argmax(wv))
    tangent = float(poses[best, 2]) if tangent_yaw_rad is None else float(tangent_yaw_rad)
    xy_ref = poses[:, :2]
    if wv[best] <= cfg.min_peak_weight:
        return KernelFix(
            FixStatus.LOW_PEAK, xy_ref[best].copy(), _nan22(), _nan22(), tangent, best, math.nan, 0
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


def rotate_images(
    live_u8: npt.ArrayLike,
    angles_deg: npt.ArrayLike,
    border: str = "reflect",
    scale: float = 1.0,
) -> U8:
    """The live image rotated about its centre by each angle, CCW on the screen.

    Args:
        live_u8: Greyscale image.
        angles_deg: Rotations, positive counter-clockwise as seen on the screen
            (`cv2.getRotationMatrix2D`) [deg].
        border: ``reflect`` (mirror the image into the uncovered corners) or ``constant`` (0).
        scale: Also magnify about the centre by this factor (> 0) [-]: a view taken at
            altitude h looks as one from h0 after magnifying it by h / h0.

    Shape:
        live_u8: (H, W) uint8. angles_deg: (A,). Output: (A, H, W) uint8.
    """
    img = np.asarray(live_u8)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"live image must be uint8 (H, W), got {img.dtype} {img.shape}")
    h, w = img.shape
    centre = ((w - 1) / 2.0, (h - 1) / 2.0)
    angles = np.asarray(angles_deg, dtype=np.float64).reshape(-1)
    scale = float(scale)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be positive, got {scale}")
    src, pad = img, 0
    if border == "reflect" and (np.any(angles != 0.0) or scale != 1.0):
        # Mirror once, wide enough for the turned (and shrunk) corners (r |a| / scale +
        # r (1 / scale - 1) + 2 px), then warp the padded image: the same pixels as
        # BORDER_REFLECT_101 on every warp (to within one grey level of fixed-point
        # rounding) at about half the cost, since the warp's own border handling is never
        # reached.
        r = math.hypot(w, h) / 2.0
        a_max = math.radians(float(np.abs(angles).max())) if len(angles) else 0.0
        need = r * a_max / scale + r * max(0.0, 1.0 / scale - 1.0)
        pad = min(math.ceil(need) + 2, min(h, w) - 1)
        src = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_REFLECT_101)
    mode = cv2.BORDER_REFLECT_101 if border == "reflect" else _BORDERS[border]
    out = np.empty((len(angles), h, w), np.uint8)
    for k, a in enumerate(angles):
        if a == 0.0 and scale == 1.0:
            out[k] = img
            continue
        M = np.asarray(cv2.getRotationMatrix2D(centre, float(a), scale), dtype=np.float64)
        M[:, 2] -= M[:, :2] @ np.array([pad, pad], dtype=np.float64)
        out[k] = cv2.warpAffine(src, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=mode)
    return out


def _angle_step(angles_rad: FloatArray) -> float:
    s = np.diff(np.sort(angles_rad))
    return float(s.min()) if s.size else 0.0


def _parabola_peak(angles: FloatArray, w: FloatArray) -> float:
    """Vertex of the parabola through the largest weight and its neighbours in angle order.

    At an end of the list the parabola goes through the three end angles and its vertex
    is kept between the best angle and its one neighbour (no extrapolation); where the
    three points are not concave, the best angle.
    """
    order = np.argsort(angles)
    a, v = angles[order], w[order]
    n = len(a)
    k = int(np.argmax(v))
    if n < 3:
        return float(a[k])
    j = min(max(k, 1), n - 2)
    (x0, x1, x2), (y0, y1, y2) = a[j - 1 : j + 2], v[j - 1 : j + 2]
    denom = (x0 - x1) * (x0 - x2) * (x1 - x2)
    c2 = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / denom
    c1 = (x2**2 * (y0 - y1) + x1**2 * (y2 - y0) + x0**2 * (y1 - y2)) / denom
    if not c2 < 0:
        return float(a[k])
    return float(np.clip(-c1 / (2 * c2), a[max(k - 1, 0)], a[min(k + 1, n - 1)]))


def heading_from_codes(
    rotated_codes: npt.ArrayLike,
    angles_rad: npt.ArrayLike,
    best_code: npt.ArrayLike,
    beta_rad: float,
    estimator: str = "paper",
) -> HeadingFix:
    """Heading from the codes of the rotated live images (paper III-C, eq. 5-6).

    Args:
        rotated_codes: Codes of the live image rotated by each angle.
        angles_rad: The rotations, CCW on the screen [rad].
        best_code: Code of the best reference.
        beta_rad: Yaw of the best reference, CCW from east [rad].
        estimator: ``paper`` (thresholded weighted mean) or ``parabola`` (see
            `LocalizerConfig.heading_estimator`).

    Shape:
        rotated_codes: (A, D). angles_rad: (A,). best_code: (D,).
    """
    ang = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    w = kernel_weights(rotated_codes, best_code)
    if w.shape != ang.shape:
        raise ValueError(f"{w.size} rotated codes for {ang.size} angles")
    if not np.all(np.isfinite(w)) or w.max() <= 0 or not math.isfinite(beta_rad):
        return HeadingFix(math.nan, math.nan, math.nan, ang, w)
    w_th = threshold_weights(w)
    w_bar = w_th / w_th.sum()
    theta = float(ang @ w_bar)
    if estimator == "parabola":
        theta = _parabola_peak(ang, w)
    elif estimator != "paper":
        raise ValueError(f"estimator must be one of {HEADING_ESTIMATORS}, got {estimator!r}")
    spread = float(w_bar @ (ang - theta) ** 2)
    floor = _angle_step(ang) / math.sqrt(12.0)
    std = math.sqrt(max(spread, floor**2))
    yaw = math.atan2(math.sin(beta_rad + theta), math.cos(beta_rad + theta))
    return HeadingFix(theta, yaw, std, ang, w)


def estimate_heading(
    encoder: Encoder,
    live_u8: npt.ArrayLike,
    best_code: npt.ArrayLike,
    beta_rad: float,
    config: LocalizerConfig | None = None,
) -> HeadingFix:
    """Rotate the live image, encode the rotations as one batch, and find the heading.

    Args:
        encoder: The map's encoder.
        live_u8: The live image, uint8 (H, W).
        best_code: Code of the best reference (D,).
        beta_rad: Yaw of the best reference, CCW from east [rad].
        config: The angle list and border mode.
    """
    cfg = config or LocalizerConfig()
    angles_deg = np.asarray(cfg.heading_angles_deg, dtype=np.float64)
    codes = encoder.encode(rotate_images(live_u8, angles_deg, cfg.heading_border))
    return heading_from_codes(
        codes, np.radians(angles_deg), best_code, beta_rad, cfg.heading_estimator
    )


def _ms(t0: int, t1: int) -> float:
    return (t1 - t0) / 1e6


class Localizer:
    """The kernel localizer over a reference map.

    Args:
        refmap: An opened map with codes (`geonav map train`).
        encoder: The encoder of those codes; default the map's own.
        config: Localizer settings.
        threads: onnxruntime threads when the map's encoder is opened here.
    """

    def __init__(
        self,
        refmap: ReferenceMap,
        encoder: Encoder | None = None,
        config: LocalizerConfig | None = None,
        threads: int = 1,
    ) -> None:
        self.refmap = refmap
        self.encoder = encoder if encoder is not None else refmap.encoder(threads=threads)
        self.config = config or LocalizerConfig()
        cam = refmap.camera
        self._hw = (cam.height_px, cam.width_px)
        path_xy = refmap.manifest.get("path", {}).get("world_xy")
        self.path: PathPolyline | None = (
            PathPolyline.from_world_xy(path_xy) if path_xy is not None else None
        )
        angles = np.asarray(self.config.heading_angles_deg, dtype=np.float64)
        self._angles_deg = angles
        self._angles_rad = np.radians(angles)
        self._nonzero = angles != 0.0
        self.last_weights: FloatArray = np.zeros(0)
        """Kernel weights over the window of the last call (for displays)."""

    def localize(
        self,
        live_u8: npt.ArrayLike,
        station_m: float,
        t_ns: int = 0,
        search_half_m: float | None = None,
        yaw_offset_rad: float = 0.0,
        altitude_m: float | None = None,
    ) -> LocalizerFix:
        """Localize a live image in the window around a predicted station.

        With `search_half_m` wider than the window, the search has two stages on the one
        encoding of the live image: the best reference within +-search_half_m of the
        station (a coarse search, for an uncertain prediction), then the usual
        +-`LocalizerConfig.window_half_m` window around that reference's station.

        Args:
            live_u8: The live image, uint8 (H, W) at the map camera's size.
            station_m: Predicted along-track station [m].
            t_ns: Frame time [ns].
            search_half_m: Half length of the coarse search [m]; None or not wider than
                the window: no coarse stage.
            yaw_offset_rad: The predicted heading minus the path tangent, CCW [rad]: the
                live image is first turned by it to look as the references do (their
                heading is the tangent), and the heading found includes it. Kernel
                weights fall fast with a heading difference (a few degrees cost accuracy,
                a turn's tens lose the fix), so a navigator that knows its heading gives it.
            altitude_m: The camera's height above the ground when the image was taken
                (predicted or measured) [m]: the image is also magnified by altitude_m /
                the map's altitude (clipped to `ALTITUDE_SCALE_RANGE`), to the
                references' scale. None: taken at the map's altitude.
        """
        t0 = time.perf_counter_ns()
        half = self.config.window_half_m
        coarse = None
        if search_half_m is not None and search_half_m > half:
            coarse = self.refmap.window(station_m, search_half_m)
        window = self.refmap.window(station_m, half)
        return self._run(
            live_u8, window, t_ns, float(station_m), t0, coarse, yaw_offset_rad, altitude_m
        )

    def localize_window(
        self,
        live_u8: npt.ArrayLike,
        window: slice,
        t_ns: int = 0,
        station_m: float = math.nan,
    ) -> LocalizerFix:
        """Localize a live image against an explicit window of the map (a slice).

        Args:
            live_u8: The live image, uint8 (H, W).
            window: Reference indices to compare (step 1).
            t_ns: Frame time [ns].
            station_m: The station the window stands for, recorded as given [m].
        """
        return self._run(live_u8, window, t_ns, station_m, time.perf_counter_ns())

    def _tangent(self, xy: FloatArray, fallback: float) -> float:
        if self.path is None or not np.all(np.isfinite(xy)):
            return fallback
        station, _ = self.path.project(xy)
        return float(self.path.tangent_yaw_at(station)[0])

    def _run(
        self,
        live_u8: npt.ArrayLike,
        window: slice,
        t_ns: int,
        station_m: float,
        t0: int,
        coarse: slice | None = None,
        yaw_offset_rad: float = 0.0,
        altitude_m: float | None = None,
    ) -> LocalizerFix:
        cfg = self.config
        live = np.asarray(live_u8)
        if live.dtype != np.uint8 or live.shape != self._hw:
            raise ValueError(f"live image must be uint8 {self._hw}, got {live.dtype} {live.shape}")
        offset = float(yaw_offset_rad) if math.isfinite(yaw_offset_rad) else 0.0
        scale = 1.0
        if altitude_m is not None and math.isfinite(altitude_m) and altitude_m > 0:
            scale = float(np.clip(altitude_m / self.refmap.altitude_m, *ALTITUDE_SCALE_RANGE))
        if offset != 0.0 or scale != 1.0:
            # turning the image CCW by the offset undoes a CCW yaw offset
            turn = np.array([math.degrees(offset)])
            live = rotate_images(live, turn, cfg.heading_border, scale)[0]
        if coarse is not None and coarse.stop <= coarse.start:
            window = coarse  # nothing to search: OFF_MAP below
            coarse = None
        start, stop, step = window.indices(len(self.refmap))
        if step != 1:
            raise ValueError(f"window must be a contiguous slice, got {window}")
        stop = max(start, stop)
        tm: dict[str, float] = dict.fromkeys(
            ("window", "rotate", "encode", "heading_encode", "codes", "kernel", "heading", "rest"),
            0.0,
        )
        t1 = time.perf_counter_ns()
        tm["window"] = _ms(t0, t1)
        base: dict[str, Any] = {
            "t_ns": int(t_ns),
            "window": (start, stop),
            "station_m": station_m,
            "timings_ms": tm,
            "yaw_offset_rad": offset,
            "scale": scale,
        }
        if stop == start:
            tm["total"] = _ms(t0, time.perf_counter_ns())
            return LocalizerFix(
                status=FixStatus.OFF_MAP,
                world_xy=_nan2(),
                yaw_rad=math.nan,
                cov_xy_m2=_nan22(),
                std_yaw_rad=math.nan,
                cov_along_cross_m2=_nan22(),
                **base,
            )
        heading = cfg.heading
        rot_codes: npt.NDArray[np.float32] | None = None
        if heading and cfg.single_batch:
            ta = time.perf_counter_ns()
            rotated = rotate_images(live, self._angles_deg[self._nonzero], cfg.heading_border)
            batch = np.concatenate([live[None], rotated])
            tb = time.perf_counter_ns()
            codes = self.encoder.encode(batch)
            tc = time.perf_counter_ns()
            tm["rotate"], tm["encode"] = _ms(ta, tb), _ms(tb, tc)
            y = codes[0]
            rot_codes = np.empty((len(self._angles_deg), codes.shape[1]), np.float32)
            rot_codes[~self._nonzero] = y
            rot_codes[self._nonzero] = codes[1:]
        else:
            ta = time.perf_counter_ns()
            y = self.encoder.encode(live[None])[0]
            tm["encode"] = _ms(ta, time.perf_counter_ns())
        ta = time.perf_counter_ns()
        if coarse is not None:  # the best reference of the wide search centres the window
            c0, c1, _ = coarse.indices(len(self.refmap))
            wc = kernel_weights(self.refmap.codes(slice(c0, c1)), y)
            best = c0 + int(np.argmax(np.where(np.isfinite(wc), wc, -np.inf)))
            station_best = float(self.refmap.grid.station_m[best])
            start, stop, _ = self.refmap.window(station_best, cfg.window_half_m).indices(
                len(self.refmap)
            )
            base["window"] = (start, stop)
            base["search_window"] = (c0, c1)
        Y = self.refmap.codes(slice(start, stop))
        tb = time.perf_counter_ns()
        w = kernel_weights(Y, y)
        self.last_weights = w
        grid = self.refmap.grid
        kf = localize_weights(
            w, grid.world_xyyaw[start:stop], cfg, ref_station_m=grid.station_m[start:stop]
        )
        tc = time.perf_counter_ns()
        tm["codes"], tm["kernel"] = _ms(ta, tb), _ms(tb, tc)

        hf: HeadingFix | None = None
        usable = kf.best >= 0 and kf.status is not FixStatus.DEGENERATE_COV
        if heading and usable:
            beta = float(grid.world_xyyaw[start + kf.best, 2])
            if rot_codes is None:
                ta = time.perf_counter_ns()
                rotated = rotate_images(live, self._angles_deg[self._nonzero], cfg.heading_border)
                tb = time.perf_counter_ns()
                enc = self.encoder.encode(rotated)
                tc = time.perf_counter_ns()
                tm["rotate"], tm["heading_encode"] = _ms(ta, tb), _ms(tb, tc)
                rot_codes = np.empty((len(self._angles_deg), enc.shape[1]), np.float32)
                rot_codes[~self._nonzero] = y
                rot_codes[self._nonzero] = enc
            ta = time.perf_counter_ns()
            hf = heading_from_codes(
                rot_codes, self._angles_rad, Y[kf.best], beta + offset, cfg.heading_estimator
            )
            tm["heading"] = _ms(ta, time.perf_counter_ns())

        ta = time.perf_counter_ns()
        tangent = self._tangent(kf.world_xy, kf.tangent_yaw_rad)
        if math.isfinite(tangent):
            R = path_axes_R_world(tangent)
            cov_ac = R @ kf.cov_xy_m2 @ R.T
        else:
            cov_ac = kf.cov_along_cross_m2
        finite = np.where(np.isfinite(w), w, -np.inf)
        k = min(cfg.top_k, len(w))
        top = np.argsort(-finite, kind="stable")[:k]
        fix_kw: dict[str, Any] = {}
        if hf is not None:
            fix_kw = {"heading_angles_rad": hf.angles_rad, "heading_weights": hf.weights}
        tm["rest"] = _ms(ta, time.perf_counter_ns())
        tm["total"] = _ms(t0, time.perf_counter_ns())
        fix = LocalizerFix(
            status=kf.status,
            world_xy=kf.world_xy,
            yaw_rad=hf.yaw_rad if hf is not None else math.nan,
            cov_xy_m2=kf.cov_xy_m2,
            std_yaw_rad=hf.std_yaw_rad if hf is not None else math.nan,
            cov_along_cross_m2=cov_ac,
            tangent_yaw_rad=tangent,
            best_index=start + kf.best if kf.best >= 0 else -1,
            top_index=start + top,
            top_weight=w[top],
            **base,
            **fix_kw,
        )
        logger.debug(
            "t=%d window %d:%d -> %s xy=%s yaw=%s (%.2f ms)",
            t_ns,
            start,
            stop,
            fix.status.value,
            fix.world_xy,
            fix.yaw_rad,
            tm["total"],
        )
        return fix
