"""Visual odometry between consecutive nadir frames: the ground's shift in the map's camera.

Two frames in the map's reference camera (level, at the body's heading and altitude: what
the navigator gives the localizer) see the same ground shifted by the body's motion. The
later one is turned by the IMU's change of heading between them, so that what is left is a
translation, which phase correlation (`phase_correlate`, Hann-windowed) finds to a
fraction of a pixel; through the camera at the predicted height it is the body's
horizontal motion in the earlier frame's level axes (forward, left). Nothing here depends
on the map's imagery: the ground is compared with itself a tenth of a second later, so
this holds across dates and over the wrong map, where no fix is taken.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from geonav.imaging.camera import NadirCamera
from geonav.nav.frame_warp import FrameWarp, levelling

U8Array = npt.NDArray[np.uint8]

VO_MIN_RESPONSE = 0.3
"""Least phase-correlation peak (`phase_correlate`'s, in [0, 1]) of a shift that is
taken [-]."""
VO_PEAK_SIGMA_PX = 2.0
"""Width of the correlation peak `phase_correlate` shapes [px]."""
VO_HIGH_PASS_SIGMA_PX = 4.0
"""Scale below which the frames' detail is correlated (`_high_pass`) [px]."""
VO_SCALE_SIGMA = 0.01
"""Relative standard deviation of a measured motion's length beside the pixel's: the height
above the ground that scales it is the prediction's [-]."""
VO_MAX_SHIFT = 0.25
"""Largest shift taken, as a share of the image's smaller side [-]."""


def phase_correlate(
    a: npt.NDArray[np.float32], b: npt.NDArray[np.float32], window: npt.NDArray[np.float32]
) -> tuple[tuple[float, float], float]:
    """The shift (u, v) [px] of `b` against `a`, and the correlation's peak in [0, 1].

    The normalised cross-power spectrum, weighted by a Gaussian of `VO_PEAK_SIGMA_PX` in
    the image plane (what the sensor's noise and JPEG's blocks put in the highest
    frequencies is left out), has a Gaussian peak about the shift: a parabola through the
    logarithms of the peak and its two neighbours along each axis finds its centre.
    """
    fa = cv2.dft(a * window, flags=cv2.DFT_COMPLEX_OUTPUT)
    fb = cv2.dft(b * window, flags=cv2.DFT_COMPLEX_OUTPUT)
    cross = cv2.mulSpectrums(fb, fa, 0, conjB=True)
    h, w = a.shape
    weight, ideal = _peak_weight(h, w)
    mag = np.sqrt(cross[..., 0] ** 2 + cross[..., 1] ** 2) + np.float32(1e-12)
    cross *= (weight / mag)[..., None]
    r = cv2.idft(cross, flags=cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE)
    iv, iu = np.unravel_index(int(np.argmax(r)), r.shape)
    v = iv + _parabola(r[(iv - 1) % h, iu], r[iv, iu], r[(iv + 1) % h, iu])
    u = iu + _parabola(r[iv, (iu - 1) % w], r[iv, iu], r[iv, (iu + 1) % w])
    peak = float(r[iv, iu] / ideal)
    return (u - w if u > w / 2 else u, v - h if v > h / 2 else v), peak


@functools.cache
def _peak_weight(h: int, w: int) -> tuple[npt.NDArray[np.float32], float]:
    """The spectral weight of `phase_correlate` (h, w) and the peak of a pure shift."""
    fv = np.fft.fftfreq(h)[:, None]
    weight = np.exp(-2.0 * (math.pi * VO_PEAK_SIGMA_PX) ** 2 * (fv**2 + np.fft.fftfreq(w) ** 2))
    return weight.astype(np.float32), float(weight.mean())


def _parabola(down: float, mid: float, up: float) -> float:
    """The offset in (-1, 1) of the vertex of the parabola through the logs of three samples."""
    lo, m, hi = (math.log(max(x, 1e-12)) for x in (down, mid, up))
    curv = lo - 2.0 * m + hi
    if curv >= 0.0:
        return 0.0
    return float(np.clip(0.5 * (lo - hi) / curv, -0.99, 0.99))


def _high_pass(image_u8: U8Array) -> npt.NDArray[np.float32]:
    """The image less its Gaussian blur at `VO_HIGH_PASS_SIGMA_PX`, over the local RMS.

    What the camera adds at the same place in every frame (vignetting, a slow shading) would
    pull the correlation peak toward no shift; only detail moves with the ground.
    """
    x = image_u8.astype(np.float32)
    d = x - cv2.GaussianBlur(x, (0, 0), VO_HIGH_PASS_SIGMA_PX)
    rms = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), 2.0 * VO_HIGH_PASS_SIGMA_PX))
    return d / (rms + np.float32(1.0))


@dataclass(frozen=True, slots=True)
class FrameMotion:
    """The body's horizontal motion between two frames, in the earlier frame's level axes."""

    forward_m: float
    """Along the earlier heading [m]."""
    left_m: float
    """To its left [m]."""
    shift_px: tuple[float, float]
    """The ground's shift in the image, (u, v) [px]."""
    response: float
    """Phase correlation's peak [-]."""


class FrameOdometry:
    """The motion between consecutive frames of one reference camera.

    Args:
        camera: The map's reference camera, which the frames are in.
    """

    def __init__(self, camera: NadirCamera) -> None:
        self.camera = camera
        h, w = camera.height_px, camera.width_px
        self._window = np.asarray(cv2.createHanningWindow((w, h), cv2.CV_32F), np.float32)
        self._centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
        self._max_shift_px = VO_MAX_SHIFT * min(w, h)
        self._cache: tuple[U8Array, npt.NDArray[np.float32]] | None = None

    def measure(
        self, earlier_u8: U8Array, later_u8: U8Array, altitude_m: float, dyaw_rad: float = 0.0
    ) -> FrameMotion | None:
        """The motion from the earlier frame to the later; None where it cannot be seen.

        Args:
            earlier_u8: The earlier frame in the camera, greyscale (H, W).
            later_u8: The later one.
            altitude_m: The body's height above the ground over the two frames [m].
            dyaw_rad: The change of heading between them, CCW (the IMU's) [rad].
        """
        cam = self.camera
        shape = (cam.height_px, cam.width_px)
        if earlier_u8.shape != shape or later_u8.shape != shape:
            raise ValueError(f"frames must be {shape}, got {earlier_u8.shape}, {later_u8.shape}")
        if not (math.isfinite(altitude_m) and altitude_m > 0 and math.isfinite(dyaw_rad)):
            return None
        cached = self._cache
        a = cached[1] if cached is not None and cached[0] is earlier_u8 else _high_pass(earlier_u8)
        b: npt.NDArray[Any] = _high_pass(later_u8)
        self._cache = (later_u8, b)  # the next call's earlier frame, usually
        if abs(dyaw_rad) > 1e-4:
            # The later view turned back to the earlier heading: a CCW turn of the body turns
            # the ground clockwise on the image (up is forward), so it is turned back CCW.
            rot = cv2.getRotationMatrix2D(tuple(self._centre), math.degrees(dyaw_rad), 1.0)
            b = cv2.warpAffine(b, rot, (cam.width_px, cam.height_px), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)  # fmt: skip
        (su, sv), response = phase_correlate(a, b, self._window)
        if not (response >= VO_MIN_RESPONSE and math.hypot(su, sv) <= self._max_shift_px):
            return None
        # The ground at the centre of the earlier view lies at centre + shift in the later.
        px = np.array([self._centre, self._centre + (su, sv)])
        g = cam.ground_of_px(px, [0.0, 0.0, altitude_m], 0.0)
        d = g[0] - g[1]
        return FrameMotion(float(d[0]), float(d[1]), (float(su), float(sv)), float(response))


@dataclass(frozen=True, slots=True)
class Odometry:
    """A keyframe's motion from the one before (`factors.planar_odometry_factor` takes it)."""

    forward_m: float
    """Along the earlier keyframe's heading [m]."""
    left_m: float
    """To its left [m]."""
    dyaw_rad: float
    """The change of heading the motion was measured under (the IMU's; not a measurement
    of it) [rad]."""
    sigma_m: float
    """Standard deviation of each of the two [m]."""


class OdometryTrack:
    """The last frame the navigator saw, and the motion from it to the next.

    Args:
        camera: The map's reference camera (the frames' camera).
        sigma_px: Standard deviation of a measured shift, per axis [px].
        warp: For a camera fixed to the body, its warp into the map's camera
            (`FrameWarp`); None for a gimbal's frames. Each frame
            is levelled under its prediction's attitude, and the solver then corrects
            that attitude: the earlier frame is levelled again under its keyframe's
            solved attitude, from which the later frame's prediction was propagated, so
            that the correction (0.1 deg is 7 cm at 40 m) is not read as motion.
    """

    def __init__(self, camera: NadirCamera, sigma_px: float, warp: FrameWarp | None = None) -> None:
        if not (math.isfinite(sigma_px) and sigma_px > 0):
            raise ValueError(f"sigma_px must be > 0, got {sigma_px!r}")
        self.odometry = FrameOdometry(camera)
        self.sigma_px = float(sigma_px)
        self.warp = warp
        self._prev: tuple[int, U8Array] | None = None

    def step(
        self,
        t_ns: int,
        image_u8: U8Array | None,
        pred: Any,
        last: Any,
        map_altitude_m: float,
        raw_u8: U8Array | None = None,
    ) -> Odometry | None:
        """The motion from the last keyframe to this frame; None where there is none.

        Args:
            t_ns: This frame's time [ns].
            image_u8: This frame in the map's camera, or None (none to compare).
            pred: The IMU's prediction at this frame (`Fuser.predict`), or None.
            last: The last solved keyframe (`Keyframe`), or None: the motion is measured
                only from the previous frame's keyframe.
            map_altitude_m: The map's altitude, where the prediction has none
                (`geonav.nav.frame_warp.levelling`) [m].
            raw_u8: With a `warp`, this frame as the camera took it (required).
        """
        prev = self._prev
        kept = image_u8 if self.warp is None else raw_u8
        self._prev = None if image_u8 is None or kept is None else (int(t_ns), kept)
        if prev is None or image_u8 is None or pred is None or last is None:
            return None
        if last.state is None or prev[0] != last.t_ns:
            return None
        z, (yaw, _, _) = levelling(pred, map_altitude_m)
        earlier = prev[1]
        if self.warp is not None:
            r = last.state.pose().rotation()
            try:
                earlier = self.warp(earlier, z, float(r.pitch()), float(r.roll()))
            except ValueError:  # its view under the solved attitude leaves the map camera's
                return None
        dyaw = math.remainder(yaw - float(last.state.pose().rotation().yaw()), math.tau)
        m = self.odometry.measure(earlier, image_u8, z, dyaw)
        if m is None:
            return None
        px_m = self.sigma_px * z / self.odometry.camera.fx_px
        sigma_m = math.hypot(px_m, VO_SCALE_SIGMA * math.hypot(m.forward_m, m.left_m))
        return Odometry(m.forward_m, m.left_m, dyaw, sigma_m)
