"""replay.sim.handheld: a hand-held start whose IMU is exact, and IMU mounts."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from geonav.geo.path import PathPolyline
from replay.sim.handheld import CALM_S, HandHeldStart, imu_rotation
from replay.sim.imu import IMU_PRESETS, in_imu_frame, simulate_imu
from replay.sim.trajectory import GRAVITY_MPS2, Trajectory, TrajectoryConfig

HELD_S = 10.0


@pytest.fixture(scope="module")
def held() -> HandHeldStart:
    traj = Trajectory.along(
        PathPolyline.from_world_xy([[0.0, 0.0], [150.0, 0.0], [150.0, 90.0]]),
        TrajectoryConfig(duration_s=30.0),
    )
    return HandHeldStart(traj, HELD_S, accel_mps2=3.0, rate_radps=1.0, seed=4)


def test_the_hand_held_imu_is_the_derivative_of_its_pose(held: HandHeldStart) -> None:
    # Independent truth: central differences of position, velocity and attitude.
    t, dt = np.linspace(0.05, HELD_S + 3.0, 700), 1e-5
    v = held.velocity_world(t)
    v_fd = (held.world_t_body(t + dt) - held.world_t_body(t - dt)) / (2 * dt)
    assert np.abs(v - v_fd).max() < 1e-6
    rot = held.world_R_body(t)
    a = np.einsum("nij,nj->ni", rot, held.specific_force_body(t)) - [0.0, 0.0, GRAVITY_MPS2]
    a_fd = (held.velocity_world(t + dt) - held.velocity_world(t - dt)) / (2 * dt)
    assert np.abs(a - a_fd).max() < 1e-5
    lo, hi = held.world_R_body(t - dt), held.world_R_body(t + dt)
    steps = [gtsam.Rot3(p).between(gtsam.Rot3(q)) for p, q in zip(lo, hi, strict=True)]
    w_fd = np.array([gtsam.Rot3.Logmap(s) for s in steps]) / (2 * dt)
    assert np.abs(held.omega_body(t) - w_fd).max() < 1e-6
    # the motion asked for while held, and rest at the join
    shaking = t < HELD_S - CALM_S
    rms = float(np.sqrt(np.mean(np.sum(a[shaking] ** 2, axis=1))))
    peak = float(np.linalg.norm(held.omega_body(t)[shaking], axis=1).max())
    assert 2.0 < rms < 4.0 and 0.5 < peak <= 1.0
    join = np.array([HELD_S])
    assert np.abs(held.velocity_world(join)).max() < 1e-9


def test_after_the_hand_held_start_it_is_the_flight_shifted(held: HandHeldStart) -> None:
    t = np.array([0.0, 4.0, 12.5, held.traj.t1_s])
    shifted = t + HELD_S
    assert held.t1_s == pytest.approx(held.traj.t1_s + HELD_S)
    for name in ("world_t_body", "velocity_world", "omega_body", "specific_force_body", "yaw"):
        np.testing.assert_allclose(
            getattr(held, name)(shifted), getattr(held.traj, name)(t), atol=1e-12, err_msg=name
        )
    # continuous across the join, to the derivatives an IMU sees
    e = 1e-7
    for name in ("world_t_body", "velocity_world", "specific_force_body", "omega_body", "yaw"):
        f = getattr(held, name)
        assert np.abs(f(np.array([HELD_S - e])) - f(np.array([HELD_S + e]))).max() < 1e-5, name


def test_mounts_and_an_imu_reading_gravity_along_its_own_x() -> None:
    r = imu_rotation("x-up")  # the IMU's x along the body's z (up)
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(r, imu_rotation("0,-90,0"), atol=1e-12)
    assert np.allclose(imu_rotation("flu"), np.eye(3))
    assert np.linalg.det(imu_rotation("12.5, -40, 170")) == pytest.approx(1.0)
    for bad in ("sideways", "1,2", "1,nan,3"):
        with pytest.raises(ValueError, match="IMU mount"):
            imu_rotation(bad)
    # at the start hover, an x-up IMU reads +g along its x and the true biases turn too
    traj = Trajectory.along(
        PathPolyline.from_world_xy([[0.0, 0.0], [80.0, 0.0]]), TrajectoryConfig(duration_s=12.0)
    )
    body = simulate_imu(traj, 200.0, IMU_PRESETS["adis16448"], seed=1)
    imu = in_imu_frame(body, r)
    assert imu.accel_mps2[:40, 0].mean() == pytest.approx(GRAVITY_MPS2, abs=0.1)
    np.testing.assert_allclose(imu.bias_gyro_radps @ r.T, body.bias_gyro_radps, atol=1e-15)
    np.testing.assert_allclose(imu.gyro_radps @ r.T, body.gyro_radps, atol=1e-15)


def test_a_too_short_hand_held_start_is_refused(held: HandHeldStart) -> None:
    with pytest.raises(ValueError, match="hand-held duration"):
        HandHeldStart(held.traj, CALM_S / 2)
