"""Fusing position fixes from any source with the IMU (and altitude): events in, keyframes out.

`FixFuser` drives `geonav.nav.fuser.Fuser` with IMU, altitude and fix events
(`geonav.nav.events`). Keyframes are the fix times; where two fixes are more than
`FuseConfig.keyframe_dt_s` apart, evenly spaced IMU-only keyframes go between them (when
the later fix arrives), and after the last fix they continue every `keyframe_dt_s` to the
end of the IMU (`finish`), so a gap is bridged by the IMU alone and the estimate (and its
growing covariance) is reported through it. A fix waits until the IMU (and altitude)
streams cover it. `fuse_fixes` replays recorded blocks through it: ``geonav nav --fixes``.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import replace

import gtsam
import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from factors.imu import ImuNoise
from factors.noise_models import position_cov_enu, xyyaw_cov_enu
from geonav.nav.config import MODES, FuseConfig
from geonav.nav.events import (
    AltitudeSample,
    Event,
    ImuSample,
    PositionFix,
    altitude_events,
    fix_events,
    imu_events,
    merge_events,
)
from geonav.nav.fix_table import GrowingFixes
from geonav.nav.fuser import Fuser
from geonav.nav.keyframe_factors import Keyframe
from geonav.nav.startup import AlignmentError
from geonav.records import (
    Alignment,
    AltitudeBlock,
    FixTable,
    FusionResult,
    ImuBlock,
    SolverRecovery,
)

logger = logging.getLogger(__name__)


class FixFuser:
    """Fixes with the IMU (and altitude), streamed: events in, solved keyframes out.

    Args:
        imu_noise: The IMU's continuous-time noise model.
        cfg: Settings.
        body_T_imu: Pose of the IMU in the body frame, or None: identity.
        altitude: The flight has an altitude stream.
        keep_graph: Keep every factor for `smooth` (offline); False: bounded memory.
    """

    def __init__(
        self,
        imu_noise: ImuNoise,
        cfg: FuseConfig,
        body_T_imu: gtsam.Pose3 | None = None,
        altitude: bool = False,
        keep_graph: bool = True,
    ) -> None:
        self.cfg = cfg
        self.fuser = Fuser(imu_noise, cfg, body_T_imu, altitude, keep_graph)
        self.dropped = 0
        """Fixes outside the IMU's time span, not used."""
        self._queue: deque[tuple[int, int]] = deque()  # (t_ns, row) waiting for the streams
        self._imu_t0_ns: int | None = None
        self._prev_ns: int | None = None  # the newest fix keyframe

    def feed(self, event: Event) -> list[Keyframe]:
        """Take one event; returns the keyframes solved by it, in time order.

        Raises:
            TypeError: Not an IMU sample, altitude sample or position fix.
        """
        if isinstance(event, ImuSample):
            if self._imu_t0_ns is None:
                self._imu_t0_ns = event.t_ns
            self.fuser.add_imu(event.t_ns, event.gyro_radps, event.accel_mps2)
        elif isinstance(event, AltitudeSample):
            self.fuser.add_altitude(event.t_ns, event.altitude_m)
        elif isinstance(event, PositionFix):
            row = self.fuser.fixes.append(
                event.t_ns,
                event.world_xy,
                event.cov_xy_m2,
                event.yaw_rad,
                event.std_yaw_rad,
                event.z_m,
                event.std_z_m,
                rho_prev=event.rho_prev,
                yaw_per_z_rad_per_m=event.yaw_per_z_rad_per_m,
                yaw_z_ref_m=event.yaw_z_ref_m,
                rho_view_prev=event.rho_view_prev,
            )
            self._queue.append((event.t_ns, row))
        else:
            raise TypeError(f"FixFuser takes IMU, altitude and fix events, got {type(event)}")
        return self._drain(final=False)

    def _drain(self, final: bool) -> list[Keyframe]:
        """Solve the waiting fixes the streams cover (all of them at the end)."""
        out: list[Keyframe] = []
        while self._queue:
            t_ns, row = self._queue[0]
            t0 = self._imu_t0_ns
            outside = t0 is not None and t_ns < t0
            if final:
                outside = outside or t0 is None or t_ns > self.fuser.stream.t1_ns
            elif not outside and (t0 is None or not self.fuser.covers(t_ns)):
                break
            self._queue.popleft()
            if outside:
                self.dropped += 1
                continue
            out += self._bridge(t_ns)
            out += self.fuser.push(t_ns, row)
            self._prev_ns = t_ns
            self.fuser.forget()
        return out

    def _bridge(self, t_ns: int) -> list[Keyframe]:
        """IMU-only keyframes evenly spaced from the previous fix keyframe to `t_ns`."""
        out: list[Keyframe] = []
        if self._prev_ns is None:
            return out
        ta, step = self._prev_ns, round(self.cfg.keyframe_dt_s * 1e9)
        n = math.ceil((t_ns - ta) / step) - 1
        for i in range(1, n + 1):
            out += self.fuser.push(ta + round(i * (t_ns - ta) / (n + 1)), -1)
            self.fuser.forget()
        return out

    def finish(self) -> list[Keyframe]:
        """End of the streams: the fixes still waiting, and keyframes to the IMU's end.

        Raises:
            AlignmentError: No fix within the IMU's time span, or no heading found.
        """
        out = self._drain(final=True)
        if self._prev_ns is None:
            raise AlignmentError("no fix lies within the IMU's time span")
        t_end = self.fuser.stream.t1_ns
        if t_end > self._prev_ns:
            out += self._bridge(t_end)
            out += self.fuser.push(t_end, -1, force=True)
            self.fuser.forget()
        else:
            out += self.fuser.force_start()
        if self.fuser.alignment is None:
            raise AlignmentError("could not find the initial heading")
        return out


def fuse_fixes(
    imu: ImuBlock,
    fixes: FixTable | GrowingFixes,
    altitude: AltitudeBlock | None,
    imu_noise: ImuNoise,
    mode: str = "online",
    keyframe_dt_s: float | None = None,
    config: FuseConfig | None = None,
    body_T_imu: npt.ArrayLike | None = None,
    progress: bool = False,
) -> FusionResult:
    """Fuse fixes with the IMU (and altitude) into a trajectory with covariances.

    Args:
        imu: IMU samples (IMU frame; the body frame unless `body_T_imu` says otherwise).
        fixes: Position fixes in the flight's world frame (ENU).
        altitude: World z of the body from a barometer or altimeter, or None.
        imu_noise: The IMU's continuous-time noise model.
        mode: "online" (causal, the online back end) or "offline" (batch smoothing).
        keyframe_dt_s: Overrides `FuseConfig.keyframe_dt_s` [s].
        config: Everything else.
        body_T_imu: Pose of the IMU in the body frame, 4x4 (EuRoC T_BS); None: identity.
        progress: Show a progress bar.

    Returns:
        The states at every keyframe from the first fix to the end of the IMU.

    Raises:
        ValueError: A bad mode or setting.
        AlignmentError: No fix in the IMU's span, or the heading could not be found.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    cfg = config or FuseConfig()
    if keyframe_dt_s is not None:
        cfg = replace(cfg, keyframe_dt_s=keyframe_dt_s)
    extrinsic = None
    if body_T_imu is not None:
        m = np.asarray(body_T_imu, dtype=np.float64).reshape(4, 4)
        extrinsic = gtsam.Pose3(m)
    has_altitude = altitude is not None and len(altitude.t_ns) > 0
    stream = FixFuser(imu_noise, cfg, extrinsic, has_altitude, keep_graph=mode == "offline")
    events: Iterable[Event] = merge_events(
        imu_events(imu), altitude_events(altitude), fix_events(fixes)
    )
    kfs: list[Keyframe] = []
    bar = tqdm(total=len(fixes.t_ns), desc="fuse", unit="fix", disable=not progress, leave=False)
    for event in events:
        kfs += stream.feed(event)
        if isinstance(event, PositionFix):
            bar.update(1)
    kfs += stream.finish()
    bar.close()
    if stream.dropped:
        logger.warning("%d fixes lie outside the IMU's time span and are not used", stream.dropped)
    fuser = stream.fuser
    assert fuser.alignment is not None  # noqa: S101 (finish raises otherwise)
    smoothing_s = 0.0
    if mode == "offline":
        smoothing_s = fuser.smooth(kfs)
    return _result(kfs, mode, fuser.alignment, fuser.recoveries, stream.dropped, smoothing_s)


def _result(
    kfs: list[Keyframe],
    mode: str,
    alignment: Alignment,
    recoveries: list[SolverRecovery],
    dropped: int,
    smoothing_s: float,
) -> FusionResult:
    n = len(kfs)
    poses = np.zeros((n, 4, 4))
    vel, ba, bg = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    cov = np.zeros((n, 3, 3))
    yaw_sigma = np.zeros(n)
    for k, kf in enumerate(kfs):
        assert kf.state is not None and kf.bias is not None and kf.cov_pose is not None  # noqa: S101
        pose = kf.state.pose()
        poses[k] = pose.matrix()
        vel[k] = kf.state.velocity()
        ba[k] = kf.bias.accelerometer()
        bg[k] = kf.bias.gyroscope()
        cov[k] = position_cov_enu(pose, kf.cov_pose)
        yaw_sigma[k] = math.sqrt(max(0.0, float(xyyaw_cov_enu(pose, kf.cov_pose)[2, 2])))
    return FusionResult(
        t_ns=np.array([kf.t_ns for kf in kfs], np.int64),
        world_T_body=poses,
        velocity_world_mps=vel,
        bias_accel_mps2=ba,
        bias_gyro_radps=bg,
        cov_enu_m2=cov,
        yaw_sigma_rad=yaw_sigma,
        fix_index=np.array([kf.fix for kf in kfs], np.int64),
        fix_accepted=np.array([kf.accepted for kf in kfs], bool),
        gate_d2=np.array([kf.gate_d2 for kf in kfs]),
        step_ms=np.array([kf.step_ms for kf in kfs]),
        mode=mode,
        alignment=alignment,
        recoveries=tuple(recoveries),
        dropped_fixes=dropped,
        smoothing_s=smoothing_s,
    )
