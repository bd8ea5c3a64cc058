"""factors.imu: noise from an EuRoC spec, preintegration against GTSAM's scenarios."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from factors.imu import (
    ImuNoise,
    ImuStream,
    attitude_from_gravity,
    bias_prior_factor,
    combined_imu_factor,
    preintegration_params,
)

EUROC = {  # EuRoC MAV imu0/sensor.yaml (ADIS16448)
    "gyroscope_noise_density": 1.6968e-04,
    "gyroscope_random_walk": 1.9393e-05,
    "accelerometer_noise_density": 2.0000e-3,
    "accelerometer_random_walk": 3.0000e-3,
    "rate_hz": 200,
}


def test_from_euroc_reads_the_four_keys() -> None:
    noise = ImuNoise.from_euroc(EUROC, integration_sigma=1e-2)
    assert noise.gyro_noise_density_radps_rthz == 1.6968e-04
    assert noise.gyro_random_walk_radps2_rthz == 1.9393e-05
    assert noise.accel_noise_density_mps2_rthz == 2.0e-3
    assert noise.accel_random_walk_mps3_rthz == 3.0e-3
    assert noise.integration_sigma == 1e-2
    with pytest.raises(ValueError, match="lacks gyroscope_random_walk"):
        ImuNoise.from_euroc({k: v for k, v in EUROC.items() if k != "gyroscope_random_walk"})
    with pytest.raises(ValueError, match="expected a number"):
        ImuNoise.from_euroc({**EUROC, "accelerometer_noise_density": "abc"})
    with pytest.raises(ValueError, match="finite"):
        ImuNoise(gyro_noise_density_radps_rthz=-1.0)


def test_params_are_enu_and_continuous_time() -> None:
    noise = ImuNoise.from_euroc(EUROC)
    p = preintegration_params(noise, gravity_mps2=9.81)
    assert np.allclose(p.n_gravity, [0.0, 0.0, -9.81])
    assert np.allclose(p.getGyroscopeCovariance(), np.eye(3) * 1.6968e-04**2)
    assert np.allclose(p.getBiasAccCovariance(), np.eye(3) * 3.0e-3**2)
    # White gyro noise of density s integrates to an attitude random walk s^2 T.
    pim = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias())
    for _ in range(400):
        pim.integrateMeasurement(np.array([0, 0, 9.81]), np.zeros(3), 1 / 200)
    rot_var = np.diag(pim.preintMeasCov())[0:3]
    assert np.allclose(rot_var, 1.6968e-04**2 * 2.0, rtol=0.01)
    bias_acc_var = np.diag(pim.preintMeasCov())[9:12]
    assert np.allclose(bias_acc_var - bias_acc_var[0], 0)
    assert bias_acc_var[0] == pytest.approx(3.0e-3**2 * 2.0, rel=0.05)


@pytest.mark.parametrize(
    "body_T_imu",
    [
        None,
        gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.2, 2.0), np.array([0.1, -0.05, 0.2])),
    ],
)
def test_preintegration_predicts_a_constant_twist_scenario(body_T_imu: gtsam.Pose3 | None) -> None:
    # A climbing turn; the IMU reads exactly what the scenario says, in its own frame.
    omega_b, vel_b = np.array([0.05, -0.02, 0.3]), np.array([8.0, 0.5, 1.0])
    start = gtsam.Pose3(gtsam.Rot3.Ypr(1.0, 0.05, -0.1), np.array([5.0, 6.0, 40.0]))
    scenario = gtsam.ConstantTwistScenario(omega_b, vel_b, start)
    params = preintegration_params(ImuNoise.from_euroc(EUROC), body_T_imu, 9.81)
    body_params = preintegration_params(ImuNoise.from_euroc(EUROC), None, 9.81)
    runner = gtsam.ScenarioRunner(scenario, body_params, 1 / 200, gtsam.imuBias.ConstantBias())
    n, dt = 2000, 1 / 200  # 10 s
    t = np.arange(n + 1) * dt
    gyro = np.array([scenario.omega_b(ti) for ti in t])
    accel = np.array([runner.actualSpecificForce(ti) for ti in t])  # body frame
    if body_T_imu is not None:
        r_bi = body_T_imu.rotation().matrix()
        lever = body_T_imu.translation()
        # At the IMU: the body's specific force plus the centripetal term, in IMU axes.
        accel = (accel + np.cross(gyro, np.cross(gyro, lever))) @ r_bi
        gyro = gyro @ r_bi
    stream = ImuStream(np.round(t * 1e9).astype(np.int64), gyro, accel)
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    stream.integrate(pim, 0, round(10 * 1e9))
    pred = pim.predict(scenario.navState(0.0), gtsam.imuBias.ConstantBias())
    truth = scenario.navState(10.0)
    assert np.linalg.norm(pred.position() - truth.position()) < 1e-3  # of 80 m travelled
    assert np.linalg.norm(pred.velocity() - truth.velocity()) < 2e-4
    rot_err = gtsam.Rot3.Logmap(truth.attitude().between(pred.attitude()))
    assert np.linalg.norm(rot_err) < 1e-6


def test_partial_spans_add_up_to_the_whole() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(201, dtype=np.int64) * 5_000_000
    stream = ImuStream(t, rng.normal(0, 0.1, (201, 3)), rng.normal(0, 1, (201, 3)) + [0, 0, 9.81])
    p = preintegration_params(ImuNoise())
    whole = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias())
    stream.integrate(whole, 1_234_567, 987_654_321)
    parts = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias())
    steps = stream.integrate(parts, 1_234_567, 500_000_001)
    steps += stream.integrate(parts, 500_000_001, 987_654_321)
    assert steps == 198 + 1  # the interval cut at 0.5 s counts twice
    assert parts.deltaTij() == pytest.approx(whole.deltaTij()) == pytest.approx(0.986419754)
    assert np.allclose(parts.deltaPij(), whole.deltaPij(), atol=1e-12)
    with pytest.raises(ValueError, match="inside the IMU"):
        stream.integrate(parts, 0, 2_000_000_000)


def test_attitude_from_gravity_round_trips() -> None:
    for yaw, pitch, roll in ((0.0, 0.1, -0.2), (2.0, -0.4, 0.3)):
        rot = gtsam.Rot3.Ypr(yaw, pitch, roll)
        f_body = rot.matrix().T @ np.array([0.0, 0.0, 9.81])
        est = attitude_from_gravity(f_body, yaw)
        assert gtsam.Rot3.Logmap(rot.between(est)) == pytest.approx(np.zeros(3), abs=1e-12)
    with pytest.raises(ValueError):
        attitude_from_gravity(np.zeros(3))


def test_bias_prior_and_combined_factor() -> None:
    noise = ImuNoise(gyro_bias_init_sigma_radps=1e-3, accel_bias_init_sigma_mps2=0.05)
    prior = bias_prior_factor(3, noise)
    v = gtsam.Values()
    v.insert(3, gtsam.imuBias.ConstantBias(np.array([0.05, 0, 0]), np.zeros(3)))
    assert 2 * prior.error(v) == pytest.approx(1.0)  # one sigma on accel x
    pim = gtsam.PreintegratedCombinedMeasurements(
        preintegration_params(noise), gtsam.imuBias.ConstantBias()
    )
    pim.integrateMeasurement(np.array([0, 0, 9.81]), np.zeros(3), 0.01)
    f = combined_imu_factor(1, 2, 4, 5, 3, 6, pim)
    assert list(f.keys()) == [1, 2, 4, 5, 3, 6]
    assert math.isfinite(f.error(_zero_values()))


def _zero_values() -> gtsam.Values:
    v = gtsam.Values()
    for k in (1, 4):
        v.insert(k, gtsam.Pose3())
    for k in (2, 5):
        v.insert(k, np.zeros(3))
    for k in (3, 6):
        v.insert(k, gtsam.imuBias.ConstantBias())
    return v


def test_a_stream_fed_sample_by_sample_integrates_as_one_given_all_at_once() -> None:
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.integers(4_000_000, 6_000_000, 300)).astype(np.int64)
    gyro, accel = rng.normal(0, 0.5, (300, 3)), rng.normal(0, 1, (300, 3)) + [0, 0, 9.81]
    whole = ImuStream(t, gyro, accel)
    fed = ImuStream()
    for i in range(300):
        fed.append(int(t[i]), gyro[i], accel[i])
    params = preintegration_params(ImuNoise(1e-3, 1e-4, 1e-2, 1e-3))
    pims = []
    for s in (whole, fed):
        pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
        s.integrate(pim, int(t[3]) + 1_000, int(t[-5]) - 7)
        pims.append(pim)
    assert np.allclose(pims[0].deltaRij().matrix(), pims[1].deltaRij().matrix(), atol=1e-14)
    assert np.allclose(pims[0].deltaVij(), pims[1].deltaVij(), atol=1e-12)
    fed.drop_before(int(t[100]) + 1)  # keeps the sample at or before the span's start
    assert fed.t0_ns == t[100] and len(fed) == 200
    with pytest.raises(ValueError, match="inside"):
        fed.integrate(pims[1], int(t[99]), int(t[120]))
    with pytest.raises(ValueError, match="increase"):
        fed.append(int(t[-1]), gyro[0], accel[0])
