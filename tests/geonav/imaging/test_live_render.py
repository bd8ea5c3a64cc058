"""geonav.imaging.live_render: orthophoto views through real lenses and mounts."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from geonav.geo.ortho import Orthophoto
from geonav.imaging.camera import NadirCamera
from geonav.imaging.live_camera import LiveCamera, ReferenceWarp
from geonav.imaging.live_render import LiveRenderer
from geonav.imaging.render import Renderer

GSD = 0.1
SIZE_PX = 2400  # 240 m square, centred on the world origin
MARKERS_WORLD = np.array(
    [(x, y) for x in np.arange(-36.0, 37.0, 9.0) for y in np.arange(-36.0, 37.0, 9.0)]
)
SIGMA_PX = 4.0  # 0.4 m blobs
REF = NadirCamera(320, 160, 90.0)
LENSES = {
    "radial-tangential": ((300.0, 302.0, 641.3, 358.2), (-0.12, 0.01, 1e-3, -5e-4)),
    "equidistant": ((350.0, 350.0, 637.0, 362.5), (0.05, -0.01, 2e-3, -5e-4)),
}


@pytest.fixture(scope="module")
def markers(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A PNG with a world file in a local metric frame, bright blobs at MARKERS_WORLD."""
    folder = tmp_path_factory.mktemp("live")
    half = SIZE_PX * GSD / 2
    c, f = -half + GSD / 2, half - GSD / 2
    (folder / "markers.pgw").write_text(f"{GSD}\n0\n0\n{-GSD}\n{c}\n{f}\n")
    img = np.full((SIZE_PX, SIZE_PX), 40.0, np.float32)
    vv, uu = np.mgrid[0:31, 0:31]
    for x, y in MARKERS_WORLD:
        u, v = (x - c) / GSD, (f - y) / GSD
        r0, c0 = int(v) - 15, int(u) - 15
        img[r0 : r0 + 31, c0 : c0 + 31] += 200.0 * np.exp(
            -((uu + c0 - u) ** 2 + (vv + r0 - v) ** 2) / (2 * SIGMA_PX**2)
        )
    cv2.imwrite(str(folder / "markers.png"), np.clip(img, 0, 255).astype(np.uint8))
    return folder / "markers.png"


def centroid(view: np.ndarray, uv: np.ndarray, r: int) -> np.ndarray:
    u0, v0 = round(uv[0]), round(uv[1])
    patch = view[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1].astype(np.float64)
    w = np.clip(patch - 45.0, 0, None)
    vv, uu = np.mgrid[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1]
    return np.array([(w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()])


def live_px(cam: LiveCamera, pose: tuple[float, float, float, float], pitch: float, roll: float):
    """Where the lens model says each marker is in the live image, and which are inside."""
    x, y, yaw, alt = pose
    cam_T_world = np.linalg.inv(cam.world_T_cam([x, y, alt], yaw, pitch, roll))
    g = np.column_stack([MARKERS_WORLD, np.zeros(len(MARKERS_WORLD))])
    p = g @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    px = cam.project(p)
    m = 25
    inside = (px[:, 0] > m) & (px[:, 0] < cam.width_px - m) & (px[:, 1] > m)
    inside &= px[:, 1] < cam.height_px - m
    return px, inside


@pytest.mark.parametrize("lens", sorted(LENSES))
@pytest.mark.parametrize(
    ("mount", "pitch_deg", "roll_deg"), [("gimbal", 10.0, -7.0), ("fixed", -10.0, 15.0)]
)
def test_markers_land_where_the_lens_puts_them_and_warp_back_onto_the_reference_view(
    markers: Path, lens: str, mount: str, pitch_deg: float, roll_deg: float
) -> None:
    k, d = LENSES[lens]
    body_T_cam = np.eye(4)
    body_T_cam[:3, :3] = LiveCamera(2, 2, (1.0, 1.0, 0.5, 0.5)).body_T_cam[:3, :3]
    body_T_cam[:3, 3] = [0.12, -0.05, -0.08]  # a lever arm
    cam = LiveCamera(1280, 720, k, lens, d, body_T_cam, mount)
    pose = (2.5, -3.0, math.radians(35.0), 40.0)
    pitch, roll = math.radians(pitch_deg), math.radians(roll_deg)
    with Orthophoto.open(markers) as ortho:
        view = LiveRenderer(ortho, cam, 40.0).render(pose[:3], pose[3], pitch, roll)
        ref = Renderer(ortho, REF, 40.0).render(pose[:3], pose[3])
    expected, inside = live_px(cam, pose, pitch, roll)
    assert inside.sum() >= 20
    errors = [np.hypot(*(centroid(view, uv, 7) - uv)) for uv in expected[inside]]
    assert max(errors) < 0.5, f"live: max marker error {max(errors):.3f} px"
    # Warped into the reference camera, the view matches the reference camera's own.
    warped = ReferenceWarp(cam, REF)(view, pose[3], pitch, roll)
    h = REF.view_H_ground([pose[0], pose[1], pose[3]], pose[2])
    q = np.column_stack([MARKERS_WORLD, np.ones(len(MARKERS_WORLD))]) @ h.T
    ref_px = q[:, :2] / q[:, 2:]
    in_ref = (ref_px[:, 0] > 8) & (ref_px[:, 0] < 311) & (ref_px[:, 1] > 8) & (ref_px[:, 1] < 151)
    assert in_ref.sum() >= 10
    for uv in ref_px[in_ref]:
        assert np.hypot(*(centroid(np.asarray(warped), uv, 4) - centroid(ref, uv, 4))) < 0.5


@pytest.mark.parametrize("offset_m", [(8.0, -6.0), (-5.0, 9.0)])
def test_an_offset_reference_view_is_the_reference_render_at_the_offset_ground(
    markers: Path, offset_m: tuple[float, float]
) -> None:
    """A view taken `offset_m` (forward, left) from the nadir of a tilted fixed camera is
    the reference camera's own render with the body moved by that offset, turned by its
    heading (`ReferenceWarp.maps(offset_m=...)`)."""
    k, d = LENSES["radial-tangential"]
    cam = LiveCamera(1280, 720, k, "radial-tangential", d, mount="fixed")
    x, y, yaw, alt = 2.5, -3.0, math.radians(35.0), 40.0
    pitch, roll = math.radians(-8.0), math.radians(6.0)
    c, s = math.cos(yaw), math.sin(yaw)
    shifted = (x + c * offset_m[0] - s * offset_m[1], y + s * offset_m[0] + c * offset_m[1])
    with Orthophoto.open(markers) as ortho:
        view = LiveRenderer(ortho, cam, alt).render((x, y, yaw), alt, pitch, roll)
        ref = Renderer(ortho, REF, alt).render((*shifted, yaw), alt)
    warped = np.asarray(ReferenceWarp(cam, REF)(view, alt, pitch, roll, offset_m))
    h = REF.view_H_ground([*shifted, alt], yaw)
    q = np.column_stack([MARKERS_WORLD, np.ones(len(MARKERS_WORLD))]) @ h.T
    ref_px = q[:, :2] / q[:, 2:]
    in_ref = (ref_px[:, 0] > 8) & (ref_px[:, 0] < 311) & (ref_px[:, 1] > 8) & (ref_px[:, 1] < 151)
    assert in_ref.sum() >= 10
    for uv in ref_px[in_ref]:
        assert np.hypot(*(centroid(warped, uv, 4) - centroid(ref, uv, 4))) < 0.5
    # the view without the offset is elsewhere: the test can tell them apart
    plain = np.asarray(ReferenceWarp(cam, REF)(view, alt, pitch, roll))
    miss = np.abs(plain.astype(float) - ref).mean()
    assert miss > 2.0 * np.abs(warped.astype(float) - ref).mean()
