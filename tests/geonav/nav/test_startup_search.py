"""geonav.nav.startup_search: start-up from a hand-held start with an x-up, strongly biased IMU."""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from factors.backend import FixedLagBackend, FixedLagConfig, Isam2Backend, IsamConfig
from factors.imu import ImuNoise
from geonav.geo.path import PathPolyline
from geonav.nav.config import AlignmentConfig, FuseConfig
from geonav.nav.fix_stream import fuse_fixes
from geonav.nav.startup_search import rotated, start_bias_noise
from geonav.records import FusionResult
from replay.sim.fix_flight import FixFlight, fix_flight
from replay.sim.handheld import HandHeldStart, imu_rotation
from replay.sim.imu import IMU_PRESETS
from replay.sim.trajectory import Trajectory, TrajectoryConfig

HELD_S = 15.0
GAP_S = (45.0, 55.0)  # fixes withheld


Flight = FixFlight


def flight(fix_noise_m: float = 0.1) -> Flight:
    """15 s shaken by hand, then an L of 180 m; ADIS16448 mounted x-up with turn-on biases
    of 0.05 rad/s and 0.25 m/s^2 sigma per axis; fixes at 1 Hz, sigma 0.1 m, a 10 s gap."""
    traj = Trajectory.along(
        PathPolyline.from_world_xy([[0.0, 0.0], [120.0, 0.0], [120.0, 60.0]]),
        TrajectoryConfig(seed=5, altitude_m=30.0),
    )
    motion = HandHeldStart(traj, HELD_S, seed=11)
    spec = replace(IMU_PRESETS["adis16448"], gyro_bias_init_radps=0.05, accel_bias_init_mps2=0.25)
    t_s = np.arange(1.0, motion.t1_s, 1.0)
    t_s = t_s[~((t_s > GAP_S[0]) & (t_s < GAP_S[1]))]
    x_up = imu_rotation("x-up")
    return fix_flight(motion, spec, t_s, fix_noise_m, 3, 13, body_R_imu=x_up, stated_sigma_m=0.1)


@pytest.fixture(scope="module")
def held() -> Flight:
    return flight()


def fused(f: Flight, mode: str, config: FuseConfig | None = None) -> FusionResult:
    return fuse_fixes(
        f.imu, f.fixes, f.altitude, f.noise, mode, config=config, body_T_imu=f.body_T_imu
    )


def horizontal(f: Flight, res: FusionResult) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal error (K,) [m] and NEES (K,) of each keyframe against the truth."""
    err = res.world_t_body[:, :2] - f.motion.world_t_body(res.t_ns * 1e-9)[:, :2]
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(res.cov_enu_m2[:, :2, :2]), err)
    return np.hypot(*err.T), nees


def test_a_hand_held_start_with_an_x_up_biased_imu_starts_consistent_and_tracks(
    held: Flight, caplog: Any
) -> None:
    with caplog.at_level(logging.INFO, logger="geonav"):
        online = fused(held, "online")
    al = online.alignment
    # Solved again as the buffer grew (from zero bias, once, it lands in a wrong minimum).
    assert al.consistent and al.tries > 3
    assert any("initial heading" in r.getMessage() for r in caplog.records)
    # The start-up found the gyro bias (0.05 rad/s per axis, IMU frame) from nothing.
    t_imu = held.imu.t_ns
    k = int(np.searchsorted(online.t_ns, al.aligned_t_ns))
    truth = held.bias_gyro_radps[int(np.searchsorted(t_imu, online.t_ns[k]))]
    error = np.abs(online.bias_gyro_radps[k] - truth)
    assert np.abs(truth).max() > 0.1  # a bias worth finding
    # The axes that tilt (IMU y, z) from gravity; the vertical one (IMU x) from the heading.
    assert error[1:].max() < 0.002 and error[0] < 0.03
    err, nees = horizontal(held, online)
    assert len(err) == len(online.t_ns) and np.all(np.isfinite(err))
    assert float(np.sqrt(np.mean(err**2))) < 2.0  # 1.2-1.3 m: the gap right after take-off
    assert err.max() < 15.0  # 10 m at that gap's end
    offline = fused(held, "offline")
    err, nees = horizontal(held, offline)
    assert float(np.sqrt(np.mean(err**2))) < 0.2
    assert float(nees.mean()) < 3.0  # 2 for a consistent estimate


def test_a_start_up_that_never_becomes_consistent_is_taken_late_and_said_so(
    caplog: Any,
) -> None:
    # Fixes scattered by 1 m but declared at 0.1 m: no solution passes its chi-square test.
    f = flight(fix_noise_m=1.0)
    cfg = FuseConfig(alignment=AlignmentConfig(max_startup_s=33.0))
    with caplog.at_level(logging.INFO, logger="geonav"):
        res = fused(f, "online", cfg)
    al = res.alignment
    assert not al.consistent and al.tries > 1
    assert (al.aligned_t_ns - al.t_ns) * 1e-9 >= 33.0
    assert any(
        r.levelno == logging.WARNING and "inconsistent" in r.getMessage() for r in caplog.records
    )
    assert any("not consistent after" in r.getMessage() for r in caplog.records)
    assert np.all(np.isfinite(res.world_t_body))  # a pose for every keyframe all the same


def test_rotated_turns_the_solution_about_the_first_position() -> None:
    v = gtsam.Values()
    p0, p1 = np.array([1.0, 2.0, 3.0]), np.array([4.0, 2.0, 5.0])
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3.Ypr(0.1, 0.2, 0.3), p0))
    v.insert(X(1), gtsam.Pose3(gtsam.Rot3.Ypr(0.4, 0.0, 0.0), p1))
    for k in range(2):
        v.insert(V(k), np.array([1.0, 0.0, 0.5]))
        v.insert(B(k), gtsam.imuBias.ConstantBias(np.ones(3), np.ones(3)))
    out = rotated(v, 2, math.pi / 2)
    np.testing.assert_allclose(out.atPose3(X(0)).translation(), p0, atol=1e-12)
    np.testing.assert_allclose(out.atPose3(X(1)).translation(), [1.0, 5.0, 5.0], atol=1e-12)
    np.testing.assert_allclose(out.atVector(V(1)), [0.0, 1.0, 0.5], atol=1e-12)
    assert out.atPose3(X(1)).rotation().yaw() == pytest.approx(0.4 + math.pi / 2)
    assert out.atPose3(X(0)).rotation().pitch() == pytest.approx(0.2)
    np.testing.assert_allclose(out.atConstantBias(B(1)).vector(), np.ones(6))


def test_the_start_gyro_bias_prior_admits_large_turn_on_biases_unless_measured_at_rest() -> None:
    noise = ImuNoise(1e-3, 1e-4, 1e-2, 1e-3)
    acfg = AlignmentConfig()
    moving = start_bias_noise(noise, acfg, static=False).sigmas()
    accel = [noise.accel_bias_init_sigma_mps2] * 3
    np.testing.assert_allclose(moving, accel + [0.1] * 3)
    at_rest = start_bias_noise(noise, acfg, static=True).sigmas()
    np.testing.assert_allclose(at_rest, accel + [noise.gyro_bias_init_sigma_radps] * 3)


def chain_step(backend: FixedLagBackend, k: int) -> None:
    g = gtsam.NonlinearFactorGraph()
    unit = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    if k == 0:
        g.add(gtsam.PriorFactorVector(V(0), np.zeros(3), unit))
    else:
        g.add(gtsam.BetweenFactorVector(V(k - 1), V(k), np.ones(3), unit))
    values = gtsam.Values()
    values.insert(V(k), np.full(3, float(k)))
    backend.add(g, values, {V(k): float(k)})
    backend.update()


def test_a_held_fixed_lag_smoother_marginalizes_nothing_until_the_hold_ends() -> None:
    backend = FixedLagBackend(FixedLagConfig(lag_s=2.0, marginalize_every_s=0.0))
    backend.hold(8.0)
    for k in range(8):
        chain_step(backend, k)
    kept = {int(key) for key in backend.smoother.timestamps().keys()}
    assert kept == {V(k) for k in range(8)}  # 8 s of a 2 s lag
    for k in range(8, 16):
        chain_step(backend, k)
    kept = {int(key) for key in backend.smoother.timestamps().keys()}
    assert V(0) not in kept and V(15) in kept and len(kept) <= 4
    np.testing.assert_allclose(backend.estimate([V(15)]).atVector(V(15)), np.full(3, 15.0))


def test_per_type_relinearization_thresholds_refuse_unknown_symbols() -> None:
    values = gtsam.Values()
    values.insert(gtsam.symbol("p", 1), np.zeros(3))
    with pytest.raises(ValueError, match=r"p1.*rotation_relinearize_threshold"):
        Isam2Backend().add(gtsam.NonlinearFactorGraph(), values)
    backend = Isam2Backend(IsamConfig(rotation_relinearize_threshold=None))
    g = gtsam.NonlinearFactorGraph()
    g.add(
        gtsam.PriorFactorVector(gtsam.symbol("p", 1), np.ones(3), gtsam.noiseModel.Unit.Create(3))
    )
    backend.add(g, values)
    backend.update()
    np.testing.assert_allclose(backend.estimate().atVector(gtsam.symbol("p", 1)), np.ones(3))
