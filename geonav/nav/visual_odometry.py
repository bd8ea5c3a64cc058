"""Visual odometry from two consecutive nadir frames: planar motion in the earlier body frame.

The output feeds `factors.odometry.planar_odometry_factor(ki, kj, dx_m, dy_m, dyaw, cov3)`:
dx, dy are the motion of the later pose written in the body frame (FLU) of the earlier pose
[m], dyaw is the change of heading, counter-clockwise [rad].

Geometry (level nadir camera, see `geonav.imaging.camera`): a ground point at body coordinates
b = (forward, left) [m] is seen at the centred pixel q = (u - cx, v - cy) [px] with

    b = g * M q,   M = [[0, -1], [-1, 0]]   (forward = -v, left = -u; M = M^-1, det M = -1)

where g is the ground sample distance [m/px]. Between the earlier frame 0 and the later
frame 1, b1 = Rz(-dyaw) (b0 - t) with t = (dx, dy). Substituting and using
M Rz(a) M = Rz(-a) gives the image similarity

    q1 = s Rz(dyaw) q0 + T_c,   s = g0 / g1,   T_c = -M Rz(-dyaw) t / g1,

so the matrix angle of the similarity in (u, v) pixel coordinates *is* dyaw (with v down,
a positive matrix angle looks clockwise on screen: the ground turns CW when the body turns
CCW), and t = -(g0 / s) Rz(dyaw) M T_c. OpenCV fits p1 = A p0 + T in raw pixels, so the
centred translation is T_c = T + (A - I) c, c the principal point.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from geonav.imaging.camera import NadirCamera

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]

# Centred pixel (du, dv) -> body (forward, left), per metre of GSD: forward = -dv, left = -du.
_M = np.array([[0.0, -1.0], [-1.0, 0.0]])


def _rot2(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _drot2(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[-s, -c], [c, -s]])


@dataclass(frozen=True, slots=True)
class VoConfig:
    """Settings of the feature-based visual odometry."""

    max_features: int = 800
    """ORB features detected per frame [count]."""
    fast_threshold: int = 10
    """ORB FAST corner threshold [grey levels]."""
    ransac_reproj_px: float = 2.0
    """RANSAC inlier threshold of the similarity fit [px]."""
    min_inliers: int = 25
    """Fewest RANSAC inliers for a usable estimate [count]."""
    pixel_sigma_floor_px: float = 0.3
    """Lower bound on the per-coordinate pixel noise used for the covariance [px]."""
    max_scale_change: float = 0.2
    """Largest accepted |scale - 1| of the image similarity (altitude change) [ratio]."""

    def __post_init__(self) -> None:
        if self.max_features < 4 or self.min_inliers < 3:
            raise ValueError(f"need max_features >= 4, min_inliers >= 3, got {self}")
        if not (self.ransac_reproj_px > 0 and self.pixel_sigma_floor_px > 0):
            raise ValueError(f"ransac_reproj_px and pixel_sigma_floor_px must be > 0, got {self}")
        if not 0 < self.max_scale_change < 1:
            raise ValueError(f"max_scale_change must be in (0, 1), got {self.max_scale_change=}")


def _nan_cov() -> FloatArray:
    return np.full((3, 3), np.nan)


@dataclass(frozen=True, slots=True)
class VoResult:
    """Planar motion between two frames, in the body frame (FLU) of the earlier one."""

    ok: bool
    """True when the estimate is usable; False with `reason` otherwise."""
    dx_m: float = math.nan
    """Forward motion of the later pose in the earlier body frame [m]."""
    dy_m: float = math.nan
    """Leftward motion of the later pose in the earlier body frame [m]."""
    dyaw_rad: float = math.nan
    """Change of heading, counter-clockwise [rad]."""
    cov3: FloatArray = field(default_factory=_nan_cov)
    """(3, 3) covariance of [dx, dy, dyaw] [m^2, m^2, rad^2] (off-diagonals m rad)."""
    inliers: int = 0
    """RANSAC inliers of the similarity fit [count]."""
    reason: str = ""
    """Why the estimate failed; empty when ok."""
    scale: float = math.nan
    """Image scale of the later frame relative to the earlier one (g0 / g1) [ratio]."""

    def __post_init__(self) -> None:
        cov = np.array(self.cov3, dtype=np.float64)
        if cov.shape != (3, 3):
            raise ValueError(f"cov3 must be (3, 3), got {cov.shape}")
        cov.setflags(write=False)
        object.__setattr__(self, "cov3", cov)
        if self.ok:
            if self.reason:
                raise ValueError(f"an ok result has no reason, got {self.reason=}")
            values = (self.dx_m, self.dy_m, self.dyaw_rad)
            if not (all(math.isfinite(v) for v in values) and np.all(np.isfinite(cov))):
                raise ValueError(f"an ok result must be finite, got {values}, {cov}")
        elif not self.reason:
            raise ValueError("a failed result needs a reason")


def _check_image(name: str, img: object, shape: tuple[int, int]) -> U8Array:
    if not isinstance(img, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(img)=}")
    if img.dtype != np.uint8 or img.shape != shape:
        raise ValueError(
            f"{name} must be uint8 {shape} (H, W), got {img.dtype} {img.shape} instead"
        )
    return np.ascontiguousarray(img)


def estimate_motion(
    prev_u8: U8Array,
    curr_u8: U8Array,
    altitude_m: float,
    camera: NadirCamera | None = None,
    config: VoConfig | None = None,
) -> VoResult:
    """Planar body motion between two consecutive nadir frames.

    ORB features are matched (Hamming, cross-check) and a similarity (rotation, translation,
    scale) is fitted with RANSAC; it is converted into the motion of the later body pose in
    the body frame of the earlier one (see the module docstring). The covariance is
    sigma^2 (J^T J)^-1 of the rigid part (centred translation, angle) over the inliers, with
    sigma = max(inlier residual RMS per coordinate, `pixel_sigma_floor_px`), propagated to
    [dx, dy, dyaw]. Flat, repetitive or too different frames give ``ok=False``.

    Args:
        prev_u8: Earlier greyscale frame.
        curr_u8: Later greyscale frame.
        altitude_m: Height of the camera above the ground at the earlier frame [m].
        camera: The camera model; the default `NadirCamera()` when None.
        config: Settings; `VoConfig()` when None.

    Returns:
        The motion, its covariance and the inlier count, or ``ok=False`` with a reason.

    Raises:
        ValueError: For images that are not uint8 (H, W) of the camera's size, or a
            non-positive altitude.

    Shape:
        - prev_u8, curr_u8: (H, W) uint8, H = camera.height_px, W = camera.width_px.
    """
    cam = camera or NadirCamera()
    cfg = config or VoConfig()
    shape = (cam.height_px, cam.width_px)
    img0 = _check_image("prev_u8", prev_u8, shape)
    img1 = _check_image("curr_u8", curr_u8, shape)
    if not (math.isfinite(altitude_m) and altitude_m > 0):
        raise ValueError(f"altitude_m must be positive and finite, got {altitude_m=}")

    orb = cv2.ORB.create(nfeatures=cfg.max_features, fastThreshold=cfg.fast_threshold)
    kp0, des0 = orb.detectAndCompute(img0, None)
    kp1, des1 = orb.detectAndCompute(img1, None)
    n_feat = min(len(kp0), len(kp1))
    if des0 is None or des1 is None or n_feat < cfg.min_inliers:
        return VoResult(ok=False, reason=f"too few features ({n_feat} < {cfg.min_inliers})")
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(des0, des1)
    if len(matches) < cfg.min_inliers:
        return VoResult(ok=False, reason=f"too few matches ({len(matches)} < {cfg.min_inliers})")
    p0 = np.array([kp0[m.queryIdx].pt for m in matches], dtype=np.float64)
    p1 = np.array([kp1[m.trainIdx].pt for m in matches], dtype=np.float64)
    affine, mask = cv2.estimateAffinePartial2D(
        p0, p1, method=cv2.RANSAC, ransacReprojThreshold=cfg.ransac_reproj_px
    )
    if affine is None or mask is None:
        return VoResult(ok=False, reason="similarity fit failed")
    inl = mask.ravel().astype(bool)
    n_in = int(inl.sum())
    if n_in < cfg.min_inliers:
        return VoResult(
            ok=False, inliers=n_in, reason=f"too few inliers ({n_in} < {cfg.min_inliers})"
        )

    a = np.asarray(affine, dtype=np.float64)
    lin, trans = a[:, :2], a[:, 2]
    dyaw = math.atan2(lin[1, 0], lin[0, 0])
    scale = math.hypot(lin[0, 0], lin[1, 0])
    if abs(scale - 1.0) > cfg.max_scale_change:
        return VoResult(
            ok=False, inliers=n_in, scale=scale, reason=f"implausible scale change {scale:.3f}"
        )
    centre = cam.K[:2, 2]
    t_c = trans + (lin - np.eye(2)) @ centre  # similarity translation about the centre [px]
    g0 = cam.gsd_m(altitude_m)
    k = -(g0 / scale)
    t_body = k * _rot2(dyaw) @ _M @ t_c  # (dx, dy) in the earlier body frame [m]

    # Residuals and Jacobian of q1 = s R(theta) q0 + t_c over (t_c_u, t_c_v, theta) [px].
    q0 = p0[inl] - centre
    q1 = p1[inl] - centre
    resid = q1 - (q0 @ lin.T + t_c)
    dof = max(2 * n_in - 4, 1)
    rms_px = math.sqrt(float(np.sum(resid**2)) / dof)
    sigma_px = max(rms_px, cfg.pixel_sigma_floor_px)
    jac = np.zeros((2 * n_in, 3))
    jac[0::2, 0] = 1.0
    jac[1::2, 1] = 1.0
    jac[:, 2] = (scale * q0 @ _drot2(dyaw).T).ravel()
    jtj = jac.T @ jac
    if np.linalg.cond(jtj) > 1e12:
        return VoResult(ok=False, inliers=n_in, scale=scale, reason="degenerate inlier geometry")
    cov_px = sigma_px**2 * np.linalg.inv(jtj)  # [px^2, px^2, rad^2]
    # d(dx, dy, dyaw) / d(t_c_u, t_c_v, theta).
    prop = np.zeros((3, 3))
    prop[:2, :2] = k * _rot2(dyaw) @ _M
    prop[:2, 2] = k * _drot2(dyaw) @ _M @ t_c
    prop[2, 2] = 1.0
    cov3 = prop @ cov_px @ prop.T
    cov3 = 0.5 * (cov3 + cov3.T)
    try:
        np.linalg.cholesky(cov3)
    except np.linalg.LinAlgError:
        return VoResult(ok=False, inliers=n_in, scale=scale, reason="covariance not positive")
    logger.debug(
        "vo: %d matches, %d inliers, rms %.3f px, scale %.4f", len(matches), n_in, rms_px, scale
    )
    return VoResult(
        ok=True,
        dx_m=float(t_body[0]),
        dy_m=float(t_body[1]),
        dyaw_rad=dyaw,
        cov3=cov3,
        inliers=n_in,
        scale=scale,
    )
