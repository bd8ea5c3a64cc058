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

import numpy as np

from geonav.geo.path import PathPolyline
from replay.sim.imu import IMU_PRESETS, preintegrate_windows, simulate_imu
from replay.sim.trajectory import Trajectory, TrajectoryConfig

CORNERS_XY = [[0.0, 0.0], [300.0, 0.0], [300.0, 200.0], [100.0, 250.0]]
"""Vertices of the path [m]: a 90 deg and a 76 deg corner (as the simulator's tests fly)."""
RATE_HZ = 200.0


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
