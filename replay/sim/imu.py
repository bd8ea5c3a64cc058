"""The IMU a simulated flight carries: noise specs, presets, and the samples it reads.

`simulate_imu` samples a `Trajectory`'s exact body angular rate and specific force
(`replay.sim.trajectory`) and adds white noise and a random-walk bias with EuRoC's
continuous-time parameters (`ImuSpec`; `IMU_PRESETS` for some real sensors).

Frames: body = FLU; rates in rad/s, specific force in m/s^2.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields

import gtsam
import numpy as np
import numpy.typing as npt

from factors.imu import ImuNoise
from replay.sim.trajectory import GRAVITY_MPS2, Motion

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ImuSpec:
    """Continuous-time IMU noise, with EuRoC's ``sensor.yaml`` key names and units."""

    gyroscope_noise_density: float
    """White gyro noise [rad/s/sqrt(Hz)]."""
    gyroscope_random_walk: float
    """Gyro bias random walk [rad/s^2/sqrt(Hz)]."""
    accelerometer_noise_density: float
    """White accelerometer noise [m/s^2/sqrt(Hz)]."""
    accelerometer_random_walk: float
    """Accelerometer bias random walk [m/s^3/sqrt(Hz)]."""
    gyro_bias_init_radps: float = 0.0
    """Standard deviation of the turn-on gyro bias, per axis [rad/s]."""
    accel_bias_init_mps2: float = 0.0
    """Standard deviation of the turn-on accelerometer bias, per axis [m/s^2]."""

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{item.name} must be finite and >= 0, got {value!r}")

    def noise(self) -> ImuNoise:
        """The noise model a user would give the fuser: this IMU's ``sensor.yaml``.

        Densities and random walks only: the turn-on biases stay unknown to it.
        """
        keys = (
            "gyroscope_noise_density",
            "gyroscope_random_walk",
            "accelerometer_noise_density",
            "accelerometer_random_walk",
        )
        return ImuNoise.from_euroc({k: getattr(self, k) for k in keys})


_G0 = 9.80665  # standard gravity, for datasheet values in g


IMU_PRESETS: dict[str, ImuSpec] = {
    "none": ImuSpec(0.0, 0.0, 0.0, 0.0),
    # ADIS16448, the EuRoC MAV IMU: densities and random walks from EuRoC's imu0/sensor.yaml.
    # Turn-on biases are our assumption (residual after factory calibration).
    "adis16448": ImuSpec(1.6968e-04, 1.9393e-05, 2.0000e-3, 3.0000e-3, 1e-3, 0.03),
    # ICM-20602 (PX4 flight controllers): densities from the datasheet (DS-000176), gyro
    # 4 mdps/sqrt(Hz), accel 100 ug/sqrt(Hz). Random walks are not in datasheets: assumed
    # about twice ADIS16448's. Turn-on biases: datasheet tolerances (gyro +-1 dps, accel
    # +-25 mg, read as ~3 sigma after soldering) are our assumption.
    "icm20602": ImuSpec(
        math.radians(0.004), 4.0e-5, 100e-6 * _G0, 6.0e-3, math.radians(1.0) / 3, 0.025 * _G0 / 3
    ),
    # BMI088 (Pixhawk 4/6 class): gyro 0.014 dps/sqrt(Hz) per its datasheet; accel
    # 175 ug/sqrt(Hz) as we recall the datasheet (unverified). Random walks and turn-on
    # biases assumed like icm20602.
    "bmi088": ImuSpec(
        math.radians(0.014), 4.0e-5, 175e-6 * _G0, 6.0e-3, math.radians(1.0) / 3, 0.02 * _G0 / 3
    ),
}


@dataclass(frozen=True, slots=True)
class ImuSamples:
    """Simulated IMU samples in the body frame (FLU) and the true biases at each sample.

    Attributes:
        t_ns: Sample times (N,) [ns], int64.
        gyro_radps: Angular rate (N, 3) [rad/s].
        accel_mps2: Specific force (N, 3) [m/s^2].
        bias_gyro_radps: True gyro bias (N, 3) [rad/s].
        bias_accel_mps2: True accelerometer bias (N, 3) [m/s^2].
    """

    t_ns: npt.NDArray[np.int64]
    gyro_radps: FloatArray
    accel_mps2: FloatArray
    bias_gyro_radps: FloatArray
    bias_accel_mps2: FloatArray

    def __post_init__(self) -> None:
        n = len(self.t_ns)
        if self.t_ns.dtype != np.int64 or np.any(np.diff(self.t_ns) <= 0):
            raise ValueError("t_ns must be strictly increasing int64")
        for name in ("gyro_radps", "accel_mps2", "bias_gyro_radps", "bias_accel_mps2"):
            if getattr(self, name).shape != (n, 3):
                raise ValueError(f"{name} must be ({n}, 3), got {getattr(self, name).shape}")


def simulate_imu(
    traj: Motion,
    rate_hz: float = 200.0,
    spec: ImuSpec = IMU_PRESETS["none"],
    seed: int = 0,
) -> ImuSamples:
    """Sample the trajectory's exact angular rate and specific force, plus bias and noise.

    Sample k is at t_k = k / rate_hz (rounded to integer ns), instantaneous (no averaging
    over the interval). Discrete white noise std is density * sqrt(rate_hz); the bias starts
    at N(0, bias_init) and walks b_{k+1} = b_k + random_walk * sqrt(1 / rate_hz) * N(0, 1).

    Args:
        traj: The trajectory.
        rate_hz: Sample rate [Hz].
        spec: Noise model; the default is noise-free.
        seed: Seed of numpy's default_rng for bias and noise.
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
    n = math.floor((traj.t1_s - traj.t0_s) * rate_hz + 1e-9) + 1
    t_ns = np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
    t_s = t_ns * 1e-9
    rng = np.random.default_rng(seed)
    step = math.sqrt(1.0 / rate_hz)

    def walk(init_std: float, rw: float) -> FloatArray:
        b0 = rng.normal(0.0, 1.0, 3) * init_std
        inc = rng.normal(0.0, 1.0, (n - 1, 3)) * (rw * step)
        return b0 + np.concatenate([np.zeros((1, 3)), np.cumsum(inc, axis=0)])

    bias_g = walk(spec.gyro_bias_init_radps, spec.gyroscope_random_walk)
    bias_a = walk(spec.accel_bias_init_mps2, spec.accelerometer_random_walk)
    noise_g = rng.normal(0.0, 1.0, (n, 3)) * (spec.gyroscope_noise_density * math.sqrt(rate_hz))
    noise_a = rng.normal(0.0, 1.0, (n, 3)) * (spec.accelerometer_noise_density * math.sqrt(rate_hz))
    gyro = traj.omega_body(t_s) + bias_g + noise_g
    accel = traj.specific_force_body(t_s) + bias_a + noise_a
    return ImuSamples(t_ns, gyro, accel, bias_g, bias_a)


def in_imu_frame(samples: ImuSamples, body_R_imu: npt.ArrayLike) -> ImuSamples:
    """Body-frame samples (and true biases) as an IMU mounted by `body_R_imu` reads them.

    The IMU sits at the body's origin (no lever arm): rates and specific force rotate,
    v_imu = imu_R_body v_body.
    """
    r = np.asarray(body_R_imu, dtype=np.float64)  # rows: v_body @ body_R_imu = v_imu
    s = samples
    return ImuSamples(
        s.t_ns, s.gyro_radps @ r, s.accel_mps2 @ r, s.bias_gyro_radps @ r, s.bias_accel_mps2 @ r
    )


def preintegrate_windows(
    traj: Motion,
    imu: ImuSamples,
    window_s: float = 1.0,
    remove_bias: bool = False,
    start_frame_accel: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The simulator's own check: each window's end state predicted by GTSAM from the truth.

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
    rate_hz = 1e9 / float(np.median(np.diff(imu.t_ns)))
    step = round(window_s * rate_hz)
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
