"""A simulated flight as the fuser takes it: IMU samples, altitude and 2-D fixes.

No images: the fixes are the true horizontal position plus white noise, at the times
given. For the fuser's and the start-up's studies (`bench/startup.py`, the tests of
`geonav.nav`), where the localizer is not the subject.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from factors.imu import ImuNoise
from geonav.records import AltitudeBlock, FixTable, ImuBlock
from replay.sim.imu import ImuSpec, in_imu_frame, simulate_imu

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FixFlight:
    """The streams of one simulated flight and the truth behind them."""

    motion: Any
    """The vehicle's motion (`Trajectory` or `HandHeldStart`): the truth."""
    imu: ImuBlock
    """IMU samples in the IMU's frame."""
    altitude: AltitudeBlock
    """Altitude samples (true altitude plus white noise)."""
    noise: ImuNoise
    """The IMU's noise model."""
    fixes: FixTable
    """2-D fixes: the true position plus white noise."""
    body_T_imu: FloatArray
    """The IMU's mount, 4x4."""
    bias_gyro_radps: FloatArray
    """The true gyro bias per IMU sample (N, 3)."""
    bias_accel_mps2: FloatArray
    """The true accelerometer bias per IMU sample (N, 3)."""
    fix_rmse_m: float
    """RMS of the fixes' horizontal noise as drawn [m]."""


def fix_flight(
    motion: Any,
    spec: ImuSpec,
    fix_t_s: npt.ArrayLike,
    fix_sigma_m: float,
    imu_seed: int,
    noise_seed: int,
    body_R_imu: FloatArray | None = None,
    imu_rate_hz: float = 200.0,
    altitude_period_ns: int = 40_000_000,
    altitude_sigma_m: float = 0.3,
    stated_sigma_m: float | None = None,
) -> FixFlight:
    """Simulate the IMU along `motion`, and fixes at `fix_t_s` and altitude every 40 ms.

    The fixes' noise is drawn first, then the altitude's, from one generator seeded
    with `noise_seed`. The fixes state `stated_sigma_m` (None: `fix_sigma_m`, the truth).
    """
    samples = simulate_imu(motion, imu_rate_hz, spec, seed=imu_seed)
    body_T_imu = np.eye(4)
    if body_R_imu is not None:
        samples = in_imu_frame(samples, body_R_imu)
        body_T_imu[:3, :3] = body_R_imu
    rng = np.random.default_rng(noise_seed)
    t_s = np.asarray(fix_t_s, dtype=np.float64)
    t_ns = np.round(t_s * 1e9).astype(np.int64)
    truth = motion.world_t_body(t_ns * 1e-9)[:, :2]
    xy = truth + rng.normal(0, fix_sigma_m, (len(t_ns), 2))
    t_alt = np.arange(0, int(motion.t1_s * 1e9), altitude_period_ns, dtype=np.int64)
    alt = motion.world_t_body(t_alt * 1e-9)[:, 2] + rng.normal(0, altitude_sigma_m, len(t_alt))
    return FixFlight(
        motion,
        ImuBlock(samples.t_ns, samples.gyro_radps, samples.accel_mps2),
        AltitudeBlock(t_alt, alt),
        spec.noise(),
        FixTable.from_xy(t_ns, xy, fix_sigma_m if stated_sigma_m is None else stated_sigma_m),
        body_T_imu,
        samples.bias_gyro_radps,
        samples.bias_accel_mps2,
        float(np.sqrt(np.mean(np.sum((xy - truth) ** 2, axis=1)))) if len(xy) else 0.0,
    )
