"""factors: everything GTSAM.

Pose, IMU, odometry and altitude factors and the iSAM2 / batch / fixed-lag
back ends. This package imports numpy and gtsam only.

- `factors.kernel_pose`: `KernelPoseFactor` (a fix on x, y, yaw of a Pose3) and `gate`.
- `factors.fix_error`: fixes whose correlated error is a Gauss-Markov state.
- `factors.imu`: `ImuNoise` (EuRoC spec), GTSAM combined preintegration, `ImuStream`.
- `factors.odometry`: relative-pose factors, general and planar.
- `factors.altitude`: a prior on world z.
- `factors.backend`: the `Backend` interface; `FixedLagBackend` (online default),
  `Isam2Backend`, `BatchBackend`; recovery from indeterminate systems.
- `factors.noise_models`: body-frame Pose3 covariance <-> world ENU.
"""

from __future__ import annotations

import logging

from factors.altitude import altitude_factor
from factors.backend import Backend, BatchBackend, FixedLagBackend, Isam2Backend
from factors.backend_config import BatchConfig, FixedLagConfig, IsamConfig
from factors.errors import DegenerateCovarianceError, FactorsError, IndeterminateSystemError
from factors.fix_error import error_chain, error_prior, fix_with_error
from factors.imu import ImuNoise, ImuStream, preintegration_params
from factors.kernel_pose import GateResult, KernelPoseFactor, gate, heading_with_altitude
from factors.odometry import odometry_factor, planar_odometry_factor
from factors.recovery import RecoveryConfig

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = [
    "Backend",
    "BatchBackend",
    "BatchConfig",
    "DegenerateCovarianceError",
    "FactorsError",
    "FixedLagBackend",
    "FixedLagConfig",
    "GateResult",
    "ImuNoise",
    "ImuStream",
    "IndeterminateSystemError",
    "Isam2Backend",
    "IsamConfig",
    "KernelPoseFactor",
    "RecoveryConfig",
    "altitude_factor",
    "error_chain",
    "error_prior",
    "fix_with_error",
    "gate",
    "heading_with_altitude",
    "odometry_factor",
    "planar_odometry_factor",
    "preintegration_params",
]
