"""A live camera image into the map's camera under the graph's prediction."""

from __future__ import annotations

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


def warped_frame(
    warp: FrameWarp, image_u8: U8Array, pred: Any | None, map_altitude_m: float
) -> tuple[U8Array | None, tuple[float, float, float]]:
    """`image_u8` in the map's camera, and the (yaw, pitch, roll) [rad] it was levelled under.

    The image is None where the live view does not cover the map's. Under the prediction's
    altitude, pitch and roll; before the start-up (`pred` None), or under an altitude below
    a quarter of the map's, level at the map's altitude.
    """
    z, yaw, pitch, roll = map_altitude_m, 0.0, 0.0, 0.0
    if pred is not None:
        pose = pred[0].pose()
        z = float(pose.z()) if pose.z() > 0.25 * map_altitude_m else z
        r = pose.rotation()
        yaw, pitch, roll = float(r.yaw()), float(r.pitch()), float(r.roll())
    try:
        warped: U8Array = warp(image_u8, z, pitch, roll)
    except ValueError:
        return None, (yaw, pitch, roll)
    return warped, (yaw, pitch, roll)
