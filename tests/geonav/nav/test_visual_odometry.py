"""Visual odometry between consecutive frames against the renderer's geometry."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import gtsam
import numpy as np
import pytest

from geonav.geo.ortho import Orthophoto, write_geotiff
from geonav.imaging.camera import NadirCamera
from geonav.imaging.render import Renderer
from geonav.nav.visual_odometry import FrameOdometry, OdometryTrack
from tests.conftest import textured

CAM = NadirCamera(320, 160, 90.0)
"""The map's camera: 0.25 m/px at 40 m."""


@pytest.fixture(scope="module")
def renderer(tmp_path_factory: pytest.TempPathFactory) -> Renderer:
    path = Path(tmp_path_factory.mktemp("vo")) / "t.tif"
    write_geotiff(path, textured(1200, 1200, seed=3), "EPSG:32634", (0.2, 0, 5e5, 0, -0.2, 7e6))
    return Renderer(Orthophoto.open(path), CAM, 40.0)


def _pair(
    r: Renderer, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Two views from a random pose and a random step and turn; the step in the first's axes."""
    x, y, yaw = rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(-math.pi, math.pi)
    d, bearing, dyaw = rng.uniform(0, 2.5), rng.uniform(-math.pi, math.pi), rng.normal(0, 0.03)
    alt = 40.0 + rng.normal(0, 1.0)
    a = r.render((x, y, yaw), alt)
    b = r.render((x + d * math.cos(bearing), y + d * math.sin(bearing), yaw + dyaw), alt)
    step = d * np.array([math.cos(bearing - yaw), math.sin(bearing - yaw)])
    return a, b, step, alt, dyaw


def test_the_motion_between_two_views_is_the_bodys_in_its_level_axes(renderer: Renderer) -> None:
    vo, rng = FrameOdometry(CAM), np.random.default_rng(0)
    errors = []
    for _ in range(30):
        a, b, step, alt, dyaw = _pair(renderer, rng)
        m = vo.measure(a, b, alt, dyaw)
        assert m is not None
        errors.append([m.forward_m - step[0], m.left_m - step[1]])
    e = np.abs(np.asarray(errors))
    # A tenth of a pixel at worst (0.25 m/px), a fiftieth RMS: no lean toward whole pixels.
    assert e.max() < 0.025 and np.sqrt(np.mean(e**2)) < 0.005, (e.max(), np.sqrt(np.mean(e**2)))
    # The turn taken out matters: a 3 deg turn measured as none errs by more.
    a = renderer.render((5.0, 5.0, 0.3), 40.0)
    b = renderer.render((5.0 + 1.5 * math.cos(0.3), 5.0 + 1.5 * math.sin(0.3), 0.35), 40.0)
    turned, plain = vo.measure(a, b, 40.0, 0.05), vo.measure(a, b, 40.0, 0.0)
    assert turned is not None
    err = math.hypot(turned.forward_m - 1.5, turned.left_m)
    assert err < 0.05
    assert plain is None or math.hypot(plain.forward_m - 1.5, plain.left_m) > 2 * err


def test_ground_that_cannot_be_matched_gives_no_motion(renderer: Renderer) -> None:
    vo = FrameOdometry(CAM)
    a = renderer.render((0.0, 0.0, 0.0), 40.0)
    far = renderer.render((30.0, -30.0, 1.0), 40.0)  # 42 m and 57 deg away: no match
    assert vo.measure(a, far, 40.0) is None
    flat = np.full_like(a, 128)
    assert vo.measure(a, flat, 40.0) is None
    with pytest.raises(ValueError, match="frames must be"):
        vo.measure(a, a[:, :100], 40.0)


def test_the_track_measures_only_from_the_previous_frames_keyframe(renderer: Renderer) -> None:
    track = OdometryTrack(CAM, sigma_px=0.25)
    a = renderer.render((0.0, 0.0, 0.0), 40.0)
    b = renderer.render((1.0, 0.5, 0.0), 40.0)
    c = renderer.render((2.0, 1.0, 0.0), 40.0)
    pose = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 40.0]))
    pred = (gtsam.NavState(pose, np.zeros(3)),)
    kf = SimpleNamespace(t_ns=0, state=gtsam.NavState(pose, np.zeros(3)))
    assert track.step(0, a, pred, None, 40.0) is None  # the first frame
    m = track.step(100, b, pred, kf, 40.0)
    assert m is not None
    assert (m.forward_m, m.left_m) == (pytest.approx(1.0, abs=0.05), pytest.approx(0.5, abs=0.05))
    # A quarter pixel at 40 m beside 1% of the motion's length.
    assert m.sigma_m == pytest.approx(
        math.hypot(0.25 * 40.0 / CAM.fx_px, 0.01 * math.hypot(1, 0.5)), rel=1e-3
    )
    # The last keyframe is not the previous frame's (an IMU-only keyframe between): none.
    assert track.step(200, c, pred, kf, 40.0) is None
    # A frame without an image breaks the chain.
    kf.t_ns = 200
    assert track.step(300, None, pred, kf, 40.0) is None
    kf.t_ns = 300
    assert track.step(400, c, pred, kf, 40.0) is None


def test_a_fixed_cameras_earlier_frame_is_levelled_again_under_the_solved_attitude(
    renderer: Renderer,
) -> None:
    # A stand-in warp: levelling under pitch p moves the image by 1000 p px down. The body
    # does not move; the earlier frame was levelled under pitch 0, and the solver then
    # put that keyframe's pitch at 2 mrad, from which the later frame's prediction comes.
    # Compared as they were levelled, the frames differ by the correction: 2 px, 0.5 m at
    # 40 m. Levelled again under the solved attitude, they show no motion.
    def warp(image: np.ndarray, z: float, pitch: float, roll: float) -> np.ndarray:
        shift = np.float32([[1, 0, 0], [0, 1, 1000.0 * pitch]])
        return cv2.warpAffine(image, shift, image.shape[::-1], borderMode=cv2.BORDER_REFLECT)

    raw = renderer.render((3.0, -2.0, 0.4), 40.0)
    solved = gtsam.Pose3(gtsam.Rot3.Ypr(0.0, 0.002, 0.0), np.array([0.0, 0.0, 40.0]))
    pred = (gtsam.NavState(solved, np.zeros(3)),)
    kf = SimpleNamespace(t_ns=0, state=gtsam.NavState(solved, np.zeros(3)))
    earlier, later = warp(raw, 40.0, 0.0, 0.0), warp(raw, 40.0, 0.002, 0.0)
    as_levelled = OdometryTrack(CAM, sigma_px=0.05)
    assert as_levelled.step(0, earlier, pred, None, 40.0) is None
    spurious = as_levelled.step(100, later, pred, kf, 40.0)
    assert spurious is not None and math.hypot(spurious.forward_m, spurious.left_m) > 0.4
    fixed = OdometryTrack(CAM, sigma_px=0.05, warp=warp)
    assert fixed.step(0, earlier, pred, None, 40.0, raw) is None
    m = fixed.step(100, later, pred, kf, 40.0, raw)
    assert m is not None and math.hypot(m.forward_m, m.left_m) < 0.01
