from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from geonav.imaging.camera import BODY_R_CAM, NadirCamera, apply_h


def project_ground(
    cam: NadirCamera,
    world_xy: npt.ArrayLike,
    world_t_body: npt.ArrayLike,
    yaw: float,
    pitch: float = 0.0,
    roll: float = 0.0,
) -> np.ndarray:
    """Pixel (u, v) of ground points (x, y, 0), (N, 2) -> (N, 2): the pinhole model's truth."""
    return apply_h(cam.view_H_ground(world_t_body, yaw, pitch, roll), world_xy)


def test_default_intrinsics() -> None:
    cam = NadirCamera()
    assert cam.fx_px == pytest.approx(160.0)  # 90 deg over 320 px
    assert cam.gsd_m(40.0) == pytest.approx(0.25)
    assert cam.footprint_m(40.0) == pytest.approx((80.0, 40.0))
    assert np.linalg.det(BODY_R_CAM) == pytest.approx(1.0)


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, -120.0, 180.0])
def test_image_up_is_body_forward_and_left_is_left(yaw_deg: float) -> None:
    cam = NadirCamera()
    yaw = math.radians(yaw_deg)
    pos = np.array([12.0, -7.0, 40.0])
    fwd = pos[:2] + 10.0 * np.array([math.cos(yaw), math.sin(yaw)])
    left = pos[:2] + 10.0 * np.array([-math.sin(yaw), math.cos(yaw)])
    uv = project_ground(cam, np.array([fwd, left, pos[:2]]), pos, yaw)
    cx, cy = 159.5, 79.5
    # 10 m at 40 m altitude with f = 160 px is 40 px.
    assert uv[0] == pytest.approx([cx, cy - 40.0])  # forward is up the image
    assert uv[1] == pytest.approx([cx - 40.0, cy])  # left is left
    assert uv[2] == pytest.approx([cx, cy])


def test_ground_of_px_inverts_projection_with_tilt() -> None:
    cam = NadirCamera()
    pos = np.array([3.0, 4.0, 55.0])
    px = np.random.default_rng(0).uniform([0, 0], [319, 159], size=(30, 2))
    g = cam.ground_of_px(px, pos, 0.7, pitch=0.05, roll=-0.03)
    assert np.allclose(project_ground(cam, g, pos, 0.7, pitch=0.05, roll=-0.03), px)


def test_footprint_matches_the_homography() -> None:
    cam = NadirCamera()
    poses = np.array([[0.0, 0.0, 0.0], [5.0, -3.0, 2.1]])
    fp = cam.footprint_world(poses, 40.0)
    for pose, corners in zip(poses, fp, strict=True):
        exact = cam.ground_of_px(cam.corners_px(), (pose[0], pose[1], 40.0), pose[2])
        assert np.allclose(corners, exact)
    # yaw 0: image top edge is 20 m ahead (east), right edge 40 m to the right (south).
    assert np.allclose(fp[0][0], [20.0, 40.0])  # TL: ahead and left


def test_bad_camera_and_altitude_raise() -> None:
    with pytest.raises(ValueError, match="hfov"):
        NadirCamera(hfov_deg=0.0)
    with pytest.raises(ValueError, match="z > 0"):
        NadirCamera().view_H_ground((0.0, 0.0, 0.0), 0.0)
