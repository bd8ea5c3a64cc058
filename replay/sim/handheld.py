"""A hand-held start in front of a simulated flight, and the IMU's mount in the body.

`HandHeldStart` puts `duration_s` of a vehicle carried and shaken by hand in front of a
`replay.sim.trajectory.Trajectory`. The body moves about the trajectory's first pose
(its start hover) by p(t) = p0 + w(t) d(t) and R(t) = R0 Exp(w(t) s(t)): d and s are sums
of seeded sinusoids per axis (accelerations of about `accel_mps2` RMS at 0.5-2.5 Hz,
rotation rates peaking near `rate_radps` at 0.2-1 Hz), w an envelope that is 1 until the
last `CALM_S` and then falls to 0 with its first three derivatives (the septic
smoothstep), so that the vehicle comes to rest before the flight's own start. Position,
velocity, acceleration, attitude and angular rate are closed-form, so the IMU it gives
is exact like the trajectory's. Times from `duration_s` on are the trajectory's, shifted.

`imu_rotation` reads an IMU mount (``x-up``, ``roll,pitch,yaw`` in degrees, ...) as
body_R_imu: the IMU's axes in the body frame (FLU).
"""

from __future__ import annotations

import math
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

from replay.sim.trajectory import GRAVITY_MPS2, Trajectory

FloatArray = npt.NDArray[np.float64]

CALM_S = 2.0
"""The hand-held motion fades out over its last this many seconds [s]."""
SINES_PER_AXIS = 3
"""Sinusoids in each axis of the position and of the rotation [-]."""
_ACCEL_HZ = (0.5, 2.5)
_ROTATION_HZ = (0.2, 1.0)

MOUNTS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "flu": ((1, 0, 0), (0, 1, 0)),
    "x-up": ((0, 0, 1), (0, 1, 0)),
    "x-down": ((0, 0, -1), (0, 1, 0)),
    "y-up": ((1, 0, 0), (0, 0, 1)),
    "y-down": ((1, 0, 0), (0, 0, -1)),
    "z-down": ((1, 0, 0), (0, -1, 0)),
}
"""Named mounts: the IMU's x and y axes in the body (z = x cross y)."""


def imu_rotation(mount: str) -> FloatArray:
    """body_R_imu (3, 3) of a mount: a name of `MOUNTS` or ``roll,pitch,yaw`` [deg].

    ``roll,pitch,yaw`` is body_R_imu = Rz(yaw) Ry(pitch) Rx(roll).

    Raises:
        ValueError: Neither a known name nor three numbers.
    """
    key = mount.strip().lower()
    if key in MOUNTS:
        x, y = (np.asarray(v, dtype=np.float64) for v in MOUNTS[key])
        return np.column_stack([x, y, np.cross(x, y)])
    try:
        roll, pitch, yaw = (math.radians(float(v)) for v in key.split(","))
    except ValueError:
        raise ValueError(
            f"IMU mount {mount!r}: expected one of {sorted(MOUNTS)} or roll,pitch,yaw in degrees"
        ) from None
    if not all(math.isfinite(v) for v in (roll, pitch, yaw)):
        raise ValueError(f"IMU mount {mount!r}: angles must be finite")
    out: FloatArray = gtsam.Rot3.Ypr(yaw, pitch, roll).matrix()
    return out


def _septic(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The septic smoothstep S(u) on [0, 1] and its first two derivatives."""
    u = np.clip(u, 0.0, 1.0)
    s = u**4 * (35.0 + u * (-84.0 + u * (70.0 - 20.0 * u)))
    ds = u**3 * (140.0 + u * (-420.0 + u * (420.0 - 140.0 * u)))
    d2s = u**2 * (420.0 + u * (-1680.0 + u * (2100.0 - 840.0 * u)))
    return s, ds, d2s


class _Sines:
    """Per axis sum_j a_j sin(2 pi f_j t + phi_j) (3 axes), with its derivatives."""

    def __init__(self, rng: np.random.Generator, band_hz: tuple[float, float]) -> None:
        shape = (3, SINES_PER_AXIS)
        self.omega = 2 * math.pi * rng.uniform(band_hz[0], band_hz[1], shape)
        self.phase = rng.uniform(0.0, 2 * math.pi, shape)
        self.unit = rng.uniform(0.5, 1.0, shape)  # relative amplitudes

    def eval(self, t_s: FloatArray, amplitude: FloatArray, nu: int) -> FloatArray:
        """The nu-th derivative at times (N,) -> (N, 3), amplitudes (3, J)."""
        arg = self.omega[None] * t_s[:, None, None] + self.phase[None]
        wave = (np.sin(arg), np.cos(arg), -np.sin(arg), -np.cos(arg))[nu]
        out: FloatArray = np.sum(amplitude[None] * self.omega[None] ** nu * wave, axis=2)
        return out


class HandHeldStart:
    """`duration_s` of hand-held shaking, then `traj` (the same interface as Trajectory).

    Args:
        traj: The flight; it must start at rest (its start hover).
        duration_s: Length of the hand-held part [s] (>= `CALM_S`).
        accel_mps2: RMS of the hand-held acceleration's norm [m/s^2].
        rate_radps: About the peak angular rate of the hand-held rotation [rad/s].
        seed: Seed of the sinusoids.
    """

    def __init__(
        self,
        traj: Trajectory,
        duration_s: float,
        accel_mps2: float = 3.0,
        rate_radps: float = 1.0,
        seed: int = 0,
    ) -> None:
        if not (math.isfinite(duration_s) and duration_s >= CALM_S):
            raise ValueError(f"hand-held duration must be >= {CALM_S} s, got {duration_s!r}")
        for name, v in (("accel_mps2", accel_mps2), ("rate_radps", rate_radps)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        self.traj, self.duration_s = traj, float(duration_s)
        self.path, self.config = traj.path, traj.config
        self.t0_s, self.t1_s = 0.0, traj.t1_s + self.duration_s
        rng = np.random.default_rng(seed)
        self._d, self._s = _Sines(rng, _ACCEL_HZ), _Sines(rng, _ROTATION_HZ)
        # |a| RMS over 3 axes of J sines: c sqrt(3 J / 2) for acceleration amplitudes c
        c = accel_mps2 / math.sqrt(1.5 * SINES_PER_AXIS) / np.sqrt(np.mean(self._d.unit**2))
        self._d_amp = c * self._d.unit / self._d.omega**2
        # rate per axis at most rate / sqrt(3) when the J sines peak together
        r = rate_radps / math.sqrt(3) / np.sum(self._s.unit, axis=1, keepdims=True)
        self._s_amp = r * self._s.unit / self._s.omega
        self._p0 = traj.world_t_body(np.array([0.0]))[0]
        self._r0 = traj.world_R_body(np.array([0.0]))[0]
        self._yaw0 = float(traj.yaw(np.array([0.0]))[0])

    # -- the hand-held part --------------------------------------------------------------

    def _envelope(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        u = (t_s - (self.duration_s - CALM_S)) / CALM_S
        s, ds, d2s = _septic(u)
        return 1.0 - s, -ds / CALM_S, -d2s / CALM_S**2

    def _position(self, t_s: FloatArray, nu: int) -> FloatArray:
        w = self._envelope(t_s)
        d = [self._d.eval(t_s, self._d_amp, i) for i in range(nu + 1)]
        binomial = [[1], [1, 1], [1, 2, 1]][nu]
        out = sum(b * w[i][:, None] * d[nu - i] for i, b in enumerate(binomial))
        return np.asarray(out) + (self._p0 if nu == 0 else 0.0)

    def _theta(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        w, dw, _ = self._envelope(t_s)
        s, ds = self._s.eval(t_s, self._s_amp, 0), self._s.eval(t_s, self._s_amp, 1)
        return w[:, None] * s, dw[:, None] * s + w[:, None] * ds

    def _hand_rotation(self, t_s: FloatArray) -> FloatArray:
        theta, _ = self._theta(t_s)
        return np.array([self._r0 @ gtsam.Rot3.Expmap(v).matrix() for v in theta])

    # -- the interface ---------------------------------------------------------------------

    def _split(self, t_s: npt.ArrayLike) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if t.ndim != 1 or np.any(t < -1e-9) or np.any(t > self.t1_s + 1e-9):
            raise ValueError(f"times must be (N,) within [0, {self.t1_s}] s")
        return t, t < self.duration_s

    def _either(self, t_s: npt.ArrayLike, hand: Any, flight: Any, shape: tuple[int, ...]) -> Any:
        t, held = self._split(t_s)
        out = np.zeros((len(t), *shape))
        if held.any():
            out[held] = hand(t[held])
        if (~held).any():
            out[~held] = flight(np.clip(t[~held] - self.duration_s, 0.0, self.traj.t1_s))
        return out

    def world_t_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """Body position in the world, (N,) times [s] -> (N, 3) [m]."""
        out: FloatArray = self._either(
            t_s, lambda t: self._position(t, 0), self.traj.world_t_body, (3,)
        )
        return out

    def velocity_world(self, t_s: npt.ArrayLike) -> FloatArray:
        """World-frame velocity (N, 3) [m/s]."""
        out: FloatArray = self._either(
            t_s, lambda t: self._position(t, 1), self.traj.velocity_world, (3,)
        )
        return out

    def world_R_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """Body attitude (N, 3, 3)."""
        out: FloatArray = self._either(t_s, self._hand_rotation, self.traj.world_R_body, (3, 3))
        return out

    def yaw(self, t_s: npt.ArrayLike) -> FloatArray:
        """Heading, CCW from east, continuous with the flight's (N,) [rad]."""

        def hand(t: FloatArray) -> FloatArray:
            rot = self._hand_rotation(t)
            d = np.arctan2(rot[:, 1, 0], rot[:, 0, 0]) - math.atan2(self._r0[1, 0], self._r0[0, 0])
            return self._yaw0 + np.arctan2(np.sin(d), np.cos(d))

        out: FloatArray = self._either(t_s, hand, self.traj.yaw, ())
        return out

    def omega_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """Exact body angular rate (N, 3) [rad/s]: J_r(theta) theta' while held."""

        def hand(t: FloatArray) -> FloatArray:
            theta, dtheta = self._theta(t)
            return np.array(
                [gtsam.SO3.ExpmapDerivative(a) @ b for a, b in zip(theta, dtheta, strict=True)]
            )

        out: FloatArray = self._either(t_s, hand, self.traj.omega_body, (3,))
        return out

    def specific_force_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """What an ideal accelerometer reads: R^T (a - g_vec), in the body frame (N, 3)."""

        def hand(t: FloatArray) -> FloatArray:
            acc = self._position(t, 2) + np.array([0.0, 0.0, GRAVITY_MPS2])
            return np.einsum("nki,nk->ni", self._hand_rotation(t), acc)

        out: FloatArray = self._either(t_s, hand, self.traj.specific_force_body, (3,))
        return out
