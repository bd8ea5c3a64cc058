"""Views of an orthophoto through a flight's own camera (`LiveCamera`): lens, size, mount.

A view is rendered in two steps. `Renderer` renders a wide level nadir pinhole view from
the camera's centre (the body's position moved by `T_BS`'s lever arm), sized so that
every ray of the live camera that reaches the ground under up to `max_tilt_deg` of roll
and pitch lands in it, at about the live camera's focal length; one `cv2.remap` then
takes it into the live camera, through its rotation (the mount, and for a fixed mount
the body's roll and pitch) and its distortion. The two cameras share their centre, so
the remap is exact for any ground; pixels whose ray misses the ground (above the
horizon, or more than `max_off_nadir_deg` off nadir) are 0.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

from geonav.geo.ortho import Orthophoto
from geonav.imaging.camera import BODY_R_CAM, NadirCamera
from geonav.imaging.lighting import Lighting
from geonav.imaging.live_camera import LiveCamera
from geonav.imaging.render import Renderer

U8Array = npt.NDArray[np.uint8]


class LiveRenderer:
    """Renders greyscale views of an orthophoto through a live camera.

    Args:
        ortho: The orthophoto.
        live: The camera.
        altitude_m: Nominal altitude above ground [m] (the resampling level).
        lighting: Relight the orthophoto under this condition; None: as it is.
        max_tilt_deg: Largest roll or pitch a fixed mount is rendered under [deg].
        max_off_nadir_deg: Rays further off nadir are not rendered (0) [deg].

    Raises:
        ValueError: A bad angle.
    """

    def __init__(
        self,
        ortho: Orthophoto,
        live: LiveCamera,
        altitude_m: float = 40.0,
        lighting: Lighting | None = None,
        max_tilt_deg: float = 20.0,
        max_off_nadir_deg: float = 75.0,
    ) -> None:
        if not 0.0 <= max_tilt_deg < 45.0:
            raise ValueError(f"max_tilt_deg must be in [0, 45), got {max_tilt_deg!r}")
        if not 0.0 < max_off_nadir_deg < 85.0:
            raise ValueError(f"max_off_nadir_deg must be in (0, 85), got {max_off_nadir_deg!r}")
        self.live = live
        u, v = np.meshgrid(np.arange(live.width_px, dtype=np.float64), np.arange(live.height_px))
        self._rays_cam = live.rays(np.column_stack([u.ravel(), v.ravel()]))
        self._max_tan = math.tan(math.radians(max_off_nadir_deg))
        tilt = 0.0 if live.mount == "gimbal" else math.radians(max_tilt_deg)
        # The widest level extent of the rays over the tilt's corners.
        reach = np.zeros(2)
        for pitch in (-tilt, 0.0, tilt):
            for roll in (-tilt, 0.0, tilt):
                xy, ok = self._level_xy(pitch, roll)
                if ok.any():
                    reach = np.maximum(reach, np.abs(xy[ok]).max(axis=0))
        f = float(np.mean(live.intrinsics[:2]))
        width, height = (2 * math.ceil(f * r) + 2 for r in reach)
        self.virtual = NadirCamera(width, height, math.degrees(2 * math.atan(width / (2 * f))))
        """The wide level pinhole camera the views are rendered in first."""
        self.renderer = Renderer(ortho, self.virtual, altitude_m, lighting=lighting)

    def _level_xy(self, pitch: float, roll: float) -> tuple[npt.NDArray[np.float64], npt.NDArray]:
        """Each live pixel's ray in the level nadir camera's normalized image coordinates."""
        level_R_cam = self.live.world_T_cam(np.zeros(3), 0.0, pitch, roll)[:3, :3]
        nadir_R_cam = BODY_R_CAM.T @ level_R_cam  # level nadir camera: RDF, z down
        r = self._rays_cam @ nadir_R_cam.T
        z = r[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = r[:, :2] / z[:, None]
        ok = (z > 0) & (np.hypot(xy[:, 0], xy[:, 1]) <= self._max_tan)
        return xy, ok

    def render(
        self, world_xyyaw: npt.ArrayLike, altitude_m: float, pitch: float = 0.0, roll: float = 0.0
    ) -> U8Array:
        """One view from the body pose (x, y, yaw) at `altitude_m` with `pitch` and `roll`.

        A gimbal keeps the camera level whatever `pitch` and `roll` are.
        """
        return self.render_masked(world_xyyaw, altitude_m, pitch, roll)[0]

    def render_masked(
        self, world_xyyaw: npt.ArrayLike, altitude_m: float, pitch: float = 0.0, roll: float = 0.0
    ) -> tuple[U8Array, npt.NDArray[np.bool_]]:
        """`render`, and which live pixels are not off the orthophoto.

        Pixels not rendered by design (rays beyond `max_off_nadir_deg`) count as on it.
        """
        x, y, yaw = (float(v) for v in np.asarray(world_xyyaw, dtype=np.float64).ravel())
        live = self.live
        if live.mount == "gimbal":
            pitch = roll = 0.0
        # The camera centre: the body moved by the lever arm.
        centre = live.world_T_cam(np.array([x, y, altitude_m]), yaw, pitch, roll)[:3, 3]
        wide, valid = self.renderer.render_masked(
            (centre[0], centre[1], yaw), altitude_m=float(centre[2])
        )
        xy, ok = self._level_xy(pitch, roll)
        k = self.virtual.K
        shape = (live.height_px, live.width_px)
        map_x = np.where(ok, k[0, 0] * xy[:, 0] + k[0, 2], -1.0).reshape(shape).astype(np.float32)
        map_y = np.where(ok, k[1, 1] * xy[:, 1] + k[1, 2], -1.0).reshape(shape).astype(np.float32)
        view: U8Array = cv2.remap(  # type: ignore[assignment]
            wide, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        seen = cv2.remap(
            valid.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT, borderValue=0,
        )  # fmt: skip
        on_map = (seen > 0) | ~ok.reshape(shape)
        return view, on_map
