"""Rendering nadir views from an orthophoto: one perspective warp per view.

The orthophoto is read in chunks (a fixed tiling with an apron wide enough to
hold any level view whose centre falls in the chunk), converted to greyscale
(after relighting, for live views under a condition) and resampled once per
chunk with area averaging to the view's ground resolution when the map is
finer than the view. A view is then a single bilinear `cv2.warpPerspective`
from that chunk. The warp matrix comes from the exact pixel <-> CRS <-> ENU
chain evaluated at the four image corners, so a view in any CRS is exact to
the accuracy of the affine approximation over one footprint (sub-millimetre).
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from geonav.errors import InputError
from geonav.files import write_png
from geonav.geo.ortho import Orthophoto, PxWindow
from geonav.imaging.camera import NadirCamera
from geonav.imaging.lighting import Lighting, condition_lighting, relight
from geonav.imaging.sensor import apply_sensor, sensor_preset

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
U8Array = npt.NDArray[np.uint8]

_MAX_SHADOW_MARGIN_PX = 600


@dataclass(slots=True)
class _Level:
    """A chunk of the orthophoto, greyscale, resampled to the view resolution."""

    window: PxWindow
    level_A_px: FloatArray  # 3x3, raster pixel -> level pixel
    gray: U8Array
    valid: U8Array | None  # 255 = valid; None when every pixel is valid
    invalid_sat: npt.NDArray[np.int32] | None  # summed-area table of invalid level pixels

    def all_valid_in(self, box_px: tuple[int, int, int, int]) -> bool:
        """True when a raster-pixel box (col0, row0, col1, row1) holds no invalid level pixel."""
        if self.invalid_sat is None:
            return True
        a = self.level_A_px
        h, w = self.invalid_sat.shape[0] - 1, self.invalid_sat.shape[1] - 1
        x0 = max(math.floor(box_px[0] * a[0, 0] + a[0, 2]) - 1, 0)
        y0 = max(math.floor(box_px[1] * a[1, 1] + a[1, 2]) - 1, 0)
        x1 = min(math.ceil(box_px[2] * a[0, 0] + a[0, 2]) + 2, w)
        y1 = min(math.ceil(box_px[3] * a[1, 1] + a[1, 2]) + 2, h)
        if x1 <= x0 or y1 <= y0:
            return False
        s = self.invalid_sat
        return int(s[y1, x1] - s[y0, x1] - s[y1, x0] + s[y0, x0]) == 0


class Renderer:
    """Renders greyscale nadir views of an orthophoto.

    Args:
        ortho: The orthophoto to render from.
        camera: The camera model.
        altitude_m: Nominal altitude above ground [m]; sets the resampling level.
        lighting: Relight the orthophoto under this condition (live views); None renders
            the orthophoto as it is (reference views).
        chunk_px: Side of the chunks the raster is cached in [raster px].
        cache_chunks: How many chunks stay in memory.
    """

    def __init__(
        self,
        ortho: Orthophoto,
        camera: NadirCamera | None = None,
        altitude_m: float = 40.0,
        lighting: Lighting | None = None,
        chunk_px: int = 1024,
        cache_chunks: int = 6,
    ) -> None:
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise ValueError(f"altitude_m must be positive and finite, got {altitude_m=}")
        self.ortho = ortho
        self.camera = camera or NadirCamera()
        self.altitude_m = altitude_m
        self.lighting = lighting
        self.scale = min(1.0, ortho.gsd_m / self.camera.gsd_m(altitude_m))
        w_m, h_m = self.camera.footprint_m(altitude_m)
        self.apron_px = math.ceil(math.hypot(w_m, h_m) / 2 / ortho.gsd_m) + 8
        self.chunk_px = chunk_px
        self._cache: OrderedDict[tuple[int, int, int, int], _Level] = OrderedDict()
        self._cache_chunks = cache_chunks

    # -- public API ---------------------------------------------------------------------------

    def render(
        self,
        world_xyyaw: npt.ArrayLike,
        altitude_m: float | None = None,
        pitch: float = 0.0,
        roll: float = 0.0,
    ) -> U8Array:
        """Render one view.

        Args:
            world_xyyaw: Pose (x, y, yaw) of the body in the world frame [m, m, rad].
            altitude_m: Altitude above ground [m]; default the renderer's.
            pitch: Body pitch [rad].
            roll: Body roll [rad].

        Returns:
            uint8 (H, W) greyscale view; pixels outside the orthophoto's valid area are 0.
        """
        return self.render_masked(world_xyyaw, altitude_m, pitch, roll)[0]

    def render_masked(
        self,
        world_xyyaw: npt.ArrayLike,
        altitude_m: float | None = None,
        pitch: float = 0.0,
        roll: float = 0.0,
    ) -> tuple[U8Array, npt.NDArray[np.bool_]]:
        """Render one view and say which of its pixels saw valid orthophoto data."""
        pose = np.atleast_2d(np.asarray(world_xyyaw, dtype=np.float64))
        if pitch == 0.0 and roll == 0.0:
            H, corners = self._level_homographies(pose, altitude_m)
        else:
            H = self._map_px_H_views(pose, altitude_m, pitch, roll)
            corners = np.stack([_apply(h, self.camera.corners_px()) for h in H])
        return self._warp(H[0], corners[0])

    def render_batch(
        self,
        world_xyyaw: npt.ArrayLike,
        altitude_m: float | None = None,
        out: U8Array | None = None,
        progress: bool = False,
        desc: str = "render",
        batch: int = 1024,
    ) -> U8Array:
        """Render many level views.

        Args:
            world_xyyaw: Poses, (N, 3) [m, m, rad]. Nearby poses in sequence render fastest.
            altitude_m: Altitude above ground [m]; default the renderer's.
            out: Optional (N, H, W) uint8 array to fill (for example a memory map).
            progress: Show a progress bar.
            desc: Progress bar label.
            batch: Poses whose homographies are computed together.

        Returns:
            uint8 (N, H, W) views.
        """
        poses = np.atleast_2d(np.asarray(world_xyyaw, dtype=np.float64))
        n = len(poses)
        cam = self.camera
        shape = (n, cam.height_px, cam.width_px)
        if out is None:
            out = np.empty(shape, dtype=np.uint8)
        elif out.shape != shape:
            raise ValueError(f"out has shape {out.shape}, expected {shape}")
        with tqdm(total=n, desc=desc, unit="view", disable=not progress, leave=False) as bar:
            for start in range(0, n, batch):
                hs, corners = self._level_homographies(poses[start : start + batch], altitude_m)
                for k in range(len(hs)):
                    out[start + k] = self._warp(hs[k], corners[k])[0]
                bar.update(len(hs))
        return out

    # -- internals ----------------------------------------------------------------------------

    def _check_poses(self, poses: FloatArray) -> None:
        if poses.ndim != 2 or poses.shape[1] != 3 or not np.all(np.isfinite(poses)):
            raise ValueError(f"poses must be finite (N, 3) x, y, yaw, got shape {poses.shape}")

    def _level_homographies(
        self, poses: FloatArray, altitude_m: float | None
    ) -> tuple[FloatArray, FloatArray]:
        """Raster-from-view affine maps of level views (N, 3, 3) and raster corners (N, 4, 2).

        A level view of a plane is affine; the CRS chain is affine to well under a
        millimetre across one footprint, so a least-squares affine through the four
        exactly transformed corners is exact for all purposes.
        """
        self._check_poses(poses)
        alt = self.altitude_m if altitude_m is None else altitude_m
        if not (math.isfinite(alt) and alt > 0):
            raise ValueError(f"altitude_m must be positive and finite, got {alt}")
        ground = self.camera.footprint_world(poses, alt)  # (N, 4, 2)
        px = self.ortho.georef.px_from_world(ground.reshape(-1, 2)).reshape(len(poses), 4, 2)
        view = np.column_stack([self.camera.corners_px(), np.ones(4)])  # (4, 3)
        affine = np.einsum("ij,njk->nki", np.linalg.pinv(view), px)  # (N, 2, 3)
        H = np.zeros((len(poses), 3, 3))
        H[:, :2] = affine
        H[:, 2, 2] = 1.0
        return H, px

    def _map_px_H_views(
        self, poses: FloatArray, altitude_m: float | None, pitch: float, roll: float
    ) -> FloatArray:
        """Raster-pixel-from-view-pixel homographies for tilted views, (N, 3, 3)."""
        self._check_poses(poses)
        alt = self.altitude_m if altitude_m is None else altitude_m
        cam = self.camera
        corners = cam.corners_px().astype(np.float32)
        ground = np.concatenate(
            [cam.ground_of_px(corners, (p[0], p[1], alt), p[2], pitch, roll) for p in poses]
        )
        px = self.ortho.georef.px_from_world(ground).reshape(len(poses), 4, 2)
        return np.stack(
            [cv2.getPerspectiveTransform(corners, q.astype(np.float32)) for q in px]
        ).astype(np.float64)

    def _warp(
        self, map_px_H_view: FloatArray, corners_px: FloatArray
    ) -> tuple[U8Array, npt.NDArray[np.bool_]]:
        cam = self.camera
        level, box = self._level_for(corners_px)
        M = level.level_A_px @ map_px_H_view
        size = (cam.width_px, cam.height_px)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        affine = M[2, 0] == 0.0 and M[2, 1] == 0.0
        view: U8Array
        if affine:
            view = cv2.warpAffine(level.gray, M[:2], size, flags=flags, borderValue=0)  # type: ignore[assignment]
        else:
            view = cv2.warpPerspective(level.gray, M, size, flags=flags, borderValue=0)  # type: ignore[assignment]
        if level.valid is None or level.all_valid_in(box):
            return view, np.ones(view.shape, dtype=bool)
        if affine:
            warped = cv2.warpAffine(level.valid, M[:2], size, flags=flags, borderValue=0)
        else:
            warped = cv2.warpPerspective(level.valid, M, size, flags=flags, borderValue=0)
        valid = warped >= 255
        view[~valid] = 0
        return view, valid

    def _level_for(self, corners_px: FloatArray) -> tuple[_Level, tuple[int, int, int, int]]:
        xs, ys = corners_px[:, 0].tolist(), corners_px[:, 1].tolist()
        lo_c, hi_c = math.floor(min(xs)) - 2, math.ceil(max(xs)) + 2
        lo_r, hi_r = math.floor(min(ys)) - 2, math.ceil(max(ys)) + 2
        c, a = self.chunk_px, self.apron_px
        col0 = ((lo_c + hi_c) // 2) // c * c - a
        row0 = ((lo_r + hi_r) // 2) // c * c - a
        key = (col0, row0, c + 2 * a, c + 2 * a)
        if not (lo_c >= col0 and lo_r >= row0 and hi_c <= col0 + key[2] and hi_r <= row0 + key[3]):
            key = (lo_c, lo_r, hi_c - lo_c, hi_r - lo_r)  # a tilted or high view: its own window
        level = self._cache.get(key)
        if level is None:
            level = self._make_level(PxWindow(*key))
            self._cache[key] = level
            if len(self._cache) > self._cache_chunks:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return level, (lo_c, lo_r, hi_c, hi_r)

    def _read_gray(self, window: PxWindow) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        if self.lighting is None:
            return self.ortho.read_gray(window)
        margin = 0
        if self.ortho.has_height:
            # Shadows reach h / tan(elevation): size the margin from the tallest caster near by.
            tan_elev = math.tan(math.radians(max(self.lighting.sun_elevation_deg, 1.0)))
            m = _MAX_SHADOW_MARGIN_PX
            near = self.ortho.read_height(_grow(window, m))
            tallest = float(near.max()) if near is not None else 0.0
            margin = min(m, math.ceil(tallest / tan_elev / self.ortho.gsd_m) + 2)
        big = _grow(window, margin)
        rgb, valid = self.ortho.read_rgb(big)
        height = self.ortho.read_height(big)
        lit = relight(rgb, self.lighting, height, self.ortho.gsd_m)
        crop = (slice(margin, margin + window.height), slice(margin, margin + window.width))
        gray = cv2.cvtColor(lit[crop], cv2.COLOR_RGB2GRAY).astype(np.float32)
        return gray, valid[crop]

    def _make_level(self, window: PxWindow) -> _Level:
        gray, valid = self._read_gray(window)
        all_valid = bool(valid.all())
        if self.scale < 1.0:
            size = (
                max(1, round(window.width * self.scale)),
                max(1, round(window.height * self.scale)),
            )
            gray = np.asarray(cv2.resize(gray, size, interpolation=cv2.INTER_AREA), np.float32)
            vmask = (
                None
                if all_valid
                else cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_AREA)
            )
        else:
            size = (window.width, window.height)
            vmask = None if all_valid else valid.astype(np.float32)
        sx, sy = size[0] / window.width, size[1] / window.height
        # level coordinate = (px - origin + 0.5) * s - 0.5, pixel centres at integers
        level_A_px = np.array(
            [
                [sx, 0.0, (0.5 - window.col0) * sx - 0.5],
                [0.0, sy, (0.5 - window.row0) * sy - 0.5],
                [0.0, 0.0, 1.0],
            ]
        )
        gray_u8 = np.clip(np.rint(gray), 0, 255).astype(np.uint8)
        valid_u8 = None if vmask is None else np.where(vmask > 0.999, 255, 0).astype(np.uint8)
        sat = None if valid_u8 is None else cv2.integral((valid_u8 == 0).astype(np.uint8))
        logger.debug("loaded chunk %s at scale %.3f", window, self.scale)
        return _Level(window, level_A_px, gray_u8, valid_u8, sat)


def _grow(window: PxWindow, margin: int) -> PxWindow:
    return PxWindow(
        window.col0 - margin,
        window.row0 - margin,
        window.width + 2 * margin,
        window.height + 2 * margin,
    )


def _apply(H: FloatArray, pts: FloatArray) -> FloatArray:
    q = pts @ H[:, :2].T + H[:, 2]
    result: FloatArray = q[:, :2] / q[:, 2:3]
    return result


def render_view(
    ortho_path: Path | str,
    at_crs: tuple[float, float],
    yaw_deg: float,
    out: Path | str,
    altitude_m: float = 40.0,
    condition: str | None = None,
    camera: NadirCamera | None = None,
    ortho_crs: str | None = None,
    seed: int = 0,
) -> Path:
    """Render one view to a PNG (what `geonav render` does).

    Args:
        ortho_path: The orthophoto.
        at_crs: Camera (x, y) in the orthophoto's own CRS units.
        yaw_deg: Heading, counter-clockwise from east in the world (ENU) frame [deg].
        out: Output PNG.
        altitude_m: Altitude above ground [m].
        condition: A lighting condition for a live view (with sensor effects), or None.
        camera: The camera model.
        ortho_crs: CRS of an orthophoto whose file carries none.
        seed: Sensor-noise seed for live views.

    Returns:
        The PNG written.
    """
    if not (math.isfinite(altitude_m) and altitude_m > 0):
        raise InputError(f"--altitude: expected a positive number of metres, got {altitude_m}")
    with Orthophoto.open(ortho_path, crs=ortho_crs) as ortho:
        world_xy = ortho.world.world_from_crs(at_crs)[0]
        lighting = condition_lighting(condition) if condition else None
        renderer = Renderer(ortho, camera, altitude_m, lighting=lighting)
        view, valid = renderer.render_masked((world_xy[0], world_xy[1], math.radians(yaw_deg)))
        if not valid.any():
            (x0, y0), (x1, y1) = ortho.georef.crs_from_px(
                [[-0.5, -0.5], [ortho.width_px - 0.5, ortho.height_px - 0.5]]
            )  # the raster's outer edges (pixel centres are at integers)
            raise InputError(
                f"--at: the view at x={at_crs[0]:.2f}, y={at_crs[1]:.2f} lies wholly off the "
                f"orthophoto {ortho_path} (expected a position within x {min(x0, x1):.2f}.."
                f"{max(x0, x1):.2f}, y {min(y0, y1):.2f}..{max(y0, y1):.2f} in its CRS, on "
                "its valid area)"
            )
    if not valid.all():
        logger.warning(
            "%.0f%% of the view has no map data (outside %s or masked)",
            100 * (1 - valid.mean()),
            ortho_path,
        )
    if condition:
        view = apply_sensor(view, sensor_preset(condition), np.random.default_rng(seed))
    return write_png(out, view)
