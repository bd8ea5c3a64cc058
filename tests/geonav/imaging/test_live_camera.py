"""geonav.imaging.live_camera: real lenses and mounts, warped into the map's camera."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from geonav.imaging.camera import NadirCamera
from geonav.imaging.live_camera import LiveCamera, ReferenceWarp

ALTITUDE_M = 40.0
REF = NadirCamera(320, 160, 90.0)  # 0.25 m/px at 40 m
RADTAN = LiveCamera(
    1280, 720, (300.0, 302.0, 641.3, 358.2), "radial-tangential", (-0.12, 0.01, 1e-3, -5e-4)
)
FISHEYE = LiveCamera(
    1280, 720, (350.0, 350.0, 637.0, 362.5), "equidistant", (0.05, -0.01, 2e-3, -5e-4)
)
# Markers on the ground (x forward, y left of the body at the origin) [m], inside the
# reference view's 80 x 40 m footprint.
MARKERS_XY = np.array(
    [[fx, ly] for fx in (-14.0, -6.0, 0.0, 7.0, 15.0) for ly in (-30.0, -12.0, 0.0, 13.0, 31.0)]
)
BLOB_SIGMA_M = 0.6


def _fixed(cam: LiveCamera) -> LiveCamera:
    return LiveCamera(
        cam.width_px,
        cam.height_px,
        cam.intrinsics,
        cam.distortion_model,
        cam.distortion_coefficients,
        mount="fixed",
    )


def ground_texture(xy: np.ndarray) -> np.ndarray:
    """Gaussian blobs at the markers, (N, 2) ground points -> (N,) grey levels in [0, 1]."""
    d2 = np.sum((xy[:, None, :] - MARKERS_XY[None]) ** 2, axis=2)
    return np.exp(-0.5 * d2 / BLOB_SIGMA_M**2).sum(axis=1)


def render_live(cam: LiveCamera, pitch: float, roll: float) -> np.ndarray:
    """The live camera's image of the ground texture: each pixel's ray to the ground."""
    u, v = np.meshgrid(np.arange(cam.width_px, dtype=np.float64), np.arange(cam.height_px))
    rays_cam = cam.rays(np.column_stack([u.ravel(), v.ravel()]))
    world_T_cam = cam.world_T_cam([0.0, 0.0, ALTITUDE_M], 0.0, pitch, roll)
    rays = rays_cam @ world_T_cam[:3, :3].T
    origin = world_T_cam[:3, 3]
    down = rays[:, 2] < 0
    s = np.where(down, -origin[2] / np.where(down, rays[:, 2], -1.0), np.nan)
    xy = origin[:2] + s[:, None] * rays[:, :2]
    img = np.zeros(len(xy))
    img[down] = ground_texture(xy[down])
    return img.reshape(cam.height_px, cam.width_px).astype(np.float32)


def render_reference() -> np.ndarray:
    u, v = np.meshgrid(np.arange(REF.width_px, dtype=np.float64), np.arange(REF.height_px))
    xy = REF.ground_of_px(np.column_stack([u.ravel(), v.ravel()]), [0.0, 0.0, ALTITUDE_M], 0.0)
    return ground_texture(xy).reshape(REF.height_px, REF.width_px).astype(np.float32)


def centroids(img: np.ndarray, at_px: np.ndarray, half: int = 6) -> np.ndarray:
    """Intensity centroids of the blobs in windows around `at_px` (N, 2) [px]."""
    out = []
    for u0, v0 in np.rint(at_px).astype(int):
        win = img[v0 - half : v0 + half + 1, u0 - half : u0 + half + 1].astype(np.float64)
        vv, uu = np.mgrid[v0 - half : v0 + half + 1, u0 - half : u0 + half + 1]
        w = np.clip(win - win.min(), 0, None)
        out.append([np.sum(w * uu) / w.sum(), np.sum(w * vv) / w.sum()])
    return np.array(out)


def marker_px() -> np.ndarray:
    """Where the reference camera sees each marker [px]."""
    h = REF.view_H_ground([0.0, 0.0, ALTITUDE_M], 0.0)
    q = np.column_stack([MARKERS_XY, np.ones(len(MARKERS_XY))]) @ h.T
    return q[:, :2] / q[:, 2:]


@pytest.mark.parametrize("cam", [RADTAN, FISHEYE], ids=["radial-tangential", "equidistant"])
def test_projection_is_opencvs(cam: LiveCamera) -> None:
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-1.5, 1.5, (300, 2)), rng.uniform(0.5, 2.0, 300)])
    zero = np.zeros(3)
    if cam.distortion_model == "equidistant":
        expected, _ = cv2.fisheye.projectPoints(
            pts[:, None], zero, zero, cam.K, np.array(cam.distortion_coefficients)
        )
    else:
        expected, _ = cv2.projectPoints(
            pts, zero, zero, cam.K, np.array(cam.distortion_coefficients)
        )
    np.testing.assert_allclose(cam.project(pts), expected.reshape(-1, 2), atol=1e-6)


@pytest.mark.parametrize("cam", [RADTAN, FISHEYE], ids=["radial-tangential", "equidistant"])
def test_projection_and_rays_invert_each_other(cam: LiveCamera) -> None:
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [cam.width_px - 1, cam.height_px - 1], (500, 2))
    rays = cam.rays(px)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    ahead = rays[:, 2] > 0.2  # the fisheye's corners look more than 90 deg off its axis
    assert ahead.mean() > 0.6
    back = cam.project(rays[ahead])
    assert np.abs(back - px[ahead]).max() < 1e-3


@pytest.mark.parametrize(
    ("cam", "pitch_deg", "roll_deg"),
    [
        (RADTAN, 0.0, 0.0),
        (_fixed(RADTAN), -10.0, 15.0),
        (_fixed(FISHEYE), 15.0, -8.0),
        (FISHEYE, 12.0, 9.0),  # gimballed: the tilt is the gimbal's to cancel
    ],
    ids=["radtan-level", "radtan-fixed-tilted", "fisheye-fixed-tilted", "fisheye-gimbal"],
)
def test_a_warped_live_view_matches_the_reference_render(
    cam: LiveCamera, pitch_deg: float, roll_deg: float
) -> None:
    pitch, roll = math.radians(pitch_deg), math.radians(roll_deg)
    live = render_live(cam, pitch, roll)
    warped = ReferenceWarp(cam, REF)(live, ALTITUDE_M, pitch, roll)
    ref = render_reference()
    expected = marker_px()
    found_ref = centroids(ref, expected)
    found = centroids(np.asarray(warped), expected)
    assert np.abs(found_ref - expected).max() < 0.05  # the measure itself
    err = np.hypot(*(found - found_ref).T)
    assert err.max() < 0.5  # the bar
    assert np.abs(np.asarray(warped) - ref).mean() < 0.01


@pytest.mark.parametrize("cam", [_fixed(RADTAN), _fixed(FISHEYE)], ids=["radtan", "fisheye"])
def test_maps_interpolated_between_nodes_are_the_per_pixel_maps(cam: LiveCamera) -> None:
    dense = ReferenceWarp(cam, REF, step_px=1).maps(ALTITUDE_M, 0.2, -0.15)
    nodes = ReferenceWarp(cam, REF).maps(ALTITUDE_M, 0.2, -0.15)
    for d, n in zip(dense, nodes, strict=True):
        assert np.abs(d - n).max() < 0.05


def test_a_camera_that_cannot_cover_the_reference_view_is_refused() -> None:
    narrow = LiveCamera(640, 480, (900.0, 900.0, 319.5, 239.5))  # 39 deg across
    with pytest.raises(ValueError, match=r"does not cover the reference view \(320x160, 90 deg\)"):
        ReferenceWarp(narrow, REF).maps(ALTITUDE_M)
    with pytest.raises(ValueError, match="live camera"):
        ReferenceWarp(_fixed(RADTAN), REF).maps(ALTITUDE_M, pitch=math.radians(60.0))
    warp = ReferenceWarp(RADTAN, REF)
    with pytest.raises(ValueError, match="image is 640x480, the live camera 1280x720"):
        warp(np.zeros((480, 640), np.uint8), ALTITUDE_M)


def test_a_gimbal_cancels_the_tilt_a_fixed_mount_takes() -> None:
    level = ReferenceWarp(RADTAN, REF).maps(ALTITUDE_M)
    tilted = ReferenceWarp(RADTAN, REF).maps(ALTITUDE_M, pitch=0.2, roll=-0.1)
    assert np.array_equal(level[0], tilted[0]) and np.array_equal(level[1], tilted[1])
    fixed = ReferenceWarp(_fixed(RADTAN), REF).maps(ALTITUDE_M, pitch=0.2, roll=-0.1)
    assert np.abs(fixed[0] - level[0]).max() > 50.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"distortion_model": "pinhole-radtan"}, "distortion_model must be one of"),
        ({"distortion_model": "equidistant", "distortion_coefficients": (0.1, 0.0)}, "takes 4"),
        ({"intrinsics": (0.0, 300.0, 320.0, 240.0)}, "fu, fv > 0"),
        ({"mount": "handheld"}, "mount must be one of"),
        ({"body_T_cam": np.diag([1.0, 1.0, -1.0, 1.0])}, "rigid transform"),
    ],
)
def test_bad_calibrations_are_refused(kwargs: dict[str, object], message: str) -> None:
    args: dict[str, object] = {
        "width_px": 640,
        "height_px": 480,
        "intrinsics": (300.0, 300.0, 320.0, 240.0),
        **kwargs,
    }
    with pytest.raises(ValueError, match=message):
        LiveCamera(**args)  # type: ignore[arg-type]


def test_detail_finer_than_the_reference_camera_is_filtered_not_aliased() -> None:
    # A 1280 x 720 pinhole (f = 640 px) into the 320 x 160, 90 deg reference (f = 160 px):
    # stripes of a 3 px period in the live image are past the reference's Nyquist limit,
    # so its view must be the stripes' mean grey; a coarse 64 px pattern must stay.
    live = LiveCamera(1280, 720, (640.0, 640.0, 639.5, 359.5))
    warp = ReferenceWarp(live, NadirCamera(320, 160, 90.0))
    assert warp.prefilter_levels == 2
    u = np.arange(1280)[None, :].repeat(720, axis=0)
    fine = np.where(u % 3 == 0, 200, 50).astype(np.uint8)
    coarse = np.where((u // 32) % 2 == 0, 200, 50).astype(np.uint8)
    out_fine = warp(fine, 40.0).astype(np.float64)
    out_coarse = warp(coarse, 40.0).astype(np.float64)
    assert abs(out_fine.mean() - fine.mean()) < 3.0
    assert out_fine[10:-10, 10:-10].std() < 10.0  # aliased, it would be stripes of +-75
    assert out_coarse[10:-10, 10:-10].std() > 60.0


def test_a_view_partly_off_the_live_image_is_filled_with_its_mean_up_to_the_limit() -> None:
    # A 1280 x 720, 90 deg pinhole fixed to the body covers the 90 deg reference view when
    # level and loses its right edge under 3 deg of roll: strict, that is refused; allowed
    # a share, the part off the image is the image's mean grey, the rest as before.
    live = replace(LiveCamera(1280, 720, (640.0, 640.0, 639.5, 359.5)), mount="fixed")
    image = np.tile(np.linspace(0, 255, 1280).astype(np.uint8), (720, 1))
    strict = ReferenceWarp(live, REF)
    lenient = ReferenceWarp(live, REF, max_uncovered=0.2)
    with pytest.raises(ValueError, match="does not cover"):
        strict(image, ALTITUDE_M, 0.0, math.radians(3.0))
    with pytest.raises(ValueError, match="does not cover"):
        lenient(image, ALTITUDE_M, 0.0, math.radians(25.0))
    level = strict(image, ALTITUDE_M).astype(np.float64)
    out = lenient(image, ALTITUDE_M, 0.0, math.radians(3.0)).astype(np.float64)
    mx, _ = lenient.maps(ALTITUDE_M, 0.0, math.radians(3.0))
    off = (mx < -0.5) | (mx > 1279.5)
    assert 0 < off.mean() < 0.2
    assert np.all(np.abs(out[off] - image.mean()) < 1.0)
    assert np.allclose(out[:, 150:170], level[:, 150:170], atol=40.0)  # the middle: alike
