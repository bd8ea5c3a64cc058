"""The simulated trajectory and IMU against independent truth: GTSAM preintegration,
finite differences, and the noise statistics the IMU spec promises."""

from __future__ import annotations

import dataclasses
import logging
import math

import gtsam
import numpy as np
import pytest

from geonav.geo.path import PathPolyline
from replay.sim.trajectory import (
    GRAVITY_MPS2,
    IMU_PRESETS,
    ImuSamples,
    ImuSpec,
    Trajectory,
    TrajectoryConfig,
    simulate_imu,
)

CORNERS_XY = [[0.0, 0.0], [300.0, 0.0], [300.0, 200.0], [100.0, 250.0]]
RATE_HZ = 200.0

logger = logging.getLogger(__name__)


@pytest.fixture(scope="module")
def path() -> PathPolyline:
    return PathPolyline.from_world_xy(CORNERS_XY)


@pytest.fixture(scope="module")
def flight(path: PathPolyline) -> Trajectory:
    """Two minutes along a path with a 90 deg and a 76 deg corner, both flown through."""
    return Trajectory.along(path, TrajectoryConfig(cruise_speed_mps=5.0, duration_s=120.0))


def wrap(angle: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * angle))


def preintegrate_windows(
    traj: Trajectory,
    imu: ImuSamples,
    window_s: float = 1.0,
    remove_bias: bool = False,
    start_frame_accel: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predict each window's end state from its true start state with GTSAM.

    Each sub-interval [t_k, t_k+1] integrates the mean of samples k and k+1. GTSAM rotates
    each step's accelerometer reading by the attitude at the step's start (first order in
    dt); start_frame_accel rotates the mid-step reading into that frame first, which removes
    the integrator's own O(dt) error and leaves only the simulator's.

    Returns:
        Position error (W, 3) [m, world], rotation error Log(R_true^T R_pred) (W, 3) [rad,
        body], velocity error (W, 3) [m/s, world].
    """
    params = gtsam.PreintegrationParams.MakeSharedU(GRAVITY_MPS2)
    params.setAccelerometerCovariance(1e-8 * np.eye(3))
    params.setGyroscopeCovariance(1e-8 * np.eye(3))
    params.setIntegrationCovariance(1e-8 * np.eye(3))
    bias = gtsam.imuBias.ConstantBias()
    pim = gtsam.PreintegratedImuMeasurements(params, bias)
    gyro, accel = imu.gyro_radps, imu.accel_mps2
    if remove_bias:
        gyro, accel = gyro - imu.bias_gyro_radps, accel - imu.bias_accel_mps2
    gyro_mid, accel_mid = 0.5 * (gyro[1:] + gyro[:-1]), 0.5 * (accel[1:] + accel[:-1])
    dt_s = np.diff(imu.t_ns) * 1e-9
    if start_frame_accel:
        half_turn = [
            gtsam.Rot3.Expmap(w * dt / 2).matrix() for w, dt in zip(gyro_mid, dt_s, strict=True)
        ]
        accel_mid = np.einsum("nij,nj->ni", np.array(half_turn), accel_mid)
    step = round(window_s * RATE_HZ)
    starts = np.arange(0, len(imu.t_ns) - step, step)
    t_s = imu.t_ns * 1e-9
    rot = traj.world_R_body(t_s)
    pos, vel = traj.world_t_body(t_s), traj.velocity_world(t_s)
    errors = []
    for k0 in starts:
        pim.resetIntegration()
        for k in range(k0, k0 + step):
            pim.integrateMeasurement(accel_mid[k], gyro_mid[k], dt_s[k])
        start = gtsam.NavState(gtsam.Rot3(rot[k0]), gtsam.Point3(*pos[k0]), vel[k0])
        pred = pim.predict(start, bias)
        k1 = k0 + step
        rot_err = gtsam.Rot3.Logmap(gtsam.Rot3(rot[k1]).between(pred.attitude()))
        errors.append((pred.position() - pos[k1], rot_err, pred.velocity() - vel[k1]))
    p_err, r_err, v_err = (np.array(e) for e in zip(*errors, strict=True))
    return p_err, r_err, v_err


def test_noise_free_imu_preintegrates_to_the_true_state(flight: Trajectory) -> None:
    imu = simulate_imu(flight, RATE_HZ)
    assert imu.t_ns[1] == 5_000_000 and np.array_equal(
        imu.t_ns, np.arange(len(imu.t_ns)) * 5_000_000
    )
    p_err, r_err, v_err = preintegrate_windows(flight, imu)
    assert len(p_err) == 120  # every 1 s window of the 120 s flight, turns included
    pos_max = np.linalg.norm(p_err, axis=1).max()
    rot_max_deg = np.degrees(np.linalg.norm(r_err, axis=1).max())
    logger.info(
        f"max 1 s preintegration error: position {pos_max:.2e} m, rotation {rot_max_deg:.2e} deg"
    )
    assert pos_max < 0.01
    assert rot_max_deg < 0.01
    assert np.linalg.norm(v_err, axis=1).max() < 0.01
    # What is left of the ~2 mm is GTSAM's Euler step, not the simulated IMU:
    p_err, r_err, _ = preintegrate_windows(flight, imu, start_frame_accel=True)
    assert np.linalg.norm(p_err, axis=1).max() < 1e-4
    assert np.degrees(np.linalg.norm(r_err, axis=1).max()) < 1e-3


def test_angular_rate_matches_finite_differences_of_attitude(flight: Trajectory) -> None:
    t = np.random.default_rng(1).uniform(0.01, flight.t1_s - 0.01, 400)
    h = 1e-4
    r_minus, r_plus = flight.world_R_body(t - h), flight.world_R_body(t + h)
    fd = np.array(
        [
            gtsam.Rot3.Logmap(gtsam.Rot3(a.T @ b)) / (2 * h)
            for a, b in zip(r_minus, r_plus, strict=True)
        ]
    )
    omega = flight.omega_body(t)
    assert np.abs(omega).max() > 0.1  # the turns are in there
    assert np.abs(omega - fd).max() < 1e-6


def test_derivatives_match_finite_differences_of_position(flight: Trajectory) -> None:
    t = np.random.default_rng(2).uniform(0.1, flight.t1_s - 0.1, 400)
    h = 1e-3
    p_m, p_0, p_p = (flight.world_t_body(t + d) for d in (-h, 0.0, h))
    assert np.abs(flight.velocity_world(t) - (p_p - p_m) / (2 * h)).max() < 1e-5
    h = 2e-3
    p_m, p_p = flight.world_t_body(t - h), flight.world_t_body(t + h)
    assert np.abs(flight.accel_world(t) - (p_p - 2 * p_0 + p_m) / h**2).max() < 1e-5
    h = 1e-2
    a_m, a_p = flight.accel_world(t - h), flight.accel_world(t + h)
    assert np.abs(flight.jerk_world(t) - (a_p - a_m) / (2 * h)).max() < 1e-3


def test_specific_force_is_thrust_along_body_z(flight: Trajectory) -> None:
    t = np.linspace(0.0, flight.t1_s, 2001)
    f = flight.specific_force_body(t)
    assert np.abs(f[:, :2]).max() < 1e-9
    thrust = flight.accel_world(t) + np.array([0.0, 0.0, GRAVITY_MPS2])
    assert np.allclose(f[:, 2], np.linalg.norm(thrust, axis=1), atol=1e-9)
    rot = flight.world_R_body(t)
    assert np.allclose(np.einsum("nji,njk->nik", rot, rot), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(rot), 1.0)


@pytest.mark.parametrize(
    "spec",
    [
        IMU_PRESETS["adis16448"],
        dataclasses.replace(
            IMU_PRESETS["adis16448"],
            gyroscope_noise_density=10 * IMU_PRESETS["adis16448"].gyroscope_noise_density,
            accelerometer_noise_density=10 * IMU_PRESETS["adis16448"].accelerometer_noise_density,
        ),
    ],
    ids=["adis16448", "adis16448x10"],
)
def test_error_growth_matches_noise_densities(flight: Trajectory, spec: ImuSpec) -> None:
    window_s = 1.0
    imu = simulate_imu(flight, RATE_HZ, spec, seed=7)
    _, r_err, v_err = preintegrate_windows(flight, imu, window_s, remove_bias=True)
    sigma_g, sigma_a = spec.gyroscope_noise_density, spec.accelerometer_noise_density
    rot_ratio = r_err.std() / (sigma_g * math.sqrt(window_s))
    # Vertical velocity sees accelerometer noise only; horizontal also the tilt error the
    # gyro noise integrates (a random walk in angle, times g).
    vz_ratio = v_err[:, 2].std() / (sigma_a * math.sqrt(window_s))
    expected_xy = math.sqrt(sigma_a**2 * window_s + (GRAVITY_MPS2 * sigma_g) ** 2 * window_s**3 / 3)
    vxy_ratio = v_err[:, :2].std() / expected_xy
    logger.info(f"noise ratios: rotation {rot_ratio:.3f}, v_z {vz_ratio:.3f}, v_xy {vxy_ratio:.3f}")
    for ratio in (rot_ratio, vz_ratio, vxy_ratio):
        assert 0.75 < ratio < 1.25


def test_bias_random_walk_and_white_noise_statistics(flight: Trajectory) -> None:
    spec = IMU_PRESETS["icm20602"]
    imu = simulate_imu(flight, RATE_HZ, spec, seed=3)
    step = math.sqrt(1 / RATE_HZ)
    rw_g = np.diff(imu.bias_gyro_radps, axis=0).std() / (spec.gyroscope_random_walk * step)
    rw_a = np.diff(imu.bias_accel_mps2, axis=0).std() / (spec.accelerometer_random_walk * step)
    t_s = imu.t_ns * 1e-9
    white_g = (imu.gyro_radps - imu.bias_gyro_radps - flight.omega_body(t_s)).std()
    white_a = (imu.accel_mps2 - imu.bias_accel_mps2 - flight.specific_force_body(t_s)).std()
    logger.info(f"random-walk ratios: gyro {rw_g:.3f}, accel {rw_a:.3f}")
    assert 0.9 < rw_g < 1.1 and 0.9 < rw_a < 1.1
    assert white_g == pytest.approx(spec.gyroscope_noise_density * math.sqrt(RATE_HZ), rel=0.05)
    assert white_a == pytest.approx(spec.accelerometer_noise_density * math.sqrt(RATE_HZ), rel=0.05)
    again = simulate_imu(flight, RATE_HZ, spec, seed=3)
    assert np.array_equal(again.gyro_radps, imu.gyro_radps)
    inits = np.array(
        [simulate_imu(flight, 5.0, spec, seed=s).bias_gyro_radps[0] for s in range(40)]
    )
    assert inits.std() == pytest.approx(spec.gyro_bias_init_radps, rel=0.2)


def test_starts_and_ends_at_rest_on_the_path(path: PathPolyline, flight: Trajectory) -> None:
    cfg = flight.config
    for t_end in (flight.t0_s, flight.t1_s):
        assert np.abs(flight.velocity_world(t_end)).max() < 1e-6
        assert np.abs(flight.accel_world(t_end)).max() < 1e-6
        assert np.abs(flight.omega_body(t_end)).max() < 1e-6
    p0 = flight.world_t_body(0.0)[0]
    station, lateral = path.project(p0[:2])
    assert station[0] == pytest.approx(cfg.start_station_m, abs=1e-6)
    # It hovers beside the path (seeded), not on a reference pose, and within the grid.
    assert 0.05 < abs(lateral[0]) <= 0.5 * cfg.lateral_wander_m
    assert p0[2] == pytest.approx(cfg.altitude_m, abs=1e-9)
    yaw_off = abs(flight.yaw(0.0)[0] - path.tangent_yaw_at(0.0)[0])
    assert 1e-3 < math.degrees(yaw_off) <= cfg.yaw_wobble_deg
    hover = np.linspace(0.0, cfg.hover_s, 301)
    assert np.linalg.norm(flight.velocity_world(hover), axis=1).max() < 1e-4
    assert flight.t1_s == pytest.approx(120.0)
    full = Trajectory.along(path, dataclasses.replace(cfg, duration_s=None))
    end_station, _ = full.station_lateral(full.t1_s)
    assert end_station[0] == pytest.approx(path.length_m, abs=1e-6)
    assert full.world_t_body(full.t1_s)[0, 2] == pytest.approx(cfg.altitude_m, abs=1e-9)


def test_stays_near_the_path_and_flies_plausibly(path: PathPolyline, flight: Trajectory) -> None:
    cfg = flight.config
    t = np.arange(0.0, flight.t1_s, 0.005)
    station, lateral = flight.station_lateral(t)
    logger.info(f"max |lateral| {np.abs(lateral).max():.2f} m")
    assert np.abs(lateral).max() < cfg.lateral_wander_m + 0.5
    assert np.abs(lateral).max() > 0.5 * cfg.lateral_wander_m  # it does wander
    assert station[-1] > 500.0  # both corners flown
    speed = np.linalg.norm(flight.velocity_world(t), axis=1)
    accel = flight.accel_world(t)
    rot = flight.world_R_body(t)
    tilt_deg = np.degrees(np.arccos(np.clip(rot[:, 2, 2], -1.0, 1.0)))
    jerk = np.linalg.norm(flight.jerk_world(t), axis=1)
    logger.info(
        f"max speed {speed.max():.2f}, |a| {np.linalg.norm(accel, axis=1).max():.2f}, "
        f"tilt {tilt_deg.max():.1f} deg, |j| {jerk.max():.2f}"
    )
    assert speed.max() < 1.1 * cfg.cruise_speed_mps
    assert np.linalg.norm(accel, axis=1).max() < 3.0
    assert tilt_deg.max() < 15.0
    assert jerk.max() < 3.0
    # No jumps: consecutive 5 ms accelerations differ by no more than the jerk bound allows.
    assert np.linalg.norm(np.diff(accel, axis=0), axis=1).max() <= jerk.max() * 0.005 * 1.001
    assert (
        np.abs(flight.world_t_body(t)[:, 2] - cfg.altitude_m).max() <= cfg.altitude_wobble_m + 0.01
    )
    # Yaw follows the path tangent within the wobble, away from the corners.
    corner_dist = np.abs(station[:, None] - path.station_m[None, 1:-1]).min(axis=1)
    away = corner_dist > 40.0
    yaw_err = np.degrees(np.abs(wrap(flight.yaw(t) - path.tangent_yaw_at(station))))
    assert yaw_err[away].max() <= cfg.yaw_wobble_deg + 0.05
    assert yaw_err.max() > 45.0  # and turns with it through the corners


def test_default_cruise_does_not_lock_frames_to_the_grid(path: PathPolyline) -> None:
    """At the default speed, 10 Hz frames sweep every along-track phase of a 0.5 m grid
    (at 5 m/s each frame of the cruise would sit on the same phase)."""
    for speed, locked in ((None, False), (5.0, True)):
        cfg = TrajectoryConfig(**({} if speed is None else {"cruise_speed_mps": speed}))
        traj = Trajectory.along(PathPolyline.from_world_xy([[0.0, 0.0], [400.0, 0.0]]), cfg)
        t = np.arange(traj.t0_s, traj.t1_s, 0.1)
        x = traj.world_t_body(t)[:, 0]
        cruise = np.abs(np.gradient(x, t) - cfg.cruise_speed_mps) < 0.01
        assert cruise.sum() > 300
        phase = np.mod(x[cruise] - x[cruise][0], 0.5)
        spread = np.minimum(phase, 0.5 - phase).std()
        assert (spread < 0.01) == locked, (speed, spread)


def test_tangent_heading_tracks_the_velocity_through_turns(path: PathPolyline) -> None:
    cfg = TrajectoryConfig(lateral_wander_m=0.0, yaw_wobble_deg=0.0, altitude_wobble_m=0.0)
    traj = Trajectory.along(path, cfg)
    t = np.arange(0.0, traj.t1_s, 0.01)
    vel = traj.velocity_world(t)
    moving = np.linalg.norm(vel[:, :2], axis=1) > 0.5
    err = np.degrees(np.abs(wrap(traj.yaw(t) - np.arctan2(vel[:, 1], vel[:, 0]))))
    assert err[moving].max() < 0.1
    _, lateral = traj.station_lateral(t)
    assert np.abs(lateral).max() < 0.5  # the corner cut is kept within wander + 0.5 m


def test_constant_heading_mode(path: PathPolyline) -> None:
    cfg = TrajectoryConfig(heading_deg=30.0, duration_s=90.0)
    traj = Trajectory.along(path, cfg)
    t = np.linspace(0.0, traj.t1_s, 3001)
    err_deg = np.degrees(np.abs(wrap(traj.yaw(t) - math.radians(30.0))))
    assert err_deg.max() <= cfg.yaw_wobble_deg + 0.01
    assert np.abs(traj.specific_force_body(t)[:, :2]).max() < 1e-9


def test_seeded_determinism(path: PathPolyline) -> None:
    cfg = TrajectoryConfig(duration_s=60.0, seed=5)
    t = np.linspace(0.0, 60.0, 601)
    a, b = Trajectory.along(path, cfg), Trajectory.along(path, cfg)
    assert np.array_equal(a.world_t_body(t), b.world_t_body(t))
    assert np.array_equal(a.yaw(t), b.yaw(t))
    c = Trajectory.along(path, dataclasses.replace(cfg, seed=6))
    assert np.abs(a.world_t_body(t) - c.world_t_body(t)).max() > 0.1


@pytest.mark.parametrize(
    "overrides",
    [
        {"cruise_speed_mps": -1.0},
        {"cruise_speed_mps": 0.0},
        {"accel_time_s": 0.0},
        {"hover_s": -1.0},
        {"lateral_wander_m": 5.0},
        {"lateral_wander_m": -0.1},
        {"altitude_wobble_m": 50.0},
        {"yaw_wobble_deg": -1.0},
        {"corner_radius_m": 0.0},
        {"heading_deg": math.nan},
        {"start_station_m": 100.0, "end_station_m": 50.0},
        {"duration_s": 5.0},
    ],
)
def test_bad_config_raises(overrides: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        TrajectoryConfig(**overrides)


def test_bad_inputs_raise(path: PathPolyline, flight: Trajectory) -> None:
    with pytest.raises(ValueError, match="stations"):
        Trajectory.along(path, TrajectoryConfig(end_station_m=path.length_m + 10.0))
    with pytest.raises(ValueError, match="stations"):
        Trajectory.along(path, TrajectoryConfig(start_station_m=path.length_m + 1.0))
    u_turn = PathPolyline.from_world_xy([[0.0, 0.0], [100.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="turns by more than"):
        Trajectory.along(u_turn, TrajectoryConfig())
    with pytest.raises(ValueError, match="times"):
        flight.world_t_body(flight.t1_s + 1.0)
    with pytest.raises(ValueError, match="rate_hz"):
        simulate_imu(flight, 0.0)
    with pytest.raises(ValueError, match="gyroscope_noise_density"):
        ImuSpec(-1.0, 0.0, 0.0, 0.0)
