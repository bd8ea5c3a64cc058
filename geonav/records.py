"""Measurement records that cross module boundaries.

The navigator consumes these; `replay` reads flight logs into them. Times are
integer nanoseconds on the log's one clock; vectors are in the body frame
(FLU) unless the name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

I64Array = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


def _check_rows(name: str, arr: npt.NDArray[np.generic], n: int, cols: int) -> None:
    if arr.shape != (n, cols):
        raise ValueError(f"{name} must have shape ({n}, {cols}), got {arr.shape}")


@dataclass(frozen=True, slots=True)
class ImuBlock:
    """A run of IMU samples, body frame.

    Shape:
        t_ns: (N,) int64, strictly increasing. gyro_radps, accel_mps2: (N, 3).
    """

    t_ns: I64Array
    """Sample times [ns]."""
    gyro_radps: FloatArray
    """Angular rate [rad/s]."""
    accel_mps2: FloatArray
    """Specific force [m/s^2] (reads +g upwards at rest)."""

    def __post_init__(self) -> None:
        n = len(self.t_ns)
        _check_rows("gyro_radps", self.gyro_radps, n, 3)
        _check_rows("accel_mps2", self.accel_mps2, n, 3)

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One camera image; `image_gray_u8` is None when the frame is marked bad."""

    t_ns: int
    """Exposure time [ns]."""
    image_gray_u8: npt.NDArray[np.uint8] | None
    """Greyscale image (H, W), or None for a bad frame."""
    bad_reason: str = ""
    """Why the frame is bad (empty when it is good)."""

    @property
    def ok(self) -> bool:
        """True when the frame has an image."""
        return self.image_gray_u8 is not None


@dataclass(frozen=True, slots=True)
class AltitudeBlock:
    """Barometric or altimeter altitude samples.

    Shape:
        t_ns, altitude_m: (N,).
    """

    t_ns: I64Array
    """Sample times [ns]."""
    altitude_m: FloatArray
    """Altitude of the body above the map's ground plane (world z) [m]."""

    def __post_init__(self) -> None:
        if self.altitude_m.shape != self.t_ns.shape:
            raise ValueError(f"altitude_m shape {self.altitude_m.shape} != t_ns {self.t_ns.shape}")


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """True states (EuRoC's state_groundtruth_estimate0).

    Shape:
        t_ns: (N,). world_t_body, velocity_world_mps, bias_gyro_radps, bias_accel_mps2:
        (N, 3). world_quat_wxyz_body: (N, 4), Hamilton, w first.
    """

    t_ns: I64Array
    """Times [ns]."""
    world_t_body: FloatArray
    """Body position in the world frame [m]."""
    world_quat_wxyz_body: FloatArray
    """Body orientation in the world frame (world_R_body), w first."""
    velocity_world_mps: FloatArray
    """Body velocity in the world frame [m/s]."""
    bias_gyro_radps: FloatArray
    """Gyroscope bias [rad/s]."""
    bias_accel_mps2: FloatArray
    """Accelerometer bias [m/s^2]."""

    def __post_init__(self) -> None:
        n = len(self.t_ns)
        _check_rows("world_t_body", self.world_t_body, n, 3)
        _check_rows("world_quat_wxyz_body", self.world_quat_wxyz_body, n, 4)
        _check_rows("velocity_world_mps", self.velocity_world_mps, n, 3)
        _check_rows("bias_gyro_radps", self.bias_gyro_radps, n, 3)
        _check_rows("bias_accel_mps2", self.bias_accel_mps2, n, 3)

    def __len__(self) -> int:
        return len(self.t_ns)
