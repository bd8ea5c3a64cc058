"""Visual odometry recovers known motions between views rendered from an orthophoto."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from geonav.geo.ortho import Orthophoto, write_geotiff
from geonav.imaging.camera import NadirCamera
from geonav.imaging.render import Renderer
from geonav.nav.visual_odometry import VoConfig, VoResult, estimate_motion
from tests.conftest import textured

ALT_M = 40.0
POS_TOL_M = 0.05
YAW_TOL_DEG = 0.1


@pytest.fixture(scope="module")
def renderer(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Renderer]:
    """Renderer over a 150 m x 120 m textured orthophoto (world = ENU at its centre)."""
    path = tmp_path_factory.mktemp("vo") / "tex.tif"
    x0, y0 = 580000.0, 6697000.0
    write_geotiff(path, textured(800, 1000, seed=7), "EPSG:32634", (0.15, 0, x0, 0, -0.15, y0))
    with Orthophoto.open(path) as ortho:
        yield Renderer(ortho, NadirCamera(), altitude_m=ALT_M)


def _truth(pose0: np.ndarray, pose1: np.ndarray) -> np.ndarray:
    """[dx, dy, dyaw] of pose1 in the body frame of pose0: R(yaw0)^T (p1 - p0)."""
    c, s = math.cos(pose0[2]), math.sin(pose0[2])
    body_R_world = np.array([[c, s], [-s, c]])
    d = body_R_world @ (pose1[:2] - pose0[:2])
    return np.array([d[0], d[1], math.remainder(pose1[2] - pose0[2], math.tau)])


def _estimate(renderer: Renderer, pose0: np.ndarray, pose1: np.ndarray) -> VoResult:
    return estimate_motion(renderer.render(pose0), renderer.render(pose1), ALT_M)


def _check(res: VoResult, truth: np.ndarray) -> None:
    assert res.ok, res.reason
    assert res.reason == ""
    est = np.array([res.dx_m, res.dy_m, res.dyaw_rad])
    err = est - truth
    assert abs(err[0]) < POS_TOL_M and abs(err[1]) < POS_TOL_M, (est, truth)
    assert abs(math.degrees(err[2])) < YAW_TOL_DEG, (est, truth)
    assert res.inliers >= VoConfig().min_inliers
    cov = res.cov3
    np.testing.assert_allclose(cov, cov.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert math.sqrt(cov[0, 0]) < 0.05 and math.sqrt(cov[1, 1]) < 0.05
    assert float(err @ np.linalg.solve(cov, err)) < 50.0
    assert abs(res.scale - 1.0) < 0.01


def test_pure_forward_motion_is_positive_dx(renderer: Renderer) -> None:
    yaw = 0.3
    p0 = np.array([2.0, -3.0, yaw])
    p1 = p0 + np.array([math.cos(yaw), math.sin(yaw), 0.0])  # 1.0 m along body forward
    res = _estimate(renderer, p0, p1)
    _check(res, np.array([1.0, 0.0, 0.0]))
    assert res.dx_m > 0.9


def test_left_move_is_positive_dy(renderer: Renderer) -> None:
    yaw = -0.4
    p0 = np.array([-5.0, 4.0, yaw])
    p1 = p0 + 0.7 * np.array([-math.sin(yaw), math.cos(yaw), 0.0])  # 0.7 m to body left
    res = _estimate(renderer, p0, p1)
    _check(res, np.array([0.0, 0.7, 0.0]))
    assert res.dy_m > 0.6


def test_ccw_turn_is_positive_dyaw(renderer: Renderer) -> None:
    p0 = np.array([1.0, 1.0, 0.8])
    p1 = p0 + np.array([0.0, 0.0, math.radians(2.0)])
    res = _estimate(renderer, p0, p1)
    _check(res, np.array([0.0, 0.0, math.radians(2.0)]))
    assert res.dyaw_rad > math.radians(1.8)


def test_combined_move_is_in_the_earlier_body_frame(renderer: Renderer) -> None:
    p0 = np.array([3.0, 2.0, math.radians(130.0)])
    p1 = np.array([3.9, 1.4, math.radians(128.5)])  # world step (0.9, -0.6), turn -1.5 deg
    truth = _truth(p0, p1)
    # The world step is not the body step at this heading: the frame matters.
    assert np.linalg.norm(truth[:2] - (p1[:2] - p0[:2])) > 0.5
    _check(_estimate(renderer, p0, p1), truth)


def test_no_motion_is_zero(renderer: Renderer) -> None:
    p0 = np.array([0.0, 0.0, 1.2])
    _check(_estimate(renderer, p0, p0.copy()), np.zeros(3))


def test_blank_image_is_a_failure_value() -> None:
    blank = np.full((160, 320), 128, np.uint8)
    res = estimate_motion(blank, blank, ALT_M)
    assert not res.ok and res.reason
    assert res.inliers == 0


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((160, 320), np.float32),
        np.zeros((160, 320, 3), np.uint8),
        np.zeros((100, 320), np.uint8),
    ],
)
def test_bad_input_raises(bad: np.ndarray) -> None:
    good = np.zeros((160, 320), np.uint8)
    with pytest.raises(ValueError):
        estimate_motion(good, bad, ALT_M)
    with pytest.raises(ValueError):
        estimate_motion(bad, good, ALT_M)


def test_bad_altitude_raises() -> None:
    img = np.zeros((160, 320), np.uint8)
    with pytest.raises(ValueError):
        estimate_motion(img, img, -1.0)
