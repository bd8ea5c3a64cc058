"""IMU preintegration: noise parameters, GTSAM's combined factor, integration over a span.

The IMU spec is continuous time, as EuRoC's ``sensor.yaml`` gives it: white-noise
densities and bias random walks per sqrt(Hz). GTSAM's ``PreintegrationCombinedParams``
takes exactly these squared (it divides the white-noise covariance by dt and multiplies
the bias random walk by dt inside), so they go in unscaled. The world is ENU with
gravity (0, 0, -g) (``MakeSharedU``); the body is FLU and an IMU mounted elsewhere is
given by its extrinsic ``body_T_imu`` (EuRoC's ``T_BS``), set as GTSAM's
``body_P_sensor`` so measurements are rotated into the body and the lever arm's
centripetal acceleration is removed.

Bias vectors follow GTSAM's ``imuBias.ConstantBias`` order: accelerometer first, then
gyroscope.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

EUROC_KEYS = {
    "gyroscope_noise_density": "gyro_noise_density_radps_rthz",
    "gyroscope_random_walk": "gyro_random_walk_radps2_rthz",
    "accelerometer_noise_density": "accel_noise_density_mps2_rthz",
    "accelerometer_random_walk": "accel_random_walk_mps3_rthz",
}
"""EuRoC sensor.yaml key -> `ImuNoise` field."""


@dataclass(frozen=True, slots=True)
class ImuNoise:
    """A continuous-time IMU noise model (defaults: the ADIS16448 of the EuRoC MAV)."""

    gyro_noise_density_radps_rthz: float = 1.6968e-4
    """Gyroscope white noise [rad/s/sqrt(Hz)] (EuRoC gyroscope_noise_density)."""
    gyro_random_walk_radps2_rthz: float = 1.9393e-5
    """Gyroscope bias random walk [rad/s^2/sqrt(Hz)] (EuRoC gyroscope_random_walk)."""
    accel_noise_density_mps2_rthz: float = 2.0e-3
    """Accelerometer white noise [m/s^2/sqrt(Hz)] (EuRoC accelerometer_noise_density)."""
    accel_random_walk_mps3_rthz: float = 3.0e-3
    """Accelerometer bias random walk [m/s^3/sqrt(Hz)] (EuRoC accelerometer_random_walk)."""
    integration_sigma: float = 1e-3
    """Position integration noise [m/sqrt(s)] (GTSAM's integrationCovariance is its
    square). A floor that keeps the system well conditioned: 1e-4 (1e-8 covariance) was
    seen to make CHOLESKY throw on the first update."""
    gyro_bias_init_sigma_radps: float = 5e-3
    """Standard deviation of the prior on the initial gyroscope bias, per axis [rad/s]."""
    accel_bias_init_sigma_mps2: float = 0.1
    """Standard deviation of the prior on the initial accelerometer bias, per axis [m/s^2]."""

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"ImuNoise.{item.name} must be finite and >= 0, got {value!r}")
        if self.gyro_bias_init_sigma_radps <= 0 or self.accel_bias_init_sigma_mps2 <= 0:
            raise ValueError("ImuNoise bias init sigmas must be > 0")

    @classmethod
    def from_euroc(cls, sensor: Mapping[str, Any], **overrides: float) -> ImuNoise:
        """From an EuRoC ``imu0/sensor.yaml`` mapping (its four noise keys).

        Args:
            sensor: The parsed YAML; must hold gyroscope_noise_density,
                gyroscope_random_walk, accelerometer_noise_density, accelerometer_random_walk.
            overrides: Other `ImuNoise` fields (integration_sigma, bias init sigmas).

        Raises:
            ValueError: A key is missing or not a non-negative number.
        """
        values: dict[str, float] = {}
        for key, name in EUROC_KEYS.items():
            if key not in sensor:
                raise ValueError(f"IMU sensor description lacks {key}")
            try:
                values[name] = float(sensor[key])
            except (TypeError, ValueError):
                raise ValueError(f"expected a number for {key}, got {sensor[key]!r}") from None
        return replace(cls(**values), **overrides)


NOISE_FLOOR = ImuNoise(
    gyro_noise_density_radps_rthz=1e-5,
    gyro_random_walk_radps2_rthz=1e-6,
    accel_noise_density_mps2_rthz=1e-4,
    accel_random_walk_mps3_rthz=1e-5,
)
"""Smallest noise a graph can take: a perfect (simulated) IMU has zero densities, which
would make the IMU factors' covariance singular."""


def floored(noise: ImuNoise) -> ImuNoise:
    """`noise` with every density raised to at least `NOISE_FLOOR`'s."""
    names = (
        "gyro_noise_density_radps_rthz",
        "gyro_random_walk_radps2_rthz",
        "accel_noise_density_mps2_rthz",
        "accel_random_walk_mps3_rthz",
    )
    low = {n: getattr(NOISE_FLOOR, n) for n in names if getattr(noise, n) < getattr(NOISE_FLOOR, n)}
    if low:
        logger.warning("IMU noise below the floor, raised to it: %s", low)
    return replace(noise, **low)


def preintegration_params(
    noise: ImuNoise,
    body_T_imu: gtsam.Pose3 | None = None,
    gravity_mps2: float = 9.81,
) -> gtsam.PreintegrationCombinedParams:
    """GTSAM combined-preintegration parameters for an ENU world.

    Args:
        noise: The IMU spec.
        body_T_imu: Pose of the IMU in the body frame (EuRoC T_BS); None for identity.
        gravity_mps2: Gravity magnitude [m/s^2]; gravity is (0, 0, -gravity_mps2).
    """
    if not (math.isfinite(gravity_mps2) and gravity_mps2 > 0):
        raise ValueError(f"gravity_mps2 must be > 0, got {gravity_mps2!r}")
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity_mps2)
    eye = np.eye(3)
    p.setGyroscopeCovariance(noise.gyro_noise_density_radps_rthz**2 * eye)
    p.setAccelerometerCovariance(noise.accel_noise_density_mps2_rthz**2 * eye)
    p.setIntegrationCovariance(noise.integration_sigma**2 * eye)
    p.setBiasOmegaCovariance(noise.gyro_random_walk_radps2_rthz**2 * eye)
    p.setBiasAccCovariance(noise.accel_random_walk_mps3_rthz**2 * eye)
    if body_T_imu is not None:
        p.setBodyPSensor(body_T_imu)
    return p


def bias_prior_noise(noise: ImuNoise) -> gtsam.noiseModel.Diagonal:
    """Diagonal noise of the initial bias prior, [accel x3, gyro x3] [m/s^2, rad/s]."""
    sigmas = [noise.accel_bias_init_sigma_mps2] * 3 + [noise.gyro_bias_init_sigma_radps] * 3
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas))


def bias_prior_factor(
    key: int, noise: ImuNoise, bias: gtsam.imuBias.ConstantBias | None = None
) -> gtsam.PriorFactorConstantBias:
    """Prior on the initial bias (zero unless given) with the spec's init sigmas."""
    mean = bias if bias is not None else gtsam.imuBias.ConstantBias()
    return gtsam.PriorFactorConstantBias(key, mean, bias_prior_noise(noise))


def combined_imu_factor(
    pose_i: int,
    vel_i: int,
    pose_j: int,
    vel_j: int,
    bias_i: int,
    bias_j: int,
    pim: gtsam.PreintegratedCombinedMeasurements,
) -> gtsam.CombinedImuFactor:
    """GTSAM's CombinedImuFactor between two keyframes (bias random walk included)."""
    return gtsam.CombinedImuFactor(pose_i, vel_i, pose_j, vel_j, bias_i, bias_j, pim)


def attitude_from_gravity(specific_force_body: npt.ArrayLike, yaw: float = 0.0) -> gtsam.Rot3:
    """world_R_body whose roll and pitch put the measured specific force along +z.

    At rest (or in unaccelerated flight) an accelerometer reads ``R^T (0, 0, g)``:
    ``roll = atan2(f_y, f_z)``, ``pitch = atan2(-f_x, hypot(f_y, f_z))``.

    Args:
        specific_force_body: (3,) mean accelerometer reading in the body frame [m/s^2].
        yaw: Yaw to give the attitude [rad].

    Raises:
        ValueError: The reading is (near) zero.
    """
    f = np.asarray(specific_force_body, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(f)) or np.linalg.norm(f) < 1e-3:
        raise ValueError(f"specific force must be finite and non-zero, got {f.tolist()}")
    roll = math.atan2(f[1], f[2])
    pitch = math.atan2(-f[0], math.hypot(f[1], f[2]))
    return gtsam.Rot3.Ypr(yaw, pitch, roll)


def _rotate(rotvec: FloatArray, v: FloatArray) -> FloatArray:
    """Rotate rows of v (N, 3) by the rotation vectors (N, 3) [rad] (Rodrigues)."""
    angle = np.linalg.norm(rotvec, axis=1, keepdims=True)
    axis = np.divide(rotvec, angle, out=np.zeros_like(rotvec), where=angle > 1e-12)
    cos, sin = np.cos(angle), np.sin(angle)
    dot = np.sum(axis * v, axis=1, keepdims=True)
    out: FloatArray = v * cos + np.cross(axis, v) * sin + axis * dot * (1 - cos)
    return out


def _three(v: npt.ArrayLike) -> list[float]:
    """A 3-vector as Python floats."""
    arr = v if isinstance(v, np.ndarray) and v.dtype == np.float64 else np.asarray(v, np.float64)
    if arr.shape != (3,):
        raise ValueError(f"expected a 3-vector, got shape {arr.shape}")
    out: list[float] = arr.tolist()
    return out


def _rotate_one(rotvec: list[float], v: list[float]) -> list[float]:
    """`_rotate` of one row, in scalars (the same operations in the same order)."""
    angle = math.sqrt(rotvec[0] * rotvec[0] + rotvec[1] * rotvec[1] + rotvec[2] * rotvec[2])
    axis = [r / angle for r in rotvec] if angle > 1e-12 else [0.0, 0.0, 0.0]
    cos, sin = math.cos(angle), math.sin(angle)
    dot = axis[0] * v[0] + axis[1] * v[1] + axis[2] * v[2]
    cross = [
        axis[1] * v[2] - axis[2] * v[1],
        axis[2] * v[0] - axis[0] * v[2],
        axis[0] * v[1] - axis[1] * v[0],
    ]
    return [v[i] * cos + cross[i] * sin + axis[i] * dot * (1 - cos) for i in range(3)]


class ImuStream:
    """IMU samples ready to integrate over any span of time, appended as they arrive.

    Samples are instantaneous (EuRoC); between samples k and k+1 the signal is taken as
    their mean, held over the interval (trapezoidal in the rates), with the accelerometer
    mean turned into the attitude at the interval's start (where GTSAM applies it); a span
    that starts or ends between samples integrates only the part of the interval it covers.
    A stream fed one sample at a time (`append`) integrates as one given all samples at
    once; `drop_before` forgets what no later span needs, so memory stays bounded.

    Shape:
        t_ns: (N,) int64 strictly increasing; gyro_radps, accel_mps2: (N, 3), IMU frame.
    """

    def __init__(
        self,
        t_ns: npt.ArrayLike = (),
        gyro_radps: npt.ArrayLike = (),
        accel_mps2: npt.ArrayLike = (),
    ) -> None:
        self._t: list[int] = []
        self._gyro: list[list[float]] = []  # interval k, [t_k, t_k+1]: mean rate
        self._accel: list[list[float]] = []  # ... and mean specific force, turned back
        self._newest: tuple[list[float], list[float]] | None = None  # last gyro, accel
        if np.size(t_ns):
            if np.size(t_ns) < 2:
                raise ValueError(f"need >= 2 samples, got {np.size(t_ns)}")
            self.extend(t_ns, gyro_radps, accel_mps2)

    def extend(
        self, t_ns: npt.ArrayLike, gyro_radps: npt.ArrayLike, accel_mps2: npt.ArrayLike
    ) -> None:
        """Append samples, later than the newest one.

        Raises:
            ValueError: Rows do not match, or the times do not increase strictly.
        """
        t = np.asarray(t_ns, dtype=np.int64).ravel()
        g = np.asarray(gyro_radps, dtype=np.float64).reshape(-1, 3)
        a = np.asarray(accel_mps2, dtype=np.float64).reshape(-1, 3)
        if len(g) != len(t) or len(a) != len(t):
            raise ValueError(f"need matching rows, got {len(t)}, {len(g)}, {len(a)}")
        if not len(t):
            return
        t_all = t
        if self._newest is not None:
            t_all = np.concatenate([np.array([self._t[-1]], np.int64), t])
            g = np.vstack([self._newest[0], g])
            a = np.vstack([self._newest[1], a])
        if np.any(np.diff(t_all) <= 0):
            raise ValueError("IMU t_ns must increase strictly")
        if len(t_all) >= 2:
            gyro_mid = 0.5 * (g[1:] + g[:-1])
            accel_mid = 0.5 * (a[1:] + a[:-1])
            # GTSAM rotates each step's reading by the attitude at the step's start; the
            # mean reading belongs to the step's middle, so turn it back by half the step's
            # rotation (Rodrigues). This removes GTSAM's O(dt) error for instantaneous samples.
            half = gyro_mid * (np.diff(t_all) * 0.5e-9)[:, None]
            self._gyro.extend(gyro_mid.tolist())
            self._accel.extend(_rotate(half, accel_mid).tolist())
        self._t.extend(int(v) for v in t)
        self._newest = (g[-1].tolist(), a[-1].tolist())

    def append(self, t_ns: int, gyro_radps: npt.ArrayLike, accel_mps2: npt.ArrayLike) -> None:
        """Append one sample, later than the newest one (`extend` of one row, in scalars).

        Raises:
            ValueError: The time does not increase.
        """
        g = _three(gyro_radps)
        a = _three(accel_mps2)
        t_ns = int(t_ns)
        if self._newest is not None:
            t_prev = self._t[-1]
            if t_ns <= t_prev:
                raise ValueError("IMU t_ns must increase strictly")
            g0, a0 = self._newest
            gm = [0.5 * (g[i] + g0[i]) for i in range(3)]
            am = [0.5 * (a[i] + a0[i]) for i in range(3)]
            half_s = (t_ns - t_prev) * 0.5e-9
            self._gyro.append(gm)
            self._accel.append(_rotate_one([v * half_s for v in gm], am))
        self._t.append(t_ns)
        self._newest = (g, a)

    def drop_before(self, t_ns: int) -> None:
        """Forget the samples no span from `t_ns` on needs (those before the last <= t_ns)."""
        k = bisect.bisect_right(self._t, int(t_ns)) - 1
        if k > 0:
            del self._t[:k], self._gyro[:k], self._accel[:k]

    def __len__(self) -> int:
        return len(self._t)

    @property
    def t_ns(self) -> npt.NDArray[np.int64]:
        """Times of the samples held (N,) [ns]."""
        return np.asarray(self._t, dtype=np.int64)

    @property
    def t0_ns(self) -> int:
        """First sample time held [ns]."""
        return self._t[0]

    @property
    def t1_ns(self) -> int:
        """Last sample time [ns]."""
        return self._t[-1]

    def integrate(
        self, pim: gtsam.PreintegratedCombinedMeasurements, t_from_ns: int, t_to_ns: int
    ) -> int:
        """Integrate the IMU over [t_from_ns, t_to_ns] into `pim`; returns the steps taken.

        Raises:
            ValueError: The span is empty, reversed or outside the samples.
        """
        t = self._t
        if not (t and t[0] <= t_from_ns < t_to_ns <= t[-1]):
            held = f"[{t[0]}, {t[-1]}]" if t else "(none)"
            raise ValueError(
                f"span [{t_from_ns}, {t_to_ns}] ns must be increasing and inside the IMU "
                f"samples {held}"
            )
        k = bisect.bisect_right(t, t_from_ns) - 1
        steps = 0
        while k < len(t) - 1 and t[k] < t_to_ns:
            a = max(t[k], t_from_ns)
            b = min(t[k + 1], t_to_ns)
            if b > a:
                pim.integrateMeasurement(self._accel[k], self._gyro[k], (b - a) * 1e-9)
                steps += 1
            k += 1
        return steps

    def stats(self, t_from_ns: int, t_to_ns: int) -> tuple[FloatArray, FloatArray, float]:
        """Mean accel (3,), mean gyro (3,) and accel std (norm of per-axis std) over a span."""
        t = self._t
        i0 = bisect.bisect_left(t, t_from_ns)
        i1 = max(bisect.bisect_right(t, t_to_ns) - 1, i0 + 1)
        acc = np.asarray(self._accel[i0:i1], dtype=np.float64)
        gyr = np.asarray(self._gyro[i0:i1], dtype=np.float64)
        return acc.mean(axis=0), gyr.mean(axis=0), float(np.linalg.norm(acc.std(axis=0)))
