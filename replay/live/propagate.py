"""The navigator's newest solved state carried forward on the IMU to "now", for the outputs.

`StatePropagator` is fed every IMU sample as it arrives (by the source's thread) and every
solved frame as the navigator returns it (by the navigator's thread); the output thread
asks it for the state at any later sensor time. So the outputs run at their own steady
rate and never wait for a slow camera frame: between frames they send the IMU's
prediction from the last frame the graph solved. The covariances are the graph's at that
frame plus the IMU noise integrated since (the preintegration's position and velocity
blocks turned into the world); the position's also gains the velocity's own uncertainty
over the time propagated. They leave out the attitude's uncertainty carried into position
and the graph's position-velocity correlation: millimetres over the tenths of a second
between frames.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import gtsam
import numpy as np
import numpy.typing as npt

from factors.imu import ImuStream
from geonav.nav.nav_frame import SEARCHING, NavFrame
from replay.live.messages import LiveState

FloatArray = npt.NDArray[np.float64]

KEEP_IMU_S = 2.0
"""IMU samples older than the newest solved frame by more than this are forgotten [s]."""


@dataclass(frozen=True, slots=True)
class _Solved:
    t_ns: int
    state: gtsam.NavState
    bias: gtsam.imuBias.ConstantBias
    cov_enu_m2: FloatArray
    cov_vel_enu_m2ps2: FloatArray | None
    yaw_sigma_rad: float
    status: str


class StatePropagator:
    """The newest solved frame's state, propagated on the IMU on request (thread-safe)."""

    def __init__(self, params: gtsam.PreintegrationCombinedParams) -> None:
        self._params = params
        self._lock = threading.Lock()
        self._stream = ImuStream()
        self._solved: _Solved | None = None
        self.reset_counter = 0
        """Times the estimate was re-initialised (a re-localisation, a solver restart)."""

    def add_imu(self, t_ns: int, gyro_radps: npt.ArrayLike, accel_mps2: npt.ArrayLike) -> None:
        """One IMU sample (IMU frame), later than the previous one (older ones are ignored)."""
        with self._lock:
            if len(self._stream) and int(t_ns) <= self._stream.t1_ns:
                return
            self._stream.append(int(t_ns), gyro_radps, accel_mps2)

    def update(self, nf: NavFrame, reset: bool = False) -> None:
        """A frame the navigator returned; only a newer frame with a pose replaces the last.

        `reset`: the estimate was re-initialised at this frame (raises `reset_counter`).
        """
        if nf.world_T_body is None or nf.cov_enu_m2 is None or nf.status == SEARCHING:
            return
        assert nf.velocity_world_mps is not None and nf.bias_accel_mps2 is not None  # noqa: S101
        assert nf.bias_gyro_radps is not None  # noqa: S101
        T = np.asarray(nf.world_T_body, dtype=np.float64)
        state = gtsam.NavState(gtsam.Rot3(T[:3, :3]), T[:3, 3], nf.velocity_world_mps)
        bias = gtsam.imuBias.ConstantBias(nf.bias_accel_mps2, nf.bias_gyro_radps)
        cov_vel = None if nf.cov_vel_enu_m2ps2 is None else np.array(nf.cov_vel_enu_m2ps2)
        solved = _Solved(int(nf.t_ns), state, bias, np.array(nf.cov_enu_m2, dtype=np.float64),
                         cov_vel, float(nf.yaw_sigma_rad), nf.status)  # fmt: skip
        with self._lock:
            if self._solved is not None and solved.t_ns <= self._solved.t_ns:
                return
            self._solved = solved
            if reset:
                self.reset_counter += 1
            self._stream.drop_before(solved.t_ns - int(KEEP_IMU_S * 1e9))

    @property
    def has_state(self) -> bool:
        """True once a frame with a pose after the start-up has arrived."""
        with self._lock:
            return self._solved is not None

    def state_at(self, t_ns: int) -> LiveState | None:
        """The state at sensor time `t_ns` (None: none solved yet).

        Propagated from the newest solved frame on the IMU samples up to `t_ns` (or the
        newest sample before it); a `t_ns` before that frame gives the frame's own state.
        """
        with self._lock:
            s = self._solved
            if s is None:
                return None
            t_to = min(int(t_ns), self._stream.t1_ns) if len(self._stream) else s.t_ns
            cov = s.cov_enu_m2.copy()
            cov_vel = None if s.cov_vel_enu_m2ps2 is None else s.cov_vel_enu_m2ps2.copy()
            state = s.state
            if len(self._stream) >= 2 and t_to > s.t_ns and self._stream.t0_ns <= s.t_ns:
                pim = gtsam.PreintegratedCombinedMeasurements(self._params, s.bias)
                self._stream.integrate(pim, s.t_ns, t_to)
                state = pim.predict(s.state, s.bias)
                R = s.state.attitude().matrix()
                # GTSAM's order: rotation, position, velocity, biases
                noise = np.asarray(pim.preintMeasCov())
                cov += R @ noise[3:6, 3:6] @ R.T
                if cov_vel is not None:
                    dt = (t_to - s.t_ns) * 1e-9
                    cov += dt * dt * cov_vel
                    cov_vel += R @ noise[6:9, 6:9] @ R.T
            else:
                t_to = s.t_ns
            reset = self.reset_counter
        T = np.eye(4)
        T[:3, :3] = state.attitude().matrix()
        T[:3, 3] = np.asarray(state.position(), dtype=np.float64)
        return LiveState(
            t_ns=int(t_to),
            world_T_body=T,
            velocity_world_mps=np.asarray(state.velocity(), dtype=np.float64),
            cov_enu_m2=cov,
            cov_vel_enu_m2ps2=cov_vel,
            yaw_sigma_rad=s.yaw_sigma_rad if math.isfinite(s.yaw_sigma_rad) else math.nan,
            status=s.status,
            reset_counter=reset,
            propagated_s=(t_to - s.t_ns) * 1e-9,
        )
