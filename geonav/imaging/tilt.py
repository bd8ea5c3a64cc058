"""A fixed camera's tilt measured from its image: the levelled view aligned to a render.

A camera fixed to the body is levelled under the predicted attitude before it is localized
(`geonav.imaging.live_camera.ReferenceWarp`). Where that attitude is off by a small
rotation, the levelled view is the view of a nadir camera tilted by it: the ground seen
under perspective. `fit_tilt` aligns the levelled view to a level render of the
orthophoto near the same pose by Gauss-Newton over that pose's six parameters (east,
north and yaw offsets, the altitude's scale, pitch and roll), coarse to fine, on locally
normalised images; the pitch and roll it finds are the levelling's error. The fit is
`NadirCamera.view_H_ground` itself, so the frames and signs are the renderer's.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from geonav.imaging.camera import BODY_R_CAM, NadirCamera, rot_zyx
from geonav.imaging.live_camera import ReferenceWarp
from geonav.imaging.render import Renderer

FloatArray = npt.NDArray[np.float64]
F32Array = npt.NDArray[np.float32]

STEPS = (1e-3, 1e-3, 1e-4, 1e-4, 1e-5, 1e-5)
"""Finite-difference steps of (dx/h, dy/h, dyaw, log scale, pitch, roll) [-, rad]."""
TOLERANCES = (1e-4, 1e-4, 1e-5, 1e-5, 2e-6, 2e-6)
"""A level's Gauss-Newton stops once every step is below these [-, rad]."""


@dataclass(frozen=True, slots=True)
class TiltFit:
    """The pose under which a level render of the ground matches a levelled view."""

    pitch_rad: float
    """Pitch of the levelled view against level, in its heading frame [rad]."""
    roll_rad: float
    """Roll of the levelled view against level [rad]."""
    cov_rad2: FloatArray
    """Gauss-Newton covariance of (pitch, roll), from the residual's variance (2, 2) [rad^2]."""
    offset_xy_m: tuple[float, float]
    """Offset of the view's position from the render's, in the render's heading frame
    (forward, left) [m]."""
    yaw_rad: float
    """Heading of the view against the render's [rad]."""
    scale: float
    """Altitude of the view over the render's [-]."""
    ncc: float
    """Normalised cross-correlation of the aligned images [-]."""
    iterations: int
    """Gauss-Newton steps taken at the finest level."""


def local_normalise(image: npt.ArrayLike, sigma_px: float) -> F32Array:
    """The image minus its local mean, over its local standard deviation (Gaussian window)."""
    a = np.asarray(image, dtype=np.float32)
    mean = cv2.GaussianBlur(a, (0, 0), sigma_px)
    dev = a - mean
    std = np.sqrt(cv2.GaussianBlur(dev * dev, (0, 0), sigma_px)) + 1e-3 * (float(a.std()) + 1.0)
    out: F32Array = dev / std
    return out


@functools.lru_cache(maxsize=16)
def _ground_of_render(camera: NadirCamera, altitude_m: float) -> tuple[FloatArray, FloatArray]:
    """K, and the render's pixels to the ground (the inverse of its `view_H_ground`)."""
    inv = np.linalg.inv(camera.view_H_ground([0.0, 0.0, altitude_m], 0.0))
    return camera.K, np.asarray(inv, dtype=np.float64)


def _homography(camera: NadirCamera, altitude_m: float, q: FloatArray) -> FloatArray:
    """Pixels of the render (level, at the origin, heading 0) to those of the view at q.

    The view's `NadirCamera.view_H_ground` at (dx h, dy h, h e^log_s), written out.
    """
    dx, dy, dyaw, log_s, pitch, roll = q
    k, ground_H_render = _ground_of_render(camera, altitude_m)
    cam_R_world = (rot_zyx(dyaw, pitch, roll) @ BODY_R_CAM).T
    c = np.array([dx * altitude_m, dy * altitude_m, altitude_m * math.exp(log_s)])
    view = k @ np.column_stack([cam_R_world[:, 0], cam_R_world[:, 1], -cam_R_world @ c])
    out: FloatArray = view @ ground_H_render
    return out / out[2, 2]


def _apply(H: FloatArray, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Pixels (u, v) under homography H."""
    w = H[2, 0] * u + H[2, 1] * v + H[2, 2]
    return (H[0, 0] * u + H[0, 1] * v + H[0, 2]) / w, (H[1, 0] * u + H[1, 1] * v + H[1, 2]) / w


def _shift_start(a: F32Array, b: F32Array, camera: NadirCamera, altitude_m: float) -> FloatArray:
    """(dx/h, dy/h) that moves the render's centre where phase correlation puts the view's."""
    win = cv2.createHanningWindow((camera.width_px, camera.height_px), cv2.CV_64F)
    (su, sv), _ = cv2.phaseCorrelate(b.astype(np.float64), a.astype(np.float64), win)
    c = np.array([[(camera.width_px - 1) / 2.0], [(camera.height_px - 1) / 2.0]])
    jac = np.empty((2, 2))
    for j in range(2):
        dq = np.zeros(6)
        dq[j] = 1e-3
        x, y = _apply(_homography(camera, altitude_m, dq), c[0], c[1])
        jac[:, j] = (float(x[0]) - c[0, 0], float(y[0]) - c[1, 0])
    out: FloatArray = np.linalg.solve(jac / 1e-3, np.array([su, sv]))
    return out


@dataclass(frozen=True, slots=True)
class _Pixels:
    u: FloatArray
    v: FloatArray
    shape: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class _Sample:
    x: FloatArray
    y: FloatArray
    w: FloatArray
    inside: npt.NDArray[np.bool_]
    val: F32Array
    ix: F32Array
    iy: F32Array


def _sample(
    camera: NadirCamera, altitude_m: float, q: FloatArray, px: _Pixels, images: tuple[F32Array, ...]
) -> _Sample | None:
    """The view and its gradients where the render's pixels land under q; None: mostly off it."""
    H = _homography(camera, altitude_m, q)
    w = H[2, 0] * px.u + H[2, 1] * px.v + H[2, 2]
    x = (H[0, 0] * px.u + H[0, 1] * px.v + H[0, 2]) / w
    y = (H[1, 0] * px.u + H[1, 1] * px.v + H[1, 2]) / w
    inside = (x >= 0) & (x <= camera.width_px - 1) & (y >= 0) & (y <= camera.height_px - 1)
    if inside.mean() < 0.8:
        return None
    xs, ys = x.astype(np.float32).reshape(px.shape), y.astype(np.float32).reshape(px.shape)
    val, ix, iy = (
        np.asarray(cv2.remap(img, xs, ys, cv2.INTER_LINEAR), dtype=np.float32).ravel()
        for img in images
    )
    return _Sample(x, y, w, inside, val, ix, iy)


def fit_tilt(
    levelled: npt.ArrayLike,
    render: npt.ArrayLike,
    camera: NadirCamera,
    altitude_m: float,
    levels: int = 2,
    iterations: int = 6,
    normalise_sigma_px: float = 4.0,
    margin_px: int = 8,
    stride: int = 3,
) -> TiltFit | None:
    """Align `levelled` (the view) to `render` (level, nadir, near the same pose).

    Args:
        levelled: The levelled live view, (H, W) in `camera`.
        render: The orthophoto rendered level through `camera` near the same pose.
        camera: The camera both images are in.
        altitude_m: Altitude of the render above the ground [m].
        levels: Pyramid levels, coarse to fine.
        iterations: Most Gauss-Newton steps per level.
        normalise_sigma_px: Window of the local normalisation at full size [px].
        margin_px: Border left out of the residual at full size [px].
        stride: Every how many pixels, in each direction, the residual is sampled [px].

    Returns:
        The fit, or None where the system is singular or the fit leaves the image.
    """
    a0 = np.asarray(levelled, dtype=np.float32)
    b0 = np.asarray(render, dtype=np.float32)
    if a0.shape != b0.shape or a0.shape != (camera.height_px, camera.width_px):
        raise ValueError(
            f"images must both be {camera.width_px}x{camera.height_px} px, got {a0.shape[::-1]} "
            f"and {b0.shape[::-1]}"
        )
    q = np.zeros(6)
    steps, tol = np.asarray(STEPS), np.asarray(TOLERANCES)
    jtj, r_var, ncc, taken = np.eye(6), math.nan, math.nan, 0
    for level in range(levels - 1, -1, -1):
        f = 2**level
        cam = camera if f == 1 else NadirCamera(camera.width_px // f, camera.height_px // f,
                                                camera.hfov_deg)  # fmt: skip
        a, b = (local_normalise(cv2.resize(img, (cam.width_px, cam.height_px),
                                           interpolation=cv2.INTER_AREA), normalise_sigma_px)
                for img in (a0, b0))  # fmt: skip
        if level == levels - 1:
            q[:2] = _shift_start(a, b, cam, altitude_m)
        m = max(2, margin_px // f)
        vv, uu = np.mgrid[m : cam.height_px - m : stride, m : cam.width_px - m : stride]
        px = _Pixels(uu.ravel().astype(np.float64), vv.ravel().astype(np.float64), uu.shape)
        target = b[m : cam.height_px - m : stride, m : cam.width_px - m : stride].ravel()
        images = (a, *(np.asarray(cv2.Sobel(a, cv2.CV_32F, dx, 1 - dx, ksize=3) / 8.0,
                                  dtype=np.float32) for dx in (1, 0)))  # fmt: skip
        # Coarse levels cannot see the tilt's perspective: a tilt there is a shift.
        free = np.arange(6) if level == 0 else np.arange(4)
        lam, cost, q_prev = 1e-4, math.inf, q.copy()
        for it in range(iterations):
            s = _sample(cam, altitude_m, q, px, images)
            if s is None:
                return None
            new_cost = float(np.mean((s.val - target)[s.inside] ** 2))
            if new_cost > cost:  # the step made it worse: back, and damp more
                q, lam = q_prev.copy(), lam * 10.0
                s = _sample(cam, altitude_m, q, px, images)
                if s is None or lam > 1e3:
                    break
            else:
                cost, lam = new_cost, max(lam / 10.0, 1e-6)
            jac = np.empty((int(s.inside.sum()), len(free)))
            w = s.w[s.inside]
            uu_in, vv_in, x, y = px.u[s.inside], px.v[s.inside], s.x[s.inside], s.y[s.inside]
            for col, j in enumerate(free):
                dq = np.zeros(6)
                dq[j] = steps[j]
                dH = _homography(cam, altitude_m, q + dq) - _homography(cam, altitude_m, q - dq)
                dH /= 2 * steps[j]
                d3 = dH[2, 0] * uu_in + dH[2, 1] * vv_in + dH[2, 2]
                dx = (dH[0, 0] * uu_in + dH[0, 1] * vv_in + dH[0, 2] - x * d3) / w
                dy = (dH[1, 0] * uu_in + dH[1, 1] * vv_in + dH[1, 2] - y * d3) / w
                jac[:, col] = s.ix[s.inside] * dx + s.iy[s.inside] * dy
            r = (s.val - target)[s.inside].astype(np.float64)
            jtj_free = jac.T @ jac
            try:
                delta = -np.linalg.solve(jtj_free + lam * np.diag(np.diag(jtj_free)), jac.T @ r)
            except np.linalg.LinAlgError:
                return None
            q_prev = q.copy()
            q[free] += delta
            r_var = float(r.var())
            ncc = float(np.corrcoef(s.val[s.inside], target[s.inside])[0, 1])
            taken = it + 1
            if level == 0:
                jtj = jtj_free
            if np.all(np.abs(delta) < tol[free]):
                break
    try:
        cov = np.linalg.inv(jtj) * r_var
    except np.linalg.LinAlgError:
        return None
    dx, dy, dyaw, log_s, pitch, roll = (float(v) for v in q)
    return TiltFit(pitch, roll, cov[4:, 4:].copy(), (dx * altitude_m, dy * altitude_m), dyaw,
                   math.exp(log_s), ncc, taken)  # fmt: skip


@dataclass(frozen=True, slots=True)
class TiltMeasurement:
    """Which way is up in the body frame, as a fixed camera's image says."""

    body_up: FloatArray
    """The world's up in the body frame, a unit vector (3,)."""
    sigma_rad: float
    """Standard deviation of its direction, per axis [rad]."""
    fit: TiltFit
    """The alignment it came from."""


def body_up_measured(levelled_ypr_rad: tuple[float, float, float], fit: TiltFit) -> FloatArray:
    """The world's up in the body frame: the levelling attitude corrected by the fit's tilt.

    The view levelled under R_lev = Ypr(yaw, pitch, roll) is the level camera's tilted by
    R_fit (in the heading frame), so the body's attitude is Rz(yaw) R_fit Rz(yaw)^T R_lev.
    """
    yaw, pitch, roll = levelled_ypr_rad
    r_lev = rot_zyx(yaw, pitch, roll)
    r_fit = rot_zyx(0.0, fit.pitch_rad, fit.roll_rad)
    rz = rot_zyx(yaw)
    world_R_body = rz @ r_fit @ rz.T @ r_lev
    up: FloatArray = world_R_body.T @ np.array([0.0, 0.0, 1.0])
    return up


class TiltMeter:
    """Measures a fixed camera's tilt from its image.

    The image is levelled into a wide nadir camera and fitted (`fit_tilt`) to the
    orthophoto rendered there.

    Args:
        ortho: The map's orthophoto.
        live: The flight's camera (`geonav.imaging.live_camera.LiveCamera`).
        altitude_m: The map's altitude [m] (the render's resampling level).
        camera: The nadir camera the fit runs in; default 640 x 320 at 60 deg, or
            narrower where the live camera is.
        min_ncc: A fit whose aligned images correlate less is not a measurement.
        sigma_scale: The Gauss-Newton sigma times this is the measurement's (the
            residual's pixels are not independent).
        sigma_floor_rad: The least sigma a measurement is given [rad].
    """

    SIGMA_SCALE = 2.5
    """`sigma_scale`'s default."""

    def __init__(
        self,
        ortho: Any,
        live: Any,
        altitude_m: float,
        camera: NadirCamera | None = None,
        min_ncc: float = 0.8,
        sigma_scale: float = SIGMA_SCALE,
        sigma_floor_rad: float = math.radians(0.02),
    ) -> None:
        if camera is None:
            fu = float(live.intrinsics[0])
            live_hfov = math.degrees(2.0 * math.atan(0.5 * live.width_px / fu))
            camera = NadirCamera(640, 320, min(60.0, 0.7 * live_hfov))
        self.camera = camera
        self.warp = ReferenceWarp(live, camera)
        self.renderer = Renderer(ortho, camera, altitude_m)
        self.min_ncc, self.sigma_scale, self.sigma_floor_rad = min_ncc, sigma_scale, sigma_floor_rad

    def measure(
        self,
        image_u8: npt.NDArray[np.uint8],
        world_xy: npt.ArrayLike,
        altitude_m: float,
        levelled_ypr_rad: tuple[float, float, float],
    ) -> TiltMeasurement | None:
        """The body's up from the live `image_u8`; None where the view or fit is not usable.

        The image was taken near `world_xy` at `altitude_m` and is levelled under
        `levelled_ypr_rad` (yaw, pitch, roll) [rad].
        """
        yaw, pitch, roll = levelled_ypr_rad
        try:
            levelled = self.warp(image_u8, altitude_m, pitch, roll)
        except ValueError:
            return None
        x, y = (float(v) for v in np.asarray(world_xy, dtype=np.float64).ravel())
        render, on_map = self.renderer.render_masked((x, y, yaw), altitude_m)
        if not bool(np.all(on_map)):
            return None
        fit = fit_tilt(levelled, render, self.camera, altitude_m)
        if fit is None or not (fit.ncc >= self.min_ncc):
            return None
        sigma = math.sqrt(float(np.max(np.linalg.eigvalsh(fit.cov_rad2))))
        sigma = max(self.sigma_scale * sigma, self.sigma_floor_rad)
        return TiltMeasurement(body_up_measured(levelled_ypr_rad, fit), sigma, fit)
