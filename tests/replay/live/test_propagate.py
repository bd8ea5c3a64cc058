"""`StatePropagator`: the newest solved frame carried forward on the IMU, against kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from factors.imu import ImuNoise, preintegration_params
from geonav.nav.nav_frame import SEARCHING, TRACKING, NavFrame
from replay.live.propagate import StatePropagator

G = 9.81
A_WORLD = np.array([0.5, -0.2, 0.1])  # constant acceleration, level attitude [m/s^2]


def _frame(t_s: float, x: float = 0.0, status: str = TRACKING) -> NavFrame:
    nf = NavFrame(frame_index=0, t_ns=round(t_s * 1e9), status=status)
    T = np.eye(4)
    T[0, 3] = x
    nf.world_T_body = T
    nf.velocity_world_mps = np.array([1.0, 0.0, 0.0])
    nf.cov_enu_m2 = np.diag([0.04, 0.09, 0.25])
    nf.yaw_sigma_rad = 0.01
    nf.bias_accel_mps2 = np.zeros(3)
    nf.bias_gyro_radps = np.zeros(3)
    return nf


def _propagator() -> StatePropagator:
    p = StatePropagator(preintegration_params(ImuNoise(), None, G))
    for t in np.arange(0.0, 3.0, 0.005):  # 200 Hz: specific force = a - g, body = world
        p.add_imu(round(t * 1e9), np.zeros(3), A_WORLD + [0.0, 0.0, G])
    return p


def test_nothing_before_a_solved_frame_and_searching_frames_are_not_states() -> None:
    p = _propagator()
    assert p.state_at(10**9) is None
    p.update(_frame(0.5, status=SEARCHING))
    assert not p.has_state and p.state_at(10**9) is None


def test_the_state_is_propagated_by_the_kinematics_and_its_sigma_grows() -> None:
    p = _propagator()
    p.update(_frame(1.0))
    s = p.state_at(round(2.0e9))
    assert s is not None and s.t_ns == round(2.0e9) and s.propagated_s == pytest.approx(1.0)
    dt = 1.0
    expected = np.array([1.0 * dt, 0.0, 0.0]) + 0.5 * A_WORLD * dt**2
    assert s.world_T_body[:3, 3] == pytest.approx(expected, abs=2e-3)
    assert s.velocity_world_mps == pytest.approx([1.0, 0.0, 0.0] + A_WORLD * dt, abs=2e-3)
    assert np.all(np.diag(s.cov_enu_m2) > [0.04, 0.09, 0.25])
    assert s.yaw_sigma_rad == 0.01 and s.status == TRACKING
    # at the frame itself: its own state and covariance
    s0 = p.state_at(round(1.0e9))
    assert s0 is not None and s0.propagated_s == 0.0
    assert s0.cov_enu_m2 == pytest.approx(np.diag([0.04, 0.09, 0.25]))
    # past the newest sample: propagated only as far as the IMU reaches
    late = p.state_at(round(9.0e9))
    assert late is not None and late.t_ns == round(2.995e9)


def test_only_newer_frames_replace_the_state_and_resets_are_counted() -> None:
    p = _propagator()
    p.update(_frame(1.0, x=5.0))
    p.update(_frame(0.9, x=-5.0))  # older: ignored
    s = p.state_at(round(1.0e9))
    assert s is not None and s.world_T_body[0, 3] == 5.0 and s.reset_counter == 0
    p.update(_frame(1.1, x=6.0), reset=True)
    s = p.state_at(round(1.1e9))
    assert s is not None and s.world_T_body[0, 3] == 6.0 and s.reset_counter == 1


def test_the_velocity_covariance_grows_by_the_accelerometer_noise() -> None:
    p = _propagator()
    nf = _frame(1.0)
    nf.cov_vel_enu_m2ps2 = np.diag([0.01, 0.01, 0.04])
    p.update(nf)
    s = p.state_at(round(2.0e9))
    assert s is not None and s.cov_vel_enu_m2ps2 is not None
    dt, noise = 1.0, ImuNoise()
    grown = np.diag(s.cov_vel_enu_m2ps2) - [0.01, 0.01, 0.04]
    # white accelerometer noise integrated over dt, the accelerometer bias's random walk
    # integrated twice, and horizontally the gyro's noise tilting gravity
    walk = noise.accel_noise_density_mps2_rthz**2 * dt
    walk += noise.accel_random_walk_mps3_rthz**2 * dt**3 / 3
    tilt = G**2 * noise.gyro_noise_density_radps_rthz**2 * dt**3 / 3
    assert grown == pytest.approx([walk + tilt, walk + tilt, walk], rel=0.05)
    # the position gains the velocity's uncertainty over the time propagated
    plain = _propagator()
    plain.update(_frame(1.0))
    s_plain = plain.state_at(round(2.0e9))
    assert s_plain is not None and s_plain.cov_vel_enu_m2ps2 is None
    gained = np.diag(s.cov_enu_m2 - s_plain.cov_enu_m2)
    assert gained == pytest.approx(np.array([0.01, 0.01, 0.04]) * dt**2, rel=1e-9)
