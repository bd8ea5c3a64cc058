"""A live camera image into the map's camera under the graph's prediction."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

U8Array = npt.NDArray[np.uint8]
FrameWarp = Callable[[U8Array, float, float, float], Any]
"""(image, altitude [m], pitch [rad], roll [rad]) -> the image in the map's camera
(`geonav.imaging.live_camera.ReferenceWarp`); raises ValueError where it cannot."""
NOT_COVERED = "live view does not cover the reference view"
"""A frame's `image` when the warp cannot fill the map's view (tilted too far)."""


def tilts_with_body(warp: FrameWarp | None) -> bool:
    """True when the warp's camera is fixed to the body (its fixes depend on the attitude)."""
    live = getattr(warp, "live", None)
    return getattr(live, "mount", "gimbal") == "fixed"


def levelling(pred: Any | None, map_altitude_m: float) -> tuple[float, tuple[float, float, float]]:
    """The altitude [m] and (yaw, pitch, roll) [rad] a frame is levelled under (`warped_frame`)."""
    if pred is None:
        return map_altitude_m, (0.0, 0.0, 0.0)
    pose = pred[0].pose()
    z = float(pose.z()) if pose.z() > 0.25 * map_altitude_m else map_altitude_m
    r = pose.rotation()
    return z, (float(r.yaw()), float(r.pitch()), float(r.roll()))


def tilt_meter(warp: FrameWarp | None, refmap: Any) -> Any | None:
    """A `geonav.imaging.tilt.TiltMeter` for a camera fixed to the body; None for a gimbal."""
    if not tilts_with_body(warp):
        return None
    from geonav.imaging.tilt import TiltMeter

    live = warp.live  # type: ignore[union-attr]
    return TiltMeter(refmap.ortho, live, float(refmap.altitude_m))


def measure_tilt(
    meter: Any, image_u8: U8Array, nf: Any, pred: Any | None, map_altitude_m: float
) -> None:
    """Set `nf.tilt_up_body` and `nf.tilt_sigma_rad` from the live `image_u8` at nf's fix.

    The orthophoto is rendered at the predicted heading; before the start-up (`pred`
    None) at the fix's own (the measured up does not depend on it, the render's
    orientation does).
    """
    if nf.fix is None or nf.levelled_ypr_rad is None:
        return
    z, _ = levelling(pred, map_altitude_m)
    ypr = nf.levelled_ypr_rad
    if pred is None and math.isfinite(nf.fix.yaw_rad):
        ypr = (float(nf.fix.yaw_rad), ypr[1], ypr[2])
    m = meter.measure(image_u8, nf.fix.world_xy, z, ypr)
    if m is not None:
        nf.tilt_up_body, nf.tilt_sigma_rad = m.body_up, m.sigma_rad


def warped_frame(
    warp: FrameWarp, image_u8: U8Array, pred: Any | None, map_altitude_m: float
) -> tuple[U8Array | None, tuple[float, float, float]]:
    """`image_u8` in the map's camera, and the (yaw, pitch, roll) [rad] it was levelled under.

    The image is None where the live view does not cover the map's. Under the prediction's
    altitude, pitch and roll; before the start-up (`pred` None), or under an altitude below
    a quarter of the map's, level at the map's altitude.
    """
    z, (yaw, pitch, roll) = levelling(pred, map_altitude_m)
    try:
        warped: U8Array = warp(image_u8, z, pitch, roll)
    except ValueError:
        return None, (yaw, pitch, roll)
    return warped, (yaw, pitch, roll)
