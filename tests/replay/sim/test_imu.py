"""The simulated IMU against independent truth: GTSAM preintegration, and the noise statistics
the IMU spec promises."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest

from replay.sim.imu import IMU_PRESETS, ImuSpec, preintegrate_windows, simulate_imu
from replay.sim.trajectory import GRAVITY_MPS2, Trajectory

RATE_HZ = 200.0

logger = logging.getLogger(__name__)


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
def test_error_growth_is_within_25_percent_of_the_noise_densities(
    flight: Trajectory, spec: ImuSpec
) -> None:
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


def test_bad_inputs_raise(flight: Trajectory) -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        simulate_imu(flight, 0.0)
    with pytest.raises(ValueError, match="gyroscope_noise_density"):
        ImuSpec(-1.0, 0.0, 0.0, 0.0)
