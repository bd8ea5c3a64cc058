"""factors.tilted_fix: the fixed camera's fix against ray geometry and numerical derivatives."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from factors.tilted_fix import tilted_fix_factor, tilted_fix_h
from geonav.imaging.camera import rot_zyx


def _pose(yaw: float, pitch: float, roll: float, p: tuple[float, float, float]) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(rot_zyx(yaw, pitch, roll)), np.array(p, dtype=float))


def test_the_fix_is_where_the_reference_down_ray_meets_the_ground() -> None:
    ref = rot_zyx(0.4, 0.02, -0.03)
    assert np.allclose(tilted_fix_h(_pose(0.4, 0.02, -0.03, (3, 4, 40)), ref.T)[0], [3, 4])
    # One degree more pitch (nose down about body y): the reference's down ray now points
    # back along the body's forward axis, 40 tan(1 deg) = 0.70 m behind the body.
    pose = _pose(0.0, math.radians(1.0), 0.0, (0.0, 0.0, 40.0))
    h, _ = tilted_fix_h(pose, np.eye(3))
    assert h == pytest.approx([-40 * math.tan(math.radians(1.0)), 0.0], abs=1e-9)
    # In general: intersect d = R R_ref^T e_down from the body with z = 0 directly.
    rng = np.random.default_rng(0)
    for _ in range(20):
        yaw, pitch, roll = rng.uniform(-3, 3), *rng.uniform(-0.2, 0.2, 2)
        r_ref = rot_zyx(yaw + rng.normal(0, 0.05), *rng.uniform(-0.2, 0.2, 2))
        p = np.array([*rng.uniform(-50, 50, 2), rng.uniform(20, 100)])
        d = rot_zyx(yaw, pitch, roll) @ r_ref.T @ np.array([0, 0, -1.0])
        ground = p + d * (p[2] / -d[2])
        h, _ = tilted_fix_h(_pose(yaw, pitch, roll, tuple(p)), r_ref.T)
        assert h == pytest.approx(ground[:2], abs=1e-9)


def test_jacobian_matches_numerical_differentiation() -> None:
    rng = np.random.default_rng(1)
    for _ in range(10):
        pose = _pose(rng.uniform(-3, 3), *rng.uniform(-0.3, 0.3, 2), tuple(rng.uniform(5, 60, 3)))
        ref_T = rot_zyx(rng.uniform(-3, 3), *rng.uniform(-0.3, 0.3, 2)).T
        _, H = tilted_fix_h(pose, ref_T, jacobian=True)
        num = np.zeros((2, 6))
        eps = 1e-6
        for j in range(6):
            dx = np.zeros(6)
            dx[j] = eps
            hp, _ = tilted_fix_h(pose.retract(dx), ref_T)
            hm, _ = tilted_fix_h(pose.retract(-dx), ref_T)
            num[:, j] = (hp - hm) / (2 * eps)
        assert H == pytest.approx(num, abs=1e-5)


def test_a_graph_explains_a_moved_fix_by_the_tilt_the_fix_sees() -> None:
    # Fixed altitude and position priors, a loose attitude prior at the reference: a fix
    # 0.7 m behind the body is a pitch of 1 deg, not a move of the body.
    ref = np.eye(3)
    graph = gtsam.NonlinearFactorGraph()
    x = gtsam.symbol("x", 0)
    tight = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.5, 0.5, 0.5, 0.01, 0.01, 0.01]))
    graph.add(gtsam.PriorFactorPose3(x, _pose(0, 0, 0, (0, 0, 40)), tight))
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.05)
    graph.add(tilted_fix_factor(x, [-40 * math.tan(math.radians(1.0)), 0.0], ref, noise))
    init = gtsam.Values()
    init.insert(x, _pose(0, 0, 0, (0, 0, 40)))
    est = gtsam.LevenbergMarquardtOptimizer(graph, init).optimize().atPose3(x)
    assert math.degrees(est.rotation().pitch()) == pytest.approx(1.0, abs=0.05)
    assert np.linalg.norm(est.translation()[:2]) < 0.02


def test_the_fix_with_error_states_takes_the_tilted_position_and_its_jacobian() -> None:
    from factors.fix_error import fix_with_error

    rng = np.random.default_rng(2)
    ref = rot_zyx(0.3, 0.05, -0.04)
    pose = _pose(0.3, 0.07, -0.01, (4.0, -2.0, 40.0))
    x, e = gtsam.symbol("x", 1), gtsam.symbol("e", 1)
    values = gtsam.Values()
    values.insert(x, pose)
    values.insert(e, rng.normal(0, 0.2, 2))
    f = fix_with_error(x, e, 3.0, -1.0, np.eye(2) * 0.04, world_R_levelled=ref)
    h, _ = tilted_fix_h(pose, ref.T)
    want = h + values.atVector(e) - np.array([3.0, -1.0])
    assert f.unwhitenedError(values) == pytest.approx(want, abs=1e-12)
    lin = f.linearize(values)
    a, _ = lin.jacobian()
    # Numerical Jacobian of the whitened error over [pose tangent, e].
    sigma = 0.2
    num = np.zeros((2, 8))
    for j in range(8):
        d = np.zeros(8)
        d[j] = 1e-6
        vp, vm = gtsam.Values(), gtsam.Values()
        vp.insert(x, pose.retract(d[:6]))
        vm.insert(x, pose.retract(-d[:6]))
        vp.insert(e, values.atVector(e) + d[6:])
        vm.insert(e, values.atVector(e) - d[6:])
        num[:, j] = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / 2e-6 / sigma
    assert a == pytest.approx(num, abs=1e-4)
