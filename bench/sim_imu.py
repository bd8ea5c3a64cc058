"""The simulator's IMU against GTSAM preintegration: the figures the flights issue asks for.

Over a 2-minute flight with two corners, every 1 s window is preintegrated with
gtsam from the true state and compared with the true next state (noise-free
IMU); with the adis16448 preset, the spread of the errors is compared with what
the noise densities predict. Prints one JSON object.
Run: `.venv/bin/python bench/sim_imu.py`.
"""

from __future__ import annotations

import json
import math
import sys
import time

import gtsam
import numpy as np

from geonav.geo.path import PathPolyline
from replay.sim.imu import IMU_PRESETS, ImuSamples, simulate_imu
from replay.sim.trajectory import GRAVITY_MPS2, Trajectory, TrajectoryConfig

CORNERS_XY = [[0.0, 0.0], [300.0, 0.0], [300.0, 200.0], [100.0, 250.0]]
"""Vertices of the path [m]: a 90 deg and a 76 deg corner (as the simulator's tests fly)."""
RATE_HZ = 200.0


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


def main() -> int:
    t0 = time.perf_counter()
    traj = Trajectory.along(
        PathPolyline.from_world_xy(CORNERS_XY), TrajectoryConfig(duration_s=120.0)
    )
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    clean = simulate_imu(traj, RATE_HZ, IMU_PRESETS["none"])
    imu_s = time.perf_counter() - t0
    dp, dr, dv = preintegrate_windows(traj, clean)
    spec = IMU_PRESETS["adis16448"]
    noisy = simulate_imu(traj, RATE_HZ, spec, seed=1)
    _, nr, nv = preintegrate_windows(traj, noisy, remove_bias=True)
    rot_expected = spec.gyroscope_noise_density * math.sqrt(1.0)
    vel_expected = spec.accelerometer_noise_density * math.sqrt(1.0)
    result = {
        "bench": "sim_imu",
        "flight_s": traj.t1_s,
        "windows": len(dp),
        "noise_free_max_position_error_m": float(np.linalg.norm(dp, axis=1).max()),
        "noise_free_max_rotation_error_deg": float(np.degrees(np.linalg.norm(dr, axis=1).max())),
        "noise_free_max_velocity_error_mps": float(np.linalg.norm(dv, axis=1).max()),
        "adis16448_rotation_error_std_over_predicted": float(nr.std(axis=0).mean() / rot_expected),
        "adis16448_vertical_velocity_error_std_over_predicted": float(
            nv[:, 2].std() / vel_expected
        ),
        "trajectory_build_s": round(build_s, 3),
        "imu_simulation_s": round(imu_s, 3),
    }
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
