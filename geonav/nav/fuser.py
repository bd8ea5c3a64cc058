"""The fuser: the factor graph of one flight, fed in time order.

`Fuser` is the core that `geonav.nav.navigator.Navigator` (camera frames localized against
a map) and `geonav.nav.fix_stream.FixFuser` (fixes from any source) drive. It takes IMU and
altitude samples as they arrive (`add_imu`, `add_altitude`) and keyframes in time order
(`push`: a time and, optionally, a fix row of its `fixes` table). Between keyframes the
IMU is preintegrated into a CombinedImuFactor (bias random walk included); a fix becomes a
`factors.KernelPoseFactor` (Huber loss by default; `geonav.nav.keyframe_factors`), an
altitude sample or a fix's z an altitude factor.

Start-up needs no initial heading (`geonav.nav.startup`): roll and pitch from gravity,
yaw from the fixes and the IMU; the buffered keyframes are then solved together by
Levenberg-Marquardt, restarted from headings 30 deg apart while the solution's cost is
not chi-square consistent, reported with that solution and its marginals, and fed to the
online back end in order. Roll and pitch get a loose prior when the start was moving.

Online, every later keyframe is added to the online back end (the fixed-lag smoother by
default, or full-history iSAM2) after a chi-square gate of its fix against the IMU
prediction (plus, for a fix whose error chains to the previous one's, the error state it
carries over: `geonav.nav.predicted_fix`); its state is what was known at its own time
(causal). With ``keep_graph`` every factor is also kept, and `smooth` solves them all at
once by batch Levenberg-Marquardt (offline). Without it, what no later keyframe needs is
forgotten (`forget`): memory is bounded by the smoother's lag, not by the flight.

Covariances are reported by `geonav.nav.fix_stream` and the navigator in the world frame:
ENU position (3x3, via `factors.noise_models.position_cov_enu`) and the yaw sigma.
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import A, B, V, X

from factors.backend import BatchBackend, FixedLagBackend, Isam2Backend
from factors.imu import (
    ImuNoise,
    ImuStream,
    attitude_from_gravity,
    floored,
    preintegration_params,
)
from factors.kernel_pose import gate
from geonav.nav.config import FuseConfig
from geonav.nav.fix_table import GrowingFixes
from geonav.nav.keyframe_factors import AltitudeBuffer, Keyframe, KeyframeFactors
from geonav.nav.predicted_fix import chained_fix, position_fix, predicted_cov
from geonav.nav.solver_restart import (
    SOLVER_ERRORS,
    backend_recoveries,
    failure,
    restart_action,
    restarted,
)
from geonav.nav.startup import AlignmentError, feed, given_alignment, try_start
from geonav.nav.startup_search import StartupSearch
from geonav.records import Alignment, SolverRecovery

if TYPE_CHECKING:  # cv2: not on the fuser's path
    from geonav.nav.visual_odometry import Odometry

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

ALTITUDE_WAIT_S = 0.1
"""How long past a keyframe's altitude window the IMU may run before the keyframe is
solved without altitude samples still to come (an altitude stream that stopped) [s]."""


class Fuser:
    """The factor graph of one flight: IMU, altitude and keyframes in, states out.

    Args:
        imu_noise: The IMU's continuous-time noise model (floored at `NOISE_FLOOR`).
        cfg: Settings.
        body_T_imu: Pose of the IMU in the body frame (EuRoC T_BS), or None: identity.
        altitude: The flight has an altitude stream (`add_imu`'s sibling `add_altitude`).
        keep_graph: Keep every factor for `smooth` (offline); False: bounded memory.
        fixes: The fix table keyframes refer to by row; None: a new, empty one.
    """

    def __init__(
        self,
        imu_noise: ImuNoise,
        cfg: FuseConfig,
        body_T_imu: gtsam.Pose3 | None = None,
        altitude: bool = False,
        keep_graph: bool = True,
        fixes: GrowingFixes | None = None,
    ) -> None:
        self.cfg = cfg
        self.fixes = fixes if fixes is not None else GrowingFixes()
        self.altitude = AltitudeBuffer() if altitude else None
        # offline: the altitude source's offset A(k), a state per keyframe (`offset_factors`)
        self.offset = altitude and cfg.altitude_offset_state and cfg.altitude_drift_m_per_sqrt_s > 0
        self.factors = KeyframeFactors(cfg, self.fixes, self.altitude, self.offset)
        self.noise = floored(imu_noise)
        self.stream = ImuStream()
        self.body_R_imu = np.eye(3) if body_T_imu is None else body_T_imu.rotation().matrix()
        self.params = preintegration_params(self.noise, body_T_imu, cfg.gravity_mps2)
        self.keep_graph = keep_graph
        self.graph = gtsam.NonlinearFactorGraph()  # every factor, for offline smoothing
        self.backend = self.new_backend()
        self.startup = StartupSearch(self)
        """The start-up solves of the buffer (`geonav.nav.startup_search`)."""
        self.recoveries: list[SolverRecovery] = []
        """What was done about GTSAM failures, online and offline, in order."""
        self._logged = 0  # entries of the back end's recovery log in `recoveries`
        self.t0_ns = 0
        self.alignment: Alignment | None = None
        """The start-up solution's alignment; None before it."""
        self.pending: list[Keyframe] = []  # buffered until the start-up solution
        self.last: Keyframe | None = None  # the newest solved keyframe
        self.n_keyframes = 0
        self._rows_done = 0  # fix rows below this have been pushed

    # -- the sensor streams ------------------------------------------------------------------

    def add_imu(self, t_ns: int, gyro_radps: npt.ArrayLike, accel_mps2: npt.ArrayLike) -> None:
        """Add an IMU sample (IMU frame), later than the previous one."""
        self.stream.append(int(t_ns), gyro_radps, accel_mps2)

    def add_altitude(self, t_ns: int, altitude_m: float) -> None:
        """Add an altitude sample (world z) [m], later than the previous one.

        Ignored when the fuser was made without an altitude stream.
        """
        if self.altitude is not None:
            self.altitude.append(int(t_ns), float(altitude_m))

    def covers(self, t_ns: int) -> bool:
        """Have the streams arrived far enough to solve a keyframe at `t_ns`?

        The IMU must reach it (and, before the first keyframe, the gravity window after
        it); the altitude stream the end of its averaging window, unless the IMU is
        `ALTITUDE_WAIT_S` past that (the altitude stream has stopped or lags).
        """
        if not len(self.stream):
            return False
        t1 = self.stream.t1_ns
        need = t_ns if self.n_keyframes else t_ns + round(self.cfg.alignment.gravity_window_s * 1e9)
        if t1 < need:
            return False
        if self.altitude is None:
            return True
        half = round(self.cfg.altitude_window_s * 0.5e9)
        alt_t1 = self.altitude.t1_ns
        if alt_t1 is not None and alt_t1 >= t_ns + half:
            return True
        return t1 >= t_ns + half + round(ALTITUDE_WAIT_S * 1e9)

    def forget(self) -> None:
        """Forget what no later keyframe needs (samples, fixes, error-state keys).

        Online only (without ``keep_graph``); called after each keyframe, so that memory
        stays bounded by the smoother's lag.
        """
        if self.keep_graph:
            return
        oldest = self.pending[0] if self.pending else self.last
        if oldest is None:
            return
        self.stream.drop_before(oldest.t_ns)
        if self.altitude is not None:
            self.altitude.drop_before(oldest.t_ns - round(self.cfg.altitude_window_s * 0.5e9))
        if self.started:
            self.fixes.drop_before(self._rows_done)
            self.factors.forget_before(self.n_keyframes - 1)

    # -- keyframes ------------------------------------------------------------------------------

    def keep(
        self, k: int, kf: Keyframe, g: gtsam.NonlinearFactorGraph, alt: gtsam.NonlinearFactorGraph
    ) -> None:
        """Keep keyframe k's factors for `smooth`: with the offset state, if any, for `alt`."""
        if not self.keep_graph:
            return
        self.graph.push_back(g)
        if self.offset:
            self.graph.push_back(self.factors.offset_factors(k, kf))
        else:
            self.graph.push_back(alt)

    def new_pim(self, bias: gtsam.imuBias.ConstantBias) -> gtsam.PreintegratedCombinedMeasurements:
        """An empty preintegration from `bias`."""
        return gtsam.PreintegratedCombinedMeasurements(self.params, bias)

    def initial_z(self, t_ns: int, fix: int) -> float:
        """The initial world z: the altitude stream's, else fix row `fix`'s, else 0 [m]."""
        alt = self.factors.altitude_at(t_ns)
        if alt is not None:
            return alt
        z = float(self.fixes.z_m[fix])
        return z if math.isfinite(z) else 0.0

    def _record(self, k: int, kf: Keyframe) -> None:
        est = self.backend.estimate([X(k), V(k), B(k)])  # not the whole window or history
        kf.state = gtsam.NavState(est.atPose3(X(k)), est.atVector(V(k)))
        kf.bias = est.atConstantBias(B(k))
        kf.cov_pose = self.backend.marginal_covariance(X(k))
        kf.cov_vel = self.backend.marginal_covariance(V(k))
        kf.cov_bias = self.backend.marginal_covariance(B(k))

    def new_backend(self) -> FixedLagBackend | Isam2Backend:
        """A new, empty online back end of the configured kind."""
        if self.cfg.online_backend == "fixed_lag":
            return FixedLagBackend(self.cfg.fixed_lag)
        return Isam2Backend(self.cfg.isam)

    def _note_backend(self, k: int, kf: Keyframe) -> None:
        """Copy the back end's new recovery log entries into `recoveries`."""
        log = self.backend.recoveries
        if len(log) > self._logged:
            new = backend_recoveries(log[self._logged :], k, kf.t_ns)
            self.recoveries += new
            kf.recovery = "; ".join(filter(None, [kf.recovery] + [r.action for r in new]))
            self._logged = len(log)

    def _step(self, k: int, prev: Keyframe, kf: Keyframe) -> None:
        """Solve keyframe k; on a GTSAM failure restart the smoother from k - 1 and retry.

        With the fix, then without it (`geonav.nav.solver_restart`); a third failure is raised.
        """
        attempts = (True, True, False) if kf.fix >= 0 else (True, True)
        for i, use_fix in enumerate(attempts):
            try:
                self._solve(k, prev, kf, use_fix)
                self._note_backend(k, kf)
                return
            except SOLVER_ERRORS as exc:
                self._note_backend(k, kf)
                if i + 1 == len(attempts):
                    raise
                action = restart_action(k, drops_fix=kf.fix >= 0 and not attempts[i + 1])
                self.recoveries.append(failure(exc, k, kf.t_ns, action))
                kf.recovery = "; ".join(filter(None, [kf.recovery, action]))
            t_s = (prev.t_ns - self.t0_ns) * 1e-9
            infl = self.cfg.restart_inflation
            self.backend = restarted(self.new_backend(), k - 1, prev, self.noise, infl, t_s)
            self._logged = 0
            self.factors.restart_chains()

    def _solve(self, k: int, prev: Keyframe, kf: Keyframe, use_fix: bool = True) -> None:
        assert prev.state is not None and prev.bias is not None  # noqa: S101
        assert kf.pim is not None  # noqa: S101
        pred = kf.pim.predict(prev.state, prev.bias)
        with_fix = kf.fix >= 0 and use_fix
        if with_fix and self.cfg.gate_probability is not None:
            fix = self.factors.fix_factor(kf.fix)
            expected = chained_fix(self.backend, self.factors, k, prev, kf, fix.cov)
            if expected is None:
                expected = position_fix(prev, kf, pred.pose(), fix.cov)
            res = gate(
                expected.mean, expected.cov, fix.mean, expected.cov_fix, self.cfg.gate_probability
            )
            kf.gate_d2 = res.d2
            if not res.accepted:
                with_fix = False
                logger.debug(
                    "fix at %d ns rejected: d2 %.1f > %.1f", kf.t_ns, res.d2, res.threshold
                )
        kf.accepted = with_fix
        g = self.factors.keyframe(k, kf, pred.attitude(), with_fix)
        alt = self.factors.stream_altitude(k, kf)
        online = gtsam.NonlinearFactorGraph(g)
        online.push_back(alt)
        self.backend.add(
            online, self.factors.values(k, pred, prev.bias), self.factors.stamps(k, kf.t_ns)
        )
        self.backend.update()
        self._record(k, kf)
        self.keep(k, kf, g, alt)

    def begin(self, t0_ns: int) -> None:
        """Start at the first keyframe (the first fix): roll, pitch and statics from gravity."""
        stream, acfg = self.stream, self.cfg.alignment
        self.t0_ns = int(t0_ns)
        self.factors.t0_ns = self.t0_ns
        w_end = min(self.t0_ns + round(acfg.gravity_window_s * 1e9), stream.t1_ns)
        if w_end <= self.t0_ns:
            raise AlignmentError("the IMU ends at the first fix; nothing to integrate")
        _, gyr, acc_std = stream.stats(self.t0_ns, w_end)
        # The mean specific force in the body frame at the first fix (the gyro turns each
        # sample into it: a hand-held start rotates within the window).
        pim = self.new_pim(gtsam.imuBias.ConstantBias())
        stream.integrate(pim, self.t0_ns, w_end)
        self.rp = attitude_from_gravity(np.asarray(pim.deltaVij()) / pim.deltaTij())
        self.static = (
            acc_std < acfg.static_accel_std_mps2
            and float(np.linalg.norm(gyr)) < acfg.static_gyro_radps
        )
        self.gyro_bias = gyr.copy() if self.static else np.zeros(3)
        logger.info(
            "start at %d ns: roll %.2f deg, pitch %.2f deg from gravity, %s",
            self.t0_ns,
            math.degrees(self.rp.roll()),
            math.degrees(self.rp.pitch()),
            "static" if self.static else "moving",
        )
        self._bias0 = gtsam.imuBias.ConstantBias(np.zeros(3), self.gyro_bias)
        self.cumpim = self.new_pim(self._bias0)
        self._nav0 = gtsam.NavState(gtsam.Pose3(self.rp, np.zeros(3)), np.zeros(3))
        self.cum = [self._nav0]

    @property
    def started(self) -> bool:
        """True once the start-up solution exists (every later keyframe is solved at once)."""
        return self.alignment is not None

    def preintegrate(self, t_ns: int) -> gtsam.PreintegratedCombinedMeasurements | None:
        """The IMU from the newest keyframe to `t_ns` (None before the first keyframe)."""
        prev = self.last if self.started else (self.pending[-1] if self.pending else None)
        if prev is None:
            return None
        bias = prev.bias if prev.bias is not None else self._bias0
        pim = self.new_pim(bias)
        self.stream.integrate(pim, prev.t_ns, t_ns)
        return pim

    def predict(
        self, t_ns: int
    ) -> tuple[gtsam.NavState, FloatArray, gtsam.PreintegratedCombinedMeasurements] | None:
        """The IMU prediction at `t_ns` from the newest solved keyframe.

        Returns:
            The state, its (x, y, yaw) covariance (world, 3x3) and the preintegration
            (give it to `push`); None before the start-up solution.
        """
        if not self.started:
            return None
        prev = self.last
        assert prev is not None and prev.state is not None and prev.bias is not None  # noqa: S101
        pim = self.preintegrate(t_ns)
        assert pim is not None  # noqa: S101
        pred = pim.predict(prev.state, prev.bias)
        cov = predicted_cov(prev, Keyframe(t_ns, -1, pim), 3)
        return pred, cov, pim

    def _solved_start(self) -> list[Keyframe]:
        """The buffered keyframes, solved by the start-up; the fuser runs from the last."""
        out, self.pending = self.pending, []
        self.last = out[-1]
        self._note_backend(self.n_keyframes - 1, out[-1])
        return out

    def push(
        self,
        t_ns: int,
        row: int,
        pim: gtsam.PreintegratedCombinedMeasurements | None = None,
        force: bool = False,
        odometry: Odometry | None = None,
    ) -> list[Keyframe]:
        """Add the keyframe at `t_ns` with fix `row` (-1: none).

        Args:
            t_ns: Keyframe time, after the previous one's [ns].
            row: The fix's row in the fix table, or -1.
            pim: The IMU since the previous keyframe (from `predict`), or None to integrate.
            force: Before start-up: align now with what there is (the last keyframe).
            odometry: The motion since the last keyframe (visual odometry), once running.

        Returns:
            The keyframes solved by this call, in time order: this one once running; the
            whole buffer when the start-up solution is found; none while buffering.
        """
        t_start = time.perf_counter()
        if self.n_keyframes == 0:
            if row < 0:
                raise ValueError("the first keyframe must have a fix")
            self.begin(t_ns)
            self.factors.z_ref_m = self.initial_z(int(t_ns), int(row))
        elif pim is None:
            pim = self.preintegrate(t_ns)
        kf = Keyframe(int(t_ns), int(row), pim if self.n_keyframes else None)
        kf.odometry = odometry if self.started else None
        self._rows_done = max(self._rows_done, int(row) + 1)
        k = self.n_keyframes
        self.n_keyframes += 1
        if not self.started:
            self.pending.append(kf)
            if k > 0:
                self.stream.integrate(self.cumpim, self.pending[-2].t_ns, kf.t_ns)
                self.cum.append(self.cumpim.predict(self._nav0, self._bias0))
            if row >= 0 or force:
                self.alignment = try_start(self, force)
            if self.alignment is not None:
                return self._solved_start()
            kf.step_ms = (time.perf_counter() - t_start) * 1e3
            return []
        assert self.last is not None  # noqa: S101
        self._step(k, self.last, kf)
        kf.step_ms = (time.perf_counter() - t_start) * 1e3
        self.last = kf
        return [kf]

    def start_at(
        self,
        t_ns: int,
        world_xy: npt.ArrayLike,
        sigma_m: float,
        yaw_rad: float,
        yaw_sigma_rad: float,
        z_m: float,
    ) -> list[Keyframe]:
        """Start from a given pose at `t_ns`, without a fix: the first keyframe, solved.

        Roll and pitch come from gravity and the velocity is zero (at rest or hovering;
        loose when the start does not look static); later keyframes are running at once.
        """
        if self.n_keyframes:
            raise RuntimeError("start_at: the fuser has keyframes already")
        self.begin(t_ns)
        self.factors.z_ref_m = float(z_m)
        kf = Keyframe(int(t_ns), -1, None)
        self.n_keyframes = 1
        self.pending = [kf]
        xy = np.asarray(world_xy, dtype=np.float64)
        xyz = np.array([xy[0], xy[1], z_m])
        args = (self.rp, self.static, self.gyro_bias, self.cfg.alignment)
        al = given_alignment(int(t_ns), xyz, sigma_m, yaw_rad, yaw_sigma_rad, *args)
        self.alignment = feed(self, self.pending, al, self.startup.solve(self.pending, al, True))
        return self._solved_start()

    def force_start(self) -> list[Keyframe]:
        """Before start-up: align with the buffered keyframes now (the end of a flight).

        Raises:
            AlignmentError: The buffered fixes do not give a heading.
        """
        if self.started or not self.pending:
            return []
        self.alignment = try_start(self, True)
        assert self.alignment is not None  # noqa: S101
        return self._solved_start()

    def smooth(self, kfs: list[Keyframe]) -> float:
        """Offline: batch LM over every factor from the online states; replaces the states."""
        t_start = time.perf_counter()
        values = gtsam.Values()
        for k, kf in enumerate(kfs):
            assert kf.state is not None and kf.bias is not None  # noqa: S101
            values.insert(self.factors.values(k, kf.state, kf.bias))
            if self.offset:
                values.insert(A(k), 0.0)  # linear in it
        batch = BatchBackend(self.cfg.batch)
        batch.add(self.graph, values)
        try:
            batch.update()
            est = batch.estimate()
            smoothed = [
                (
                    gtsam.NavState(est.atPose3(X(k)), est.atVector(V(k))),
                    est.atConstantBias(B(k)),
                    batch.marginal_covariance(X(k)),
                )
                for k in range(len(kfs))
            ]
        except SOLVER_ERRORS as exc:  # the online states stand
            self.recoveries += backend_recoveries(batch.recoveries, -1, -1)
            self.recoveries.append(failure(exc, -1, -1, "online states kept"))
            return time.perf_counter() - t_start
        for kf, (state, bias, cov) in zip(kfs, smoothed, strict=True):
            kf.state, kf.bias, kf.cov_pose = state, bias, cov
        self.recoveries += backend_recoveries(batch.recoveries, -1, -1)
        return time.perf_counter() - t_start
