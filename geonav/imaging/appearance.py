"""Appearance conditions for simulated live camera views.

Two stages turn a clean orthophoto rendering into something that looks like a live frame
taken at one of the six times of day of the paper's dataset (`CONDITIONS`):

1. `relight` changes the scene lighting of an RGB orthophoto window *before* it is warped
   into a camera view: cast shadows from a height layer for a given sun direction
   (`shadow_mask`), then colour temperature, exposure, gamma and contrast.
2. `apply_sensor` adds sensor effects to the final greyscale view: vignetting, blur,
   shot + read noise and a JPEG round trip. It is the only function that draws random
   numbers, from the `numpy.random.Generator` it is given.

Raster convention (as `map_px`): row 0 is north, columns increase east, square pixels of
`gsd_m` metres. In world terms column = +x (east) and row = -y (north is up). Sun azimuths
are counter-clockwise from east, like yaw: 0 = sun in the east, 90 = sun in the north.

NOTE(appearance): the orthophoto already contains the shadows of the day it was taken;
`relight` adds new ones, it cannot remove the old ones.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields

import cv2
import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

CONDITIONS: tuple[str, ...] = ("sunrise", "morning", "noon", "afternoon", "evening", "sunset")
"""The six lighting conditions of the paper's live runs, in time order."""

_DISPLAY_GAMMA = 2.2
"""Simple power law between 8-bit display values and linear light (sRGB-like)."""
_WB_WAVELENGTHS_M = (610e-9, 550e-9, 465e-9)
"""Representative wavelengths of the R, G, B channels [m]."""
_PLANCK_C2_MK = 1.4388e-2
"""Second radiation constant h c / k [m K]."""
_REFERENCE_TEMPERATURE_K = 6500.0
"""Colour temperature that the orthophoto is assumed to be white-balanced for [K]."""
_WB_STRENGTH = 0.5
"""Fraction (in log space) of the blackbody tint that survives the camera's auto white balance."""


@dataclass(frozen=True, slots=True)
class Lighting:
    """Scene lighting of one time of day."""

    sun_azimuth_deg: float
    """Horizontal direction towards the sun, counter-clockwise from east (raster +column) [deg]."""
    sun_elevation_deg: float
    """Sun elevation above the horizon, in (0, 90] [deg]."""
    color_temperature_k: float
    """Colour temperature of the light, ~2500 at sunrise/sunset to 6500 at noon [K]."""
    exposure: float
    """Multiplicative gain on linear intensity [-]."""
    gamma: float
    """Exponent of the tone curve applied to display intensity in [0, 1] [-]."""
    contrast: float
    """Contrast gain about mid-grey (0.5), 1 = unchanged [-]."""
    ambient: float
    """Brightness of shadowed ground relative to lit ground (linear light), in (0, 1] [-]."""

    def __post_init__(self) -> None:
        """Check that every field is finite and in its range."""
        bad = [f.name for f in fields(self) if not math.isfinite(getattr(self, f.name))]
        if bad:
            raise ValueError(f"Lighting fields {bad} must be finite, got {self!r}")
        if not 0.0 < self.sun_elevation_deg <= 90.0:
            raise ValueError(f"sun_elevation_deg must be in (0, 90], got {self.sun_elevation_deg}")
        if not 1000.0 <= self.color_temperature_k <= 40000.0:
            raise ValueError(
                f"color_temperature_k must be in [1000, 40000], got {self.color_temperature_k}"
            )
        if self.exposure <= 0.0 or self.gamma <= 0.0 or self.contrast <= 0.0:
            raise ValueError(
                f"exposure, gamma and contrast must be > 0, got {self.exposure}, {self.gamma}, "
                f"{self.contrast}"
            )
        if not 0.0 < self.ambient <= 1.0:
            raise ValueError(f"ambient must be in (0, 1], got {self.ambient}")


def _compass(heading_deg: float) -> float:
    """Convert a compass bearing (clockwise from north) to CCW-from-east degrees in [0, 360)."""
    return (90.0 - heading_deg) % 360.0


LIGHTING: dict[str, Lighting] = {
    # Mid-latitude (~45 N) summer day; sun bearings written as compass values for review.
    # name:          compass bearing,  elev,   temp,   exposure, gamma, contrast, ambient
    "sunrise": Lighting(_compass(60.0), 6.0, 2700.0, 0.70, 1.10, 0.90, 0.60),
    "morning": Lighting(_compass(100.0), 35.0, 5000.0, 0.95, 1.00, 1.00, 0.40),
    "noon": Lighting(_compass(180.0), 68.0, 6500.0, 1.05, 0.95, 1.10, 0.35),
    "afternoon": Lighting(_compass(240.0), 45.0, 5800.0, 1.00, 1.00, 1.05, 0.38),
    "evening": Lighting(_compass(280.0), 18.0, 4000.0, 0.80, 1.05, 0.95, 0.45),
    "sunset": Lighting(_compass(300.0), 5.0, 2500.0, 0.60, 1.10, 0.85, 0.60),
}
"""Lighting per entry of `CONDITIONS`: low warm sun with long shadows at sunrise/sunset,
high neutral sun in the south at noon, sun in the east in the morning and west in the evening."""


def condition_lighting(name: str) -> Lighting:
    """Return the `Lighting` of a named condition.

    Raises:
        ValueError: If `name` is not one of `CONDITIONS`.
    """
    if name not in LIGHTING:
        raise ValueError(f"unknown lighting condition {name!r}; expected one of {CONDITIONS}")
    return LIGHTING[name]


def shadow_mask(
    height_m: npt.NDArray[np.float32],
    gsd_m: float,
    sun_azimuth_deg: float,
    sun_elevation_deg: float,
) -> npt.NDArray[np.float32]:
    """Cast shadows of a height layer for a sun direction.

    A point is in shadow if, walking from it horizontally towards the sun, some terrain
    point at distance d is higher than its own height + d tan(elevation). The height layer
    is rotated so that the sun points to row 0, the shadow-volume height
    S(x) = max_{k >= 1} h(x - k) - k gsd tan(elevation) is built in one running-max sweep
    over rows, rotated back and compared with the full-resolution own height, so roof tops
    stay lit. The output is the ramp clip(0.5 + (h - S) / (gsd tan(elevation)), 0, 1):
    0.5 where an occluder's pixel centre grazes the ray, so shadow tips land within half a
    pixel of both the pixel-centre and the pixel-face model, edges are anti-aliased over
    about one pixel, and ground rising towards the sun at less than half the sun's slope is
    not darkened by its own pixel steps. Terrain beyond the window continues the edge heights.

    Args:
        height_m: Height above ground of each pixel [m].
        gsd_m: Ground sample distance of the raster [m/px].
        sun_azimuth_deg: Direction towards the sun, CCW from east (raster +column) [deg].
        sun_elevation_deg: Sun elevation above the horizon, in (0, 90] [deg].

    Returns:
        Lit fraction per pixel, 1 = lit, 0 = fully in cast shadow.

    Raises:
        ValueError: If the heights are not a finite 2-D array or an angle or the gsd is bad.

    Shape:
        - height_m: (H, W), float.
        - Output: (H, W), float32 in [0, 1].
    """
    h = np.ascontiguousarray(height_m, dtype=np.float32)
    if h.ndim != 2 or h.size == 0:
        raise ValueError(f"height_m must be a non-empty (H, W) array, got shape {h.shape}")
    if not np.isfinite(h).all():
        raise ValueError("height_m must be finite everywhere")
    if not (math.isfinite(gsd_m) and gsd_m > 0.0):
        raise ValueError(f"gsd_m must be > 0, got {gsd_m}")
    if not 0.0 < sun_elevation_deg <= 90.0:
        raise ValueError(f"sun_elevation_deg must be in (0, 90], got {sun_elevation_deg}")
    if not math.isfinite(sun_azimuth_deg):
        raise ValueError(f"sun_azimuth_deg must be finite, got {sun_azimuth_deg}")
    rows, cols = h.shape
    if sun_elevation_deg >= 89.9 or float(h.max() - h.min()) < 1e-6:
        return np.ones((rows, cols), dtype=np.float32)

    decay_m = gsd_m * math.tan(math.radians(sun_elevation_deg))  # drop of the ray per pixel
    az = math.radians(sun_azimuth_deg)
    cos_a, sin_a = math.cos(az), math.sin(az)
    # Rotation taking raster (col, row) to a frame whose -row axis points at the sun,
    # i.e. sun direction (cos a, -sin a) -> (0, -1). Even margins keep 90 deg steps exact.
    width_px = math.ceil(cols * abs(sin_a) + rows * abs(cos_a) - 1e-6) + 2
    height_px = math.ceil(cols * abs(cos_a) + rows * abs(sin_a) - 1e-6) + 2
    src_c = ((cols - 1) / 2.0, (rows - 1) / 2.0)
    dst_c = ((width_px - 1) / 2.0, (height_px - 1) / 2.0)
    rot = np.array([[sin_a, cos_a], [-cos_a, sin_a]])
    t = np.array(dst_c) - rot @ np.array(src_c)
    col_to_rot = np.hstack([rot, t[:, None]])

    h_rot = cv2.warpAffine(
        h,
        col_to_rot,
        (width_px, height_px),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    s_rot = np.empty_like(h_rot)
    s_rot[0] = h_rot[0] - decay_m
    for r in range(1, height_px):  # one vectorised step per row, O(H W) in total
        np.maximum(s_rot[r - 1], h_rot[r - 1], out=s_rot[r])
        s_rot[r] -= decay_m
    s = cv2.warpAffine(
        s_rot,
        col_to_rot,
        (cols, rows),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    margin = (h - np.asarray(s, dtype=np.float32)) / np.float32(decay_m)  # 1 on flat ground
    lit = np.clip(margin + np.float32(0.5), 0.0, 1.0)
    return lit.astype(np.float32, copy=False)


def white_balance_gains(color_temperature_k: float) -> npt.NDArray[np.float32]:
    """Per-channel RGB gains (linear light) that tint a 6500 K image to another temperature.

    Gains are ratios of Planck's law at one wavelength per channel (610, 550, 465 nm),
    relative to green and to 6500 K, raised to `_WB_STRENGTH` (the camera's auto white
    balance removes the rest) and scaled to keep Rec.709 luminance. Warm (low) temperatures
    give more red and less blue.

    Args:
        color_temperature_k: Colour temperature of the light [K].

    Returns:
        Gains in R, G, B order, shape (3,).
    """

    def planck_rel(temp_k: float) -> npt.NDArray[np.float64]:
        lam = np.array(_WB_WAVELENGTHS_M)
        radiance = lam**-5 / np.expm1(_PLANCK_C2_MK / (lam * temp_k))
        return np.asarray(radiance / radiance[1], dtype=np.float64)

    gains = (planck_rel(color_temperature_k) / planck_rel(_REFERENCE_TEMPERATURE_K)) ** (
        _WB_STRENGTH
    )
    gains /= float(np.dot([0.2126, 0.7152, 0.0722], gains))
    return gains.astype(np.float32)


def relight(
    rgb: npt.NDArray[np.uint8],
    lighting: Lighting,
    height_m: npt.NDArray[np.float32] | None = None,
    gsd_m: float = 0.15,
) -> npt.NDArray[np.uint8]:
    """Apply scene lighting to an RGB orthophoto window.

    In linear light (display value ** 2.2): multiply by ambient + (1 - ambient) * lit from
    `shadow_mask` (all lit without heights), by the white-balance gains of the colour
    temperature and by the exposure. Back in display space v in [0, 1]: v ** gamma, then
    0.5 + contrast (v - 0.5), clipped and rounded.

    Args:
        rgb: North-up orthophoto window, RGB order.
        lighting: The scene lighting.
        height_m: Height above ground per pixel [m], or None for flat ground (no shadows).
        gsd_m: Ground sample distance [m/px].

    Returns:
        The relit window, same shape and dtype.

    Raises:
        ValueError: If the shapes or dtypes are wrong.

    Shape:
        - rgb: (H, W, 3), uint8.
        - height_m: (H, W), float.
        - Output: (H, W, 3), uint8.
    """
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    to_linear = (np.arange(256, dtype=np.float32) / np.float32(255.0)) ** np.float32(_DISPLAY_GAMMA)
    lin = to_linear[rgb]
    if height_m is not None:
        if height_m.shape != rgb.shape[:2]:
            raise ValueError(f"height_m shape {height_m.shape} != rgb shape {rgb.shape[:2]}")
        lit = shadow_mask(height_m, gsd_m, lighting.sun_azimuth_deg, lighting.sun_elevation_deg)
        lin *= (lighting.ambient + (1.0 - lighting.ambient) * lit)[:, :, None]
    lin *= white_balance_gains(lighting.color_temperature_k) * np.float32(lighting.exposure)
    np.clip(lin, 0.0, 1.0, out=lin)
    # display value ** gamma in one power: (lin ** (1 / 2.2)) ** gamma
    v = np.asarray(cv2.pow(lin, lighting.gamma / _DISPLAY_GAMMA), dtype=np.float32)
    v = np.float32(0.5) + np.float32(lighting.contrast) * (v - np.float32(0.5))
    return np.asarray(np.clip(np.rint(v * 255.0), 0, 255), dtype=np.uint8)


@dataclass(frozen=True, slots=True)
class SensorEffects:
    """Camera sensor and encoding effects on a greyscale view.

    Noise model (Gaussian approximation of Poisson + read noise): a pixel of clean value
    v [DN] gets zero-mean noise of std sqrt(noise_shot_gain * v + noise_read_dn ** 2) [DN].
    """

    noise_read_dn: float = 1.5
    """Read noise standard deviation [DN, 0-255 scale]."""
    noise_shot_gain: float = 0.03
    """Shot noise variance per unit signal: var_shot = noise_shot_gain * v [DN]."""
    blur_sigma_px: float = 0.6
    """Gaussian blur standard deviation, 0 = off [px]."""
    vignetting: float = 0.25
    """Relative fall-off at the image corners, in [0, 1), 0 = off (cos^4 law) [-]."""
    jpeg_quality: int | None = 85
    """JPEG quality of the encode/decode round trip in [1, 100], None = no JPEG [-]."""

    def __post_init__(self) -> None:
        """Check that every field is in its range."""
        for name in ("noise_read_dn", "noise_shot_gain", "blur_sigma_px"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if not 0.0 <= self.vignetting < 1.0:
            raise ValueError(f"vignetting must be in [0, 1), got {self.vignetting!r}")
        q = self.jpeg_quality
        if q is not None and (isinstance(q, bool) or not isinstance(q, int) or not 1 <= q <= 100):
            raise ValueError(f"jpeg_quality must be None or an int in [1, 100], got {q!r}")

    def noise_sigma_dn(self, value_dn: float) -> float:
        """Noise standard deviation of the model at a clean pixel value [DN]."""
        return math.sqrt(self.noise_shot_gain * max(value_dn, 0.0) + self.noise_read_dn**2)


def no_effects() -> SensorEffects:
    """Return sensor effects that are all off (`apply_sensor` returns the view unchanged)."""
    return SensorEffects(0.0, 0.0, 0.0, 0.0, None)


def sensor_preset(condition: str) -> SensorEffects:
    """Sensor effects for a lighting condition.

    Noise grows as the scene gets darker: the camera raises its gain by 1 / exposure of
    the condition's `Lighting`, which scales read noise by 1 / exposure and the shot-noise
    variance per DN by 1 / exposure. Other fields keep their defaults.

    Raises:
        ValueError: If `condition` is not one of `CONDITIONS`.
    """
    gain = 1.0 / condition_lighting(condition).exposure
    base = SensorEffects()
    return SensorEffects(
        noise_read_dn=base.noise_read_dn * gain,
        noise_shot_gain=base.noise_shot_gain * gain,
        blur_sigma_px=base.blur_sigma_px,
        vignetting=base.vignetting,
        jpeg_quality=base.jpeg_quality,
    )


def vignetting_gain(shape: tuple[int, int], vignetting: float) -> npt.NDArray[np.float32]:
    """Cos^4 fall-off 1 / (1 + (r / f) ** 2) ** 2 with f chosen so the corners get 1 - vignetting.

    Args:
        shape: Image shape (H, W) [px].
        vignetting: Relative fall-off at the corners, in [0, 1).

    Returns:
        Gain per pixel, 1 at the centre, shape (H, W).
    """
    rows, cols = shape
    y = np.arange(rows, dtype=np.float32) - np.float32((rows - 1) / 2.0)
    x = np.arange(cols, dtype=np.float32) - np.float32((cols - 1) / 2.0)
    r2 = y[:, None] ** 2 + x[None, :] ** 2
    r2_corner = max(float(r2.max()), 1e-12)
    if vignetting <= 0.0:
        return np.ones(shape, dtype=np.float32)
    # cos^4(theta_c) = 1 - v  =>  tan^2(theta_c) = 1 / sqrt(1 - v) - 1 = r_c^2 / f^2
    f2 = r2_corner / (1.0 / math.sqrt(1.0 - vignetting) - 1.0)
    return np.asarray(1.0 / (1.0 + r2 / np.float32(f2)) ** 2, dtype=np.float32)


def apply_sensor(
    view: npt.NDArray[np.uint8], effects: SensorEffects, rng: np.random.Generator
) -> npt.NDArray[np.uint8]:
    """Apply sensor effects to a greyscale camera view.

    In order: vignetting, Gaussian blur, shot + read noise (see `SensorEffects`), rounding
    to uint8, JPEG encode/decode.

    Args:
        view: Greyscale camera view [DN].
        effects: The effects to apply.
        rng: Source of the noise; the only randomness in this module.

    Returns:
        The degraded view.

    Raises:
        ValueError: If `view` is not a 2-D uint8 image.

    Shape:
        - view: (H, W), uint8.
        - Output: (H, W), uint8.
    """
    if view.dtype != np.uint8 or view.ndim != 2:
        raise ValueError(f"view must be uint8 (H, W), got {view.dtype} {view.shape}")
    img = view.astype(np.float32)
    if effects.vignetting > 0.0:
        img *= vignetting_gain((view.shape[0], view.shape[1]), effects.vignetting)
    if effects.blur_sigma_px > 0.0:
        img = np.asarray(
            cv2.GaussianBlur(img, (0, 0), effects.blur_sigma_px, borderType=cv2.BORDER_REFLECT),
            dtype=np.float32,
        )
    if effects.noise_read_dn > 0.0 or effects.noise_shot_gain > 0.0:
        var = effects.noise_shot_gain * np.maximum(img, 0.0) + effects.noise_read_dn**2
        img += np.sqrt(var) * rng.standard_normal(img.shape, dtype=np.float32)
    out = np.asarray(np.clip(np.rint(img), 0, 255), dtype=np.uint8)
    if effects.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, effects.jpeg_quality])
        if not ok:
            raise RuntimeError("cv2.imencode failed to encode a JPEG")
        out = np.asarray(cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE), dtype=np.uint8)
    logger.debug("apply_sensor %s on %s view", effects, view.shape)
    return out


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
