"""A flight's own camera (any calibrated lens and mount) and its warp into the map's camera.

The live camera is what `cam0/sensor.yaml` says (EuRoC/Kalibr keys): pinhole intrinsics
[fu, fv, cu, cv], a distortion model ("radial-tangential": k1, k2, p1, p2[, k3];
"equidistant": fisheye k1..k4; "none"), any resolution, and `T_BS` (body_T_cam) for the
mount. A gimballed camera keeps the body's level frame (the gimbal cancels roll and
pitch); a fixed one tilts with the airframe.

`ReferenceWarp` gives, for every pixel of the map's reference camera (`NadirCamera`: level,
nadir, image up along body forward), the live pixel that sees the same ground point,
so that one `cv2.remap` undistorts, levels and rescales a live image into the view the
reference camera would have taken from the same position and heading. Frames are those
of `geonav.imaging.camera`: world ENU, body FLU, cam RDF; the ground is the plane z = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from geonav.imaging.camera import BODY_R_CAM, NadirCamera, rot_zyx

FloatArray = npt.NDArray[np.float64]
Maps = npt.NDArray[np.float32]

DISTORTION_MODELS = {"none": (0,), "radial-tangential": (4, 5), "equidistant": (4,)}
"""Distortion model names (EuRoC/Kalibr) and the coefficient counts each takes."""
MOUNTS = ("gimbal", "fixed")
"""A gimballed camera stays level; a fixed one tilts with the body."""
NEWTON_STEPS = 10


def _nadir_body_T_cam() -> FloatArray:
    t = np.eye(4)
    t[:3, :3] = BODY_R_CAM
    return t


@dataclass(frozen=True)
class LiveCamera:
    """A calibrated camera on the vehicle.

    Raises:
        ValueError: A size, intrinsic, model or coefficient count that cannot be.
    """

    width_px: int
    """Image width [px]."""
    height_px: int
    """Image height [px]."""
    intrinsics: tuple[float, float, float, float]
    """fu, fv, cu, cv [px] (pixel centres at integers)."""
    distortion_model: str = "none"
    """One of `DISTORTION_MODELS`."""
    distortion_coefficients: tuple[float, ...] = ()
    """The model's coefficients, in Kalibr's order."""
    body_T_cam: FloatArray = field(default_factory=_nadir_body_T_cam)
    """The camera's pose in the body frame (EuRoC T_BS), 4x4; default nadir, image up
    along body forward."""
    mount: str = "gimbal"
    """One of `MOUNTS`."""

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        fu, fv, _, _ = (float(v) for v in self.intrinsics)
        if not (fu > 0 and fv > 0 and all(math.isfinite(float(v)) for v in self.intrinsics)):
            raise ValueError(f"intrinsics must be finite with fu, fv > 0, got {self.intrinsics}")
        counts = DISTORTION_MODELS.get(self.distortion_model)
        if counts is None:
            raise ValueError(
                f"distortion_model must be one of {sorted(DISTORTION_MODELS)}, "
                f"got {self.distortion_model!r}"
            )
        n = len(self.distortion_coefficients)
        if n not in counts and not (self.distortion_model != "none" and n == 0):
            raise ValueError(
                f"{self.distortion_model} takes {' or '.join(map(str, counts))} coefficients, "
                f"got {n}"
            )
        if self.mount not in MOUNTS:
            raise ValueError(f"mount must be one of {MOUNTS}, got {self.mount!r}")
        t = np.asarray(self.body_T_cam, dtype=np.float64)
        r = t[:3, :3] if t.shape == (4, 4) else None
        if r is None or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError("body_T_cam must be a 4x4 rigid transform")
        object.__setattr__(self, "body_T_cam", t)

    @property
    def K(self) -> FloatArray:
        """Intrinsic matrix, 3x3."""
        fu, fv, cu, cv = (float(v) for v in self.intrinsics)
        return np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])

    @property
    def _coefficients(self) -> FloatArray:
        d = np.zeros(4 if self.distortion_model == "equidistant" else 5)
        c = np.asarray(self.distortion_coefficients, dtype=np.float64)
        d[: len(c)] = c
        return d

    def project(self, cam_xyz: npt.ArrayLike) -> FloatArray:
        """Pixels (N, 2) of points (N, 3) in the camera frame (z > 0 in front).

        OpenCV's models (`cv2.projectPoints`, `cv2.fisheye.projectPoints`) without their
        Jacobians, which cost 30 times the projection.
        """
        p = np.asarray(cam_xyz, dtype=np.float64).reshape(-1, 3)
        fu, fv, cu, cv = (float(v) for v in self.intrinsics)
        if self.distortion_model == "equidistant":
            rho = np.hypot(p[:, 0], p[:, 1])
            theta = np.arctan2(rho, p[:, 2])
            k1, k2, k3, k4 = self._coefficients
            t2 = theta * theta
            theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
            scale = np.where(rho > 1e-12, theta_d / np.where(rho > 1e-12, rho, 1.0), 1.0 / p[:, 2])
            return np.column_stack([fu * p[:, 0] * scale + cu, fv * p[:, 1] * scale + cv])
        x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        k1, k2, p1, p2, k3 = self._coefficients
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.column_stack([fu * xd + cu, fv * yd + cv])

    def rays(self, px: npt.ArrayLike) -> FloatArray:
        """Unit viewing directions (N, 3) in the camera frame of pixels (N, 2).

        Newton's method on the lens model (OpenCV's fixed-point undistortion stops pixels
        off near the corners of a strongly distorted lens); a fisheye pixel more than
        90 deg off the axis gets a ray with z <= 0.
        """
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        fu, fv, cu, cv = (float(v) for v in self.intrinsics)
        if self.distortion_model == "equidistant":
            mx, my = (p[:, 0] - cu) / fu, (p[:, 1] - cv) / fv
            theta_d, phi = np.hypot(mx, my), np.arctan2(my, mx)
            k1, k2, k3, k4 = self._coefficients
            theta = theta_d.copy()
            for _ in range(NEWTON_STEPS):
                t2 = theta * theta
                g = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
                dg = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
                theta = theta - g / dg
            st = np.sin(theta)
            return np.column_stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)])
        md = np.column_stack([(p[:, 0] - cu) / fu, (p[:, 1] - cv) / fv])
        xy = md.copy()
        k1, k2, p1, p2, k3 = self._coefficients
        for _ in range(2 * NEWTON_STEPS):  # Newton on the distortion, from the distorted point
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dr = k1 + r2 * (2 * k2 + r2 * 3 * k3)  # d radial / d r2
            fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - md[:, 0]
            fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - md[:, 1]
            a = radial + 2 * x * x * dr + 2 * p1 * y + 6 * p2 * x
            b = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
            d = radial + 2 * y * y * dr + 6 * p1 * y + 2 * p2 * x
            det = a * d - b * b
            det = np.where(np.abs(det) > 1e-12, det, np.inf)  # a fold: leave the point
            xy = xy - np.column_stack([(d * fx - b * fy) / det, (a * fy - b * fx) / det])
        rays = np.column_stack([xy, np.ones(len(xy))])
        out: FloatArray = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        return out

    def world_T_cam(
        self, world_t_body: npt.ArrayLike, yaw: float, pitch: float = 0.0, roll: float = 0.0
    ) -> FloatArray:
        """The camera's pose in the world (4x4) for a body pose; a gimbal drops roll, pitch."""
        if self.mount == "gimbal":
            pitch = roll = 0.0
        world_T_body = np.eye(4)
        world_T_body[:3, :3] = rot_zyx(yaw, pitch, roll)
        world_T_body[:3, 3] = np.asarray(world_t_body, dtype=np.float64)
        out: FloatArray = world_T_body @ self.body_T_cam
        return out


class ReferenceWarp:
    """The `cv2.remap` maps from one live camera into one reference camera, per pose.

    The maps are computed at nodes `step_px` apart (and on the last row and column) and
    interpolated bilinearly in between (two small matrix products): the lens and the ground-plane
    homography are smooth, so 4 px nodes stay within 0.05 px of the per-pixel maps on the
    test lenses (`tests/geonav/imaging/test_live_camera.py`) at a small part of their cost.
    The last maps are kept: a gimbal's depend on the altitude only. A live image finer than
    the reference camera (in focal length) is first halved by `cv2.pyrDown`
    `prefilter_levels` times (the power of two nearest the ratio), so that the bilinear
    remap does not alias (`cv2.INTER_AREA` to the exact ratio cost 4.5 ms on 1280 x 720).
    """

    def __init__(
        self, live: LiveCamera, ref: NadirCamera, step_px: int = 4, max_uncovered: float = 0.0
    ) -> None:
        if step_px < 1:
            raise ValueError(f"step_px must be >= 1, got {step_px!r}")
        if ref.width_px < 2 or ref.height_px < 2:
            raise ValueError(f"the reference camera must be 2x2 px or more, got {ref}")
        self.live, self.ref = live, ref
        self.max_uncovered = float(max_uncovered)
        """Share of the reference view the live image may leave uncovered (filled with the
        image's mean) before a pose is refused [-]."""
        nodes_u = _nodes(ref.width_px, step_px)
        nodes_v = _nodes(ref.height_px, step_px)
        u, v = np.meshgrid(nodes_u, nodes_v)
        # Ground of each node per metre of altitude, in the body's level frame.
        self._ground_1m = ref.ground_of_px(np.column_stack([u.ravel(), v.ravel()]), [0, 0, 1], 0)
        self._shape = (len(nodes_v), len(nodes_u))
        self._w_u = _linear_weights(ref.width_px, nodes_u).T.copy()  # (nodes, W)
        self._w_v = _linear_weights(ref.height_px, nodes_v)  # (H, nodes)
        self._last: tuple[tuple[float, ...], tuple[Maps, Maps]] | None = None
        # The live image halved (`cv2.pyrDown`) to about the reference's resolution before
        # the remap (a bilinear remap that skips pixels aliases): the nearest power of two.
        ratio = float(live.intrinsics[0]) / ref.fx_px
        self.prefilter_levels = max(0, round(math.log2(max(ratio, 1e-9))))
        """How many times the live image is halved before the remap."""
        self._scaled: tuple[tuple[float, ...], tuple[Maps, Maps]] | None = None

    def maps(
        self,
        altitude_m: float,
        pitch: float = 0.0,
        roll: float = 0.0,
        offset_m: tuple[float, float] = (0.0, 0.0),
    ) -> tuple[Maps, Maps]:
        """map_x, map_y (H, W) float32 into the live image, for the body's altitude and tilt.

        Both views from the body at `altitude_m` above the ground with the same heading;
        the live camera under the body's `pitch` and `roll` (a gimbal's: none). `offset_m`
        moves the reference view's ground by (forward, left) metres in the level body
        frame: the view of a reference camera that far from the body's nadir.

        Raises:
            ValueError: The live camera does not see all of the reference view's ground
                (its footprint is too small at this altitude, or the tilt turns it away).
        """
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise ValueError(f"altitude_m must be > 0, got {altitude_m!r}")
        live, ref = self.live, self.ref
        if live.mount == "gimbal":
            pitch = roll = 0.0
        key = (float(altitude_m), float(pitch), float(roll), float(offset_m[0]), float(offset_m[1]))
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        body = np.array([0.0, 0.0, altitude_m])
        cam_T_world = np.linalg.inv(live.world_T_cam(body, 0.0, pitch, roll))
        r, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
        ground = altitude_m * self._ground_1m + np.asarray(offset_m, dtype=np.float64)
        cam = ground @ r[:, :2].T + t
        if np.any(cam[:, 2] <= 1e-6 * altitude_m):
            raise ValueError(
                f"the live camera ({live.width_px}x{live.height_px}) looks away from part of "
                f"the reference view's ground ({ref.width_px}x{ref.height_px}, "
                f"{ref.hfov_deg:g} deg) at {altitude_m:g} m"
            )
        px = live.project(cam)
        inside = (
            (px[:, 0] >= -0.5)
            & (px[:, 0] <= live.width_px - 0.5)
            & (px[:, 1] >= -0.5)
            & (px[:, 1] <= live.height_px - 0.5)
        )
        if 1.0 - inside.mean() > self.max_uncovered:
            raise ValueError(
                f"the live camera ({live.width_px}x{live.height_px}) does not cover the "
                f"reference view ({ref.width_px}x{ref.height_px}, {ref.hfov_deg:g} deg) at "
                f"{altitude_m:g} m: {100.0 * (1.0 - inside.mean()):.1f}% of its nodes fall "
                "outside the live image"
            )
        nodes = px.astype(np.float32)
        map_x, map_y = (self._w_v @ nodes[:, c].reshape(self._shape) @ self._w_u for c in (0, 1))
        maps = (map_x, map_y)
        self._last = (key, maps)
        return maps

    def __call__(
        self,
        image: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
        altitude_m: float,
        pitch: float = 0.0,
        roll: float = 0.0,
        offset_m: tuple[float, float] = (0.0, 0.0),
    ) -> npt.NDArray[np.uint8] | npt.NDArray[np.float32]:
        """A live image as the reference camera would have seen the same ground (one remap).

        `offset_m` as in `maps`.
        """
        live = self.live
        if image.shape[:2] != (live.height_px, live.width_px):
            raise ValueError(
                f"image is {image.shape[1]}x{image.shape[0]}, the live camera "
                f"{live.width_px}x{live.height_px}"
            )
        map_x, map_y = self.maps(altitude_m, pitch, roll, offset_m)
        n = self.prefilter_levels
        if n > 0:
            key = self._last[0] if self._last is not None else None
            if self._scaled is None or self._scaled[0] != key:
                # pyrDown keeps pixel 2i at i: a live coordinate halves per level
                self._scaled = (key, (map_x / 2**n, map_y / 2**n))  # type: ignore[assignment]
            map_x, map_y = self._scaled[1]  # type: ignore[index]
            for _ in range(n):
                image = cv2.pyrDown(image)  # type: ignore[assignment]
        if self.max_uncovered > 0.0:
            fill = float(np.mean(image))
            out = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=fill)  # fmt: skip
        else:
            out = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out  # type: ignore[return-value]


def _linear_weights(n: int, nodes: FloatArray) -> npt.NDArray[np.float32]:
    """(n, len(nodes)): row i interpolates linearly between the two nodes around pixel i."""
    pos = np.interp(np.arange(n), nodes, np.arange(len(nodes), dtype=np.float64))
    lo = np.minimum(np.floor(pos).astype(np.intp), len(nodes) - 2)
    w = np.zeros((n, len(nodes)), np.float32)
    w[np.arange(n), lo] = 1.0 - (pos - lo)
    w[np.arange(n), lo + 1] += pos - lo
    return w


def _nodes(n: int, step: int) -> FloatArray:
    """0, step, 2 step, ... and n - 1."""
    nodes = np.arange(0, n - 1, step, dtype=np.float64)
    return np.append(nodes, n - 1.0)
