"""Scene lighting of the paper's six times of day, applied to an orthophoto window.

`relight` changes the scene lighting of an RGB orthophoto window *before* it is warped into
a camera view: cast shadows from a height layer for a given sun direction (`shadow_mask`),
then colour temperature, exposure, gamma and contrast, per `Lighting` (`LIGHTING` holds one
per entry of `CONDITIONS`). The camera's own effects on the final view are
`geonav.imaging.sensor`'s.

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
