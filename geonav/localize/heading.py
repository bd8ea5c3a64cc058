"""The heading stage of the kernel localizer (paper III-C eq. 5-6): rotations of the live image.

The live image is rotated by each of `LocalizerConfig.heading_angles_deg` (CCW on the
screen, about the image centre, `cv2.warpAffine`), encoded, and compared with the best
reference's code: ``w_theta = Y_theta^T y_best``; the same threshold and normalisation as
the position stage (`geonav.localize.kernel`, steps 2-3) give
``theta_hat = sum x_theta w_bar_theta`` and ``yaw = beta + theta_hat``, beta the best
reference's yaw.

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
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from geonav.localize.config import HEADING_BORDERS, HEADING_ESTIMATORS
from geonav.localize.kernel import kernel_weights, threshold_weights

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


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


def rotate_images(
    live: npt.ArrayLike,
    angles_deg: npt.ArrayLike,
    border: str = "reflect",
    scale: float = 1.0,
) -> npt.NDArray[Any]:
    """The live image rotated about its centre by each angle, CCW on the screen.

    Args:
        live: Greyscale image, uint8, or float32 as an encoder normalised it
            (`geonav.codes.encoder.Encoder.normalise`).
        angles_deg: Rotations, positive counter-clockwise as seen on the screen
            (`cv2.getRotationMatrix2D`) [deg].
        border: ``reflect`` (mirror the image into the uncovered corners) or ``constant`` (0).
        scale: Also magnify about the centre by this factor (> 0) [-]: a view taken at
            altitude h looks as one from h0 after magnifying it by h / h0.

    Shape:
        live: (H, W). angles_deg: (A,). Output: (A, H, W), of the input's dtype.
    """
    img = np.asarray(live)
    if img.dtype not in (np.uint8, np.float32) or img.ndim != 2:
        raise ValueError(f"live image must be uint8 or float32 (H, W), got {img.dtype} {img.shape}")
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
    mode = cv2.BORDER_REFLECT_101 if border == "reflect" else HEADING_BORDERS[border]
    out = np.empty((len(angles), h, w), img.dtype)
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
