"""A long flight of fixes as sensor events: level circles, a perfect IMU, 1 Hz fixes.

For studies of the fuser over hours (memory, consistency), where rendering frames would
cost more than the question: the vehicle flies circles of `RADIUS_M` at `SPEED_MPS`,
level, from the origin heading east; the IMU reads the exact rate and specific force; a
fix every second says the position with 0.5 m and the heading with 0.01 rad of seeded
noise (what it claims, too).
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from factors.imu import ImuNoise
from geonav.nav.events import Event, ImuSample, PositionFix, merge_events

SPEED_MPS = 5.0
"""Ground speed [m/s]."""
RATE_RADPS = 0.05
"""Turn rate [rad/s]: a circle of 100 m radius, once in about two minutes."""
FIX_SIGMA_M = 0.5
"""Position noise of a fix, each axis [m]."""
FIX_YAW_SIGMA_RAD = 0.01
"""Heading noise of a fix [rad]."""
NOISE = ImuNoise(
    gyro_noise_density_radps_rthz=1e-4,
    gyro_random_walk_radps2_rthz=1e-5,
    accel_noise_density_mps2_rthz=1e-3,
    accel_random_walk_mps3_rthz=1e-4,
)
"""The IMU noise the fuser is told (the samples themselves are exact)."""


def truth_xy(t_s: float) -> tuple[float, float]:
    """The true position at `t_s` (world, ENU) [m]."""
    r = SPEED_MPS / RATE_RADPS
    return r * math.sin(RATE_RADPS * t_s), r * (1.0 - math.cos(RATE_RADPS * t_s))


def circling(duration_s: float, imu_hz: int = 50, seed: int = 0) -> Iterator[Event]:
    """IMU samples at `imu_hz` and fixes at 1 Hz (from 1 s on), merged in time order."""
    rng = np.random.default_rng(seed)
    gyro = np.array([0.0, 0.0, RATE_RADPS])
    accel = np.array([0.0, SPEED_MPS * RATE_RADPS, 9.81])  # centripetal, to the body's left
    n_imu = int(duration_s * imu_hz) + 1
    imu = (ImuSample(i * 1_000_000_000 // imu_hz, gyro, accel) for i in range(n_imu))
    cov = np.eye(2) * FIX_SIGMA_M**2

    def fixes() -> Iterator[PositionFix]:
        for s in range(1, int(duration_s)):
            x, y = truth_xy(s)
            xy = (x + rng.normal(0, FIX_SIGMA_M), y + rng.normal(0, FIX_SIGMA_M))
            yaw = math.remainder(RATE_RADPS * s + rng.normal(0, FIX_YAW_SIGMA_RAD), 2 * math.pi)
            yield PositionFix(s * 1_000_000_000, xy, cov, yaw, FIX_YAW_SIGMA_RAD)

    return merge_events(imu, fixes())
