"""The nadir pinhole camera and its ground-plane homographies.

Frames: `world` is ENU, `body` is FLU (x forward, y left, z up), `cam` is RDF
(x right, y down, z along the optical axis). The camera looks straight down
with image "up" along body forward, so

    body_R_cam = [[0, -1, 0],
                  [-1, 0, 0],
                  [0, 0, -1]]   (columns: cam x, y, z written in body)

Pixels: u right, v down, pixel centres at integers, principal point at the
image centre ((W - 1) / 2, (H - 1) / 2). The ground is the plane z = 0 of the
world frame, and the camera flies at z = altitude above it, so view pixels and
ground points are related by a homography.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

BODY_R_CAM: FloatArray = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def rot_zyx(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> FloatArray:
    """world_R_body from yaw (about z, CCW from east), pitch (about y), roll (about x) [rad]."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


@dataclass(frozen=True, slots=True)
class NadirCamera:
    """A pinhole camera looking straight down, image up = body forward."""

    width_px: int = 320
    """Image width [px]."""
    height_px: int = 160
    """Image height [px]."""
    hfov_deg: float = 90.0
    """Horizontal field of view [deg]."""

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        if not 0.0 < self.hfov_deg < 180.0:
            raise ValueError(f"hfov_deg must be in (0, 180), got {self.hfov_deg=}")

    @property
    def fx_px(self) -> float:
        """Focal length [px] (square pixels: fy = fx)."""
        return (self.width_px / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def K(self) -> FloatArray:
        """Intrinsic matrix, 3x3."""
        f = self.fx_px
        return np.array(
            [[f, 0.0, (self.width_px - 1) / 2.0], [0.0, f, (self.height_px - 1) / 2.0], [0, 0, 1]]
        )

    def gsd_m(self, altitude_m: float) -> float:
        """Ground size of one pixel at the image centre [m]."""
        return altitude_m / self.fx_px

    def footprint_m(self, altitude_m: float) -> tuple[float, float]:
        """Ground (width along body-right, height along body-forward) of a level view [m]."""
        g = self.gsd_m(altitude_m)
        return self.width_px * g, self.height_px * g

    def corners_px(self) -> FloatArray:
        """The outer corners of the image (pixel edges), (4, 2): TL, TR, BR, BL."""
        w, h = self.width_px - 0.5, self.height_px - 0.5
        return np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]])

    def footprint_world(self, world_xyyaw: npt.ArrayLike, altitude_m: float) -> FloatArray:
        """Ground corners (TL, TR, BR, BL) of level views at poses (N, 3) -> (N, 4, 2) [m]."""
        poses = np.atleast_2d(np.asarray(world_xyyaw, dtype=np.float64))
        k = self.K
        uv = self.corners_px()
        # Level camera: body x (forward) = -(v - cy) h / f, body y (left) = -(u - cx) h / f.
        fwd = -(uv[:, 1] - k[1, 2]) * altitude_m / k[1, 1]
        left = -(uv[:, 0] - k[0, 2]) * altitude_m / k[0, 0]
        c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
        x = poses[:, 0:1] + c * fwd - s * left
        y = poses[:, 1:2] + s * fwd + c * left
        return np.stack([x, y], axis=-1)

    def view_H_ground(
        self,
        world_t_body: npt.ArrayLike,
        yaw: float,
        pitch: float = 0.0,
        roll: float = 0.0,
    ) -> FloatArray:
        """Homography from world ground points (x, y, 1) on z = 0 to view pixels (u, v, 1).

        Args:
            world_t_body: Camera position (x, y, z) in the world frame [m]; z is the
                altitude above the ground plane and must be positive.
            yaw: Heading, counter-clockwise from east [rad].
            pitch: Pitch about body y [rad].
            roll: Roll about body x [rad].
        """
        c = np.asarray(world_t_body, dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)) or c[2] <= 0:
            raise ValueError(f"world_t_body must be finite (x, y, z) with z > 0, got {c}")
        world_R_cam = rot_zyx(yaw, pitch, roll) @ BODY_R_CAM
        cam_R_world = world_R_cam.T
        t = -cam_R_world @ c
        H: FloatArray = self.K @ np.column_stack([cam_R_world[:, 0], cam_R_world[:, 1], t])
        return H / H[2, 2]

    def ground_of_px(
        self,
        px: npt.ArrayLike,
        world_t_body: npt.ArrayLike,
        yaw: float,
        pitch: float = 0.0,
        roll: float = 0.0,
    ) -> FloatArray:
        """Ground point (x, y) seen at pixels (u, v), (N, 2) -> (N, 2)."""
        H = self.view_H_ground(world_t_body, yaw, pitch, roll)
        return apply_h(np.linalg.inv(H), px)


def apply_h(H: npt.ArrayLike, points: npt.ArrayLike) -> FloatArray:
    """Apply a 3x3 homography to points, (N, 2) -> (N, 2)."""
    m = np.asarray(H, dtype=np.float64)
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    q = p @ m[:, :2].T + m[:, 2]
    result: FloatArray = q[:, :2] / q[:, 2:3]
    return result
