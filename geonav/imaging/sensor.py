"""Camera sensor effects on a greyscale view: vignetting, blur, noise, JPEG.

`apply_sensor` adds the effects of `SensorEffects` to the final greyscale camera view, in
that order: vignetting, blur, shot + read noise and a JPEG round trip. It is the only
function of the appearance stages (`geonav.imaging.lighting`, this module) that draws
random numbers, from the `numpy.random.Generator` it is given. `sensor_preset` gives each
lighting condition its camera gain's noise.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from geonav.imaging.lighting import condition_lighting

logger = logging.getLogger(__name__)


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
