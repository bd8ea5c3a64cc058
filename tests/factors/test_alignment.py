"""factors.alignment: heading from fixes and IMU displacement, against known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from factors.alignment import imu_informative, solve_heading, track_heading


def rot(yaw: float) -> np.ndarray:
    return np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])


@pytest.mark.parametrize("static", [True, False])
def test_solve_heading_recovers_a_known_yaw(static: bool) -> None:
    rng = np.random.default_rng(0)
    yaw, p0 = 2.5, np.array([100.0, -40.0])
    v0 = np.zeros(2) if static else np.array([3.0, 1.0])
    q = np.zeros(2) if static else np.array([0.05, -0.02])  # a tilt error
    t = np.arange(0.0, 12.0, 0.1)
    # An accelerating, weaving body: its displacement in the yaw-free frame.
    body = np.column_stack([0.3 * t**2, 4.0 * np.sin(0.6 * t)])
    world = p0 + v0 * t[:, None] + 0.5 * q * t[:, None] ** 2 + body @ rot(yaw).T
    fixes = world + rng.normal(0, 1.0, world.shape)
    sol = solve_heading(t, fixes, np.ones_like(fixes), body, static)
    assert sol is not None
    est, sigma, p_est, v_est = sol
    assert abs(est - yaw) < 3 * sigma and sigma < 0.05
    assert np.allclose(p_est, p0, atol=2.0) and np.allclose(v_est, v0, atol=0.5)


def test_constant_velocity_motion_is_not_informative() -> None:
    t = np.arange(0.0, 10.0, 0.5)
    straight = np.column_stack([2.0 * t, 0.0 * t])
    assert not imu_informative(t, straight)
    assert imu_informative(t, np.column_stack([2.0 * t, 3.0 * np.sin(0.6 * t)]))
    yaw, p0, v = track_heading(t, straight @ rot(-1.0).T + [5.0, 6.0])
    assert (
        yaw == pytest.approx(-1.0)
        and np.allclose(p0, [5.0, 6.0])
        and np.hypot(*v) == pytest.approx(2.0)
    )
    # Too few fixes for the unknowns: no solution.
    assert solve_heading(t[:4], straight[:4], np.ones((4, 2)), straight[:4], False) is None
