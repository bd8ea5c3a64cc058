"""The simulated trajectory against independent truth: finite differences, the path, the config."""

from __future__ import annotations

import dataclasses
import logging
import math

import gtsam
import numpy as np
import numpy.typing as npt
import pytest

from geonav.geo.path import PathPolyline
from replay.sim.trajectory import GRAVITY_MPS2, Trajectory, TrajectoryConfig

logger = logging.getLogger(__name__)


def wrap(angle: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * angle))


def accel_world(traj: Trajectory, t_s: npt.ArrayLike) -> np.ndarray:
    """World-frame acceleration without gravity (N, 3) [m/s^2]: the position spline's second
    derivative, from which the attitude and the specific force are built."""
    return traj._eval(t_s, 2)[:, :3]


def jerk_world(traj: Trajectory, t_s: npt.ArrayLike) -> np.ndarray:
    """World-frame jerk (N, 3) [m/s^3]: the position spline's third derivative."""
    return traj._eval(t_s, 3)[:, :3]


def station_lateral(traj: Trajectory, t_s: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Along-track station (N,) [m] and lateral offset (N,) [m, + left] on the planned path."""
    xy = traj.world_t_body(t_s)[:, :2]
    parts = [traj.path.project(xy[i : i + 1024]) for i in range(0, len(xy), 1024)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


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
    assert np.abs(accel_world(flight, t) - (p_p - 2 * p_0 + p_m) / h**2).max() < 1e-5
    h = 1e-2
    a_m, a_p = accel_world(flight, t - h), accel_world(flight, t + h)
    assert np.abs(jerk_world(flight, t) - (a_p - a_m) / (2 * h)).max() < 1e-3


def test_specific_force_is_thrust_along_body_z(flight: Trajectory) -> None:
    t = np.linspace(0.0, flight.t1_s, 2001)
    f = flight.specific_force_body(t)
    assert np.abs(f[:, :2]).max() < 1e-9
    thrust = accel_world(flight, t) + np.array([0.0, 0.0, GRAVITY_MPS2])
    assert np.allclose(f[:, 2], np.linalg.norm(thrust, axis=1), atol=1e-9)
    rot = flight.world_R_body(t)
    assert np.allclose(np.einsum("nji,njk->nik", rot, rot), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(rot), 1.0)


def test_starts_and_ends_at_rest_on_the_path(path: PathPolyline, flight: Trajectory) -> None:
    cfg = flight.config
    for t_end in (flight.t0_s, flight.t1_s):
        assert np.abs(flight.velocity_world(t_end)).max() < 1e-6
        assert np.abs(accel_world(flight, t_end)).max() < 1e-6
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
    end_station, _ = station_lateral(full, full.t1_s)
    assert end_station[0] == pytest.approx(path.length_m, abs=1e-6)
    assert full.world_t_body(full.t1_s)[0, 2] == pytest.approx(cfg.altitude_m, abs=1e-9)


def test_stays_near_the_path_within_speed_tilt_and_jerk_bounds(
    path: PathPolyline, flight: Trajectory
) -> None:
    cfg = flight.config
    t = np.arange(0.0, flight.t1_s, 0.005)
    station, lateral = station_lateral(flight, t)
    logger.info(f"max |lateral| {np.abs(lateral).max():.2f} m")
    assert np.abs(lateral).max() < cfg.lateral_wander_m + 0.5
    assert np.abs(lateral).max() > 0.5 * cfg.lateral_wander_m  # it does wander
    assert station[-1] > 500.0  # both corners flown
    speed = np.linalg.norm(flight.velocity_world(t), axis=1)
    accel = accel_world(flight, t)
    rot = flight.world_R_body(t)
    tilt_deg = np.degrees(np.arccos(np.clip(rot[:, 2, 2], -1.0, 1.0)))
    jerk = np.linalg.norm(jerk_world(flight, t), axis=1)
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
    _, lateral = station_lateral(traj, t)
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
