"""Reference views augmented as a live camera might see them, for training the autoencoder.

`augment_view` relights a reference view under one of the six conditions (without shadows)
and gives it that condition's sensor effects; `geometric_jitter` tilts it a little and
changes its scale, as the camera's pose would; `augment_views` does both to a batch under
conditions drawn at random.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np
import numpy.typing as npt

from geonav.imaging.lighting import CONDITIONS, condition_lighting, relight
from geonav.imaging.sensor import apply_sensor, sensor_preset

logger = logging.getLogger(__name__)


def augment_view(
    view: npt.NDArray[np.uint8], condition: str, rng: np.random.Generator
) -> npt.NDArray[np.uint8]:
    """A reference view as a live camera might see it under `condition`, without shadows.

    The view's grey values stand in for the scene (R = G = B), are relit with the
    condition's tone, white balance and exposure (`relight` on flat ground), turned back to
    grey with the renderer's luma weights, and get that condition's sensor effects. Used to
    augment training views (a denoising objective: reconstruct the clean view) and to
    render held-out live views for model selection.
    """
    if view.dtype != np.uint8 or view.ndim != 2:
        raise ValueError(f"view must be a 2-D uint8 image, got {view.dtype} {view.shape}")
    rgb = relight(np.repeat(view[:, :, None], 3, axis=2), condition_lighting(condition))
    grey = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    out = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
    return apply_sensor(out, sensor_preset(condition), rng)


def tilt_homography(
    shape_hw: tuple[int, int],
    about_x_deg: float,
    about_y_deg: float,
    scale: float = 1.0,
    focal_px: float | None = None,
) -> npt.NDArray[np.float64]:
    """S K R K^-1: a view's pixels -> those of the camera turned by R and magnified by S.

    R turns by `about_x_deg` about the image's x axis (right), then by `about_y_deg`
    about its y axis (down); S magnifies by `scale` about the image centre.

    Args:
        shape_hw: Image height and width [px].
        about_x_deg: Rotation about the image x axis [deg].
        about_y_deg: Rotation about the image y axis [deg].
        scale: Magnification [-].
        focal_px: Focal length [px]; None: W / 2 (the default camera's 90 deg HFOV).

    Returns:
        (3, 3) homography, for `cv2.warpPerspective`.
    """
    h, w = shape_hw
    f = w / 2.0 if focal_px is None else float(focal_px)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    a, b = math.radians(about_x_deg), math.radians(about_y_deg)
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    R = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]]) @ np.array(
        [[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]]
    )
    S = np.array([[scale, 0.0, (1 - scale) * cx], [0.0, scale, (1 - scale) * cy], [0.0, 0.0, 1.0]])
    return S @ K @ R @ np.linalg.inv(K)


def geometric_jitter(
    view: npt.NDArray[np.uint8],
    rng: np.random.Generator,
    tilt_deg: float,
    scale_frac: float,
    focal_px: float | None = None,
) -> npt.NDArray[np.uint8]:
    """A view as the camera sees it tilted a little and from a slightly different height.

    Roll and pitch are drawn uniformly in +-`tilt_deg` and the magnification in 1 +-
    `scale_frac`; the view is warped by S K R K^-1 (a rotation about the camera centre is
    exactly that homography, whatever the scene; a change of height over flat ground is
    exactly a magnification S about the principal point). Borders that the warp uncovers
    are mirrored.

    Args:
        view: Greyscale view (H, W) uint8.
        rng: Random source.
        tilt_deg: Largest roll and pitch [deg].
        scale_frac: Largest relative change of the ground scale [-].
        focal_px: Focal length [px]; None: W / 2 (the default camera's 90 deg HFOV).
    """
    if view.dtype != np.uint8 or view.ndim != 2:
        raise ValueError(f"view must be a 2-D uint8 image, got {view.dtype} {view.shape}")
    if not (tilt_deg >= 0 and 0 <= scale_frac < 1):
        raise ValueError(
            f"need tilt_deg >= 0 and 0 <= scale_frac < 1, got {tilt_deg}, {scale_frac}"
        )
    h, w = view.shape
    a, b = rng.uniform(-tilt_deg, tilt_deg, 2)
    H = tilt_homography(
        (h, w), float(a), float(b), 1.0 + rng.uniform(-scale_frac, scale_frac), focal_px
    )
    out = cv2.warpPerspective(
        view, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101
    )
    return np.asarray(out, dtype=np.uint8)


def augment_views(
    views: npt.NDArray[np.uint8],
    rng: np.random.Generator,
    tilt_deg: float = 0.0,
    scale_frac: float = 0.0,
) -> npt.NDArray[np.uint8]:
    """`augment_view` of each view (N, H, W) under a condition drawn uniformly.

    With `tilt_deg` or `scale_frac`, each view first gets `geometric_jitter` (the camera's
    pose: before its sensor's vignetting, noise, blur and JPEG).
    """
    names = rng.integers(0, len(CONDITIONS), len(views))
    out = []
    for v, c in zip(views, names, strict=True):
        if tilt_deg > 0 or scale_frac > 0:
            v = geometric_jitter(v, rng, tilt_deg, scale_frac)
        out.append(augment_view(v, CONDITIONS[int(c)], rng))
    return np.stack(out)
