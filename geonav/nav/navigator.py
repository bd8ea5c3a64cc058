"""The navigator: the streaming core that drives the kernel localizer with the graph's prediction.

`Navigator.feed` takes sensor events one at a time (`geonav.nav.events`); each camera
frame, once the IMU (and altitude) streams reach it, is navigated:

1. preintegrate the IMU since the last keyframe and predict the state and its (x, y, yaw)
   covariance (`geonav.nav.fuser.Fuser`, the same factors as ``geonav nav --fixes``);
2. choose the reference window from the prediction: the paper's +-4 m along track around
   the predicted station while the prediction is good; when `search_sigmas` along-track
   sigmas reach past the window, a coarse search over +-(search_sigmas sigma + 4 m)
   first finds the best reference, and the +-4 m window is centred on it (after a
   blackout, a bad start, a run of rejected fixes);
3. localize (`geonav.localize.localizer.Localizer`): a fix with the paper's weight
   covariance times the map's calibrated scale (`geonav.localize.calibration`), or a
   status that says why not;
4. gate the fix against the prediction (chi-square) and add the kernel pose factor, the
   CombinedImuFactor and the altitude factor; update the online back end (fixed-lag
   smoother); read the estimate.

Every frame gets a pose once the start-up has found one: with no fix (rejected, no image)
the keyframe has its IMU factor and the estimate coasts on the prediction.

Start-up. Without a start pose the first frames are searched over the whole map; with one
(`StartPose`), over +-(3 sigma + 4 m) of its station, widening with the time since the start
at `max_speed_mps` and falling back to the whole map after `start_search_frames` frames
without a fix. The graph starts only on a consensus of fixes that agree with each other
(and with the start pose), and fixes are taken once running only when their neighbours
agree (`geonav.nav.navigator_checks`, `geonav.nav.integrity`). It then starts as
``geonav nav --fixes`` does (roll and pitch from gravity, yaw from the fixes' headings,
the buffered keyframes solved together), and those first frames are reported with the
start-up solution. A start pose with a heading starts the graph at the first frame on the
IMU alone. Each frame carries a status (`NavFrame.status`).

Offline (`Navigator(keep_graph=True)` + `smooth`), the online pass makes the windows and
the gate decisions, then every factor is smoothed at once by batch Levenberg-Marquardt.
Faults are injected outside the core, on the event stream (`replay.runs.faults`).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

from factors.imu import ImuNoise
from geonav.errors import GeonavError
from geonav.localize.calibration_store import stored_calibration
from geonav.localize.config import map_scale
from geonav.localize.fixes import FixStatus
from geonav.localize.localizer import Localizer
from geonav.nav.events import AltitudeSample, Event, ImuSample
from geonav.nav.fix_model import FixModel, Scaled
from geonav.nav.frame_warp import (
    NOT_COVERED,
    FrameWarp,
    measure_tilt,
    tilt_meter,
    tilts_with_body,
    warped_frame,
)
from geonav.nav.fuser import Fuser
from geonav.nav.integrity import Innovations
from geonav.nav.keyframe_factors import Keyframe
from geonav.nav.nav_frame import NavFrame
from geonav.nav.navigator_checks import NavigatorChecks
from geonav.nav.navigator_config import NavigatorConfig, StartPose
from geonav.nav.visual_odometry import Odometry, OdometryTrack
from geonav.records import CameraFrame, SolverRecovery
from geonav.refmap.store import ReferenceMap

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

DITHER_SEED = 2024
"""Seed of the de-rotation dither (`NavigatorConfig.heading_dither_deg`)."""


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class Navigator(NavigatorChecks):
    """Navigates a flight frame by frame against a reference map.

    It consumes sensor events one at a time (`feed`: `geonav.nav.events.ImuSample`,
    `AltitudeSample`, `geonav.records.CameraFrame`) and returns the frames whose pose
    became known. Each stream must arrive in its own time order; a camera frame may arrive
    after the IMU samples that follow it, and waits until the IMU (and altitude) reach it
    (`geonav.nav.fuser.Fuser.covers`). Online, memory is bounded by the smoother's lag.

    Args:
        refmap: An opened map with codes (`geonav map train`).
        imu_noise: The IMU's noise model.
        config: Settings.
        body_T_imu: IMU pose in the body frame (EuRoC T_BS), or None for identity.
        altitude: The flight has an altitude (world z) stream.
        start: A given start position, or None to search the whole map.
        keep_graph: Keep every factor for `smooth` (offline); False keeps memory bounded.
        threads: onnxruntime threads of the map's encoder.
        localizer: Use this localizer instead of the map's own (anything with the
            `geonav.localize.localizer.Localizer.localize` signature and its `config`).
        frame_warp: Turns a live image into the map's camera under the prediction
            (`geonav.nav.frame_warp`); None: images are already the map's camera's.
    """

    def __init__(
        self,
        refmap: ReferenceMap,
        imu_noise: ImuNoise,
        config: NavigatorConfig | None = None,
        body_T_imu: npt.ArrayLike | None = None,
        altitude: bool = False,
        start: StartPose | None = None,
        keep_graph: bool = False,
        threads: int = 1,
        localizer: Any | None = None,
        frame_warp: FrameWarp | None = None,
    ) -> None:
        cfg = config or NavigatorConfig()
        self.frame_warp = frame_warp
        self.tilt_meter = tilt_meter(frame_warp, refmap) if cfg.tilt_from_image else None
        fixed = frame_warp if tilts_with_body(frame_warp) else None
        self.odometry = OdometryTrack(refmap.camera, cfg.vo_sigma_px, fixed) if cfg.vo else None
        self._last_tilt_ns: int | None = None
        self.config = cfg
        self.refmap = refmap
        self.start = start
        self.localizer = localizer or Localizer(refmap, config=cfg.localizer, threads=threads)
        if refmap.manifest.get("path", {}).get("world_xy") is None:
            raise GeonavError(f"{refmap.root}: the map has no path (manifest 'path.world_xy')")
        self.path = refmap.path
        stations = refmap.grid.station_m
        self._s_lo, self._s_hi = float(stations[0]), float(stations[-1])
        angles = tuple(float(a) for a in self.localizer.config.heading_angles_deg)
        self.model = FixModel.resolve(cfg, stored_calibration(refmap), angles, str(refmap.root))
        """The fixes' error model: the map's calibration, resolved against the settings."""
        extrinsic = None
        if body_T_imu is not None:
            extrinsic = gtsam.Pose3(np.asarray(body_T_imu, dtype=np.float64).reshape(4, 4))
        self._map_altitude_m = float(refmap.altitude_m)
        self._fix_z = (math.nan, math.nan)
        if not altitude:
            self._fix_z = (float(refmap.altitude_m), cfg.fix_z_sigma_m)
        fuse_cfg = replace(
            cfg.fuse,
            fix_coloured_fraction=self.model.coloured_fraction,
            fix_view_fraction=self.model.view_fraction,
        )
        self._fuser_args = (imu_noise, fuse_cfg, extrinsic, altitude, keep_graph)
        self.fuser = Fuser(*self._fuser_args)
        self.fixes = self.fuser.fixes
        self.keep_graph = keep_graph
        self._scale = (
            map_scale(refmap.altitude_m, refmap.grid.config.spacing_m)
            if cfg.localizer.scale_to_map
            else 1.0
        )
        self._max_search_m = cfg.max_search_half_m * self._scale
        self.innovations = Innovations(cfg.integrity)
        """The recent fixes' innovations (`geonav.nav.integrity`)."""
        self.startups_refused = 0
        """Start-up solutions refused as inconsistent with their fixes."""
        self._pre: list[NavFrame] = []  # searching: the frames of the consensus window
        self._scaled: dict[int, Scaled] = {}  # searching: candidate fixes' scaled models
        self._startup: dict[int, tuple[FloatArray, FloatArray]] = {}  # start-up fixes: xy, cov
        self._keyframes: list[Keyframe] = []  # all solved keyframes (offline only)
        self._waiting: dict[int, NavFrame] = {}  # pushed, not solved yet (start-up)
        self._frames: deque[CameraFrame] = deque()  # arrived, waiting for the IMU
        self._n_frames = 0  # camera frames arrived
        self.last_frame_ns: int | None = None
        """Time of the newest frame navigated (its localizer's `last_weights` are its)."""
        self._first_t_ns: int | None = None
        self._misses = 0  # frames without a usable fix since start / last fix
        self._rejected = 0  # ... of them with an image (no fix, or one refused)
        self._dither_rng = np.random.default_rng(DITHER_SEED)
        self._last_pushed_ns: int | None = None
        self._last_used_ns: int | None = None  # time of the newest fix the graph took
        self._last_added_xy: FloatArray | None = None  # position of the newest fix in the table

    # -- windows ----------------------------------------------------------------------------

    def _window(
        self, t_ns: int, pred: Any | None
    ) -> tuple[float, float, str, FloatArray | None, float, float]:
        """(station, search half length, how, predicted xy, along sigma, yaw offset)."""
        cfg = self.config
        half = self.localizer.config.window_half_m
        whole = 0.5 * (self._s_hi - self._s_lo) + half
        middle = 0.5 * (self._s_lo + self._s_hi)
        if pred is not None:
            state, cov, _ = pred
            xy = np.asarray(state.pose().translation(), dtype=np.float64)[:2]
            station = float(self.path.project(xy[None])[0][0])
            tangent = float(self.path.tangent_yaw_at(station)[0])
            u = np.array([math.cos(tangent), math.sin(tangent)])
            sigma = math.sqrt(max(0.0, float(u @ cov[0:2, 0:2] @ u)))
            reach = cfg.search_sigmas * sigma
            widen = min(self._rejected // cfg.widen_after_frames, 10)
            if widen:  # fixes rejected in a row: the search doubles, whatever the sigma
                reach = max(reach, half * (2**widen - 1))
            offset = 0.0
            if cfg.derotate and math.sqrt(max(0.0, float(cov[2, 2]))) < cfg.derotate_max_sigma_rad:
                rot = state.pose().rotation().matrix()
                yaw = math.atan2(rot[1, 0], rot[0, 0])
                fixed = self.localizer.refmap.grid.config.heading_deg  # an area's tracks
                ref_yaw = tangent if fixed is None else math.radians(fixed)
                offset = math.remainder(yaw - ref_yaw, 2 * math.pi)
                offset = offset if abs(offset) <= cfg.derotate_max_rad else 0.0
            if reach + 1.0 <= half:
                return station, half, "prediction", xy, sigma, offset
            return station, min(self._max_search_m, reach + half), "coarse", xy, sigma, offset
        if self.start is not None and self._misses < cfg.start_search_frames:
            xy = np.asarray(self.start.world_xy, dtype=np.float64)
            station = float(self.path.project(xy[None])[0][0])
            dt = 0.0 if self._first_t_ns is None else (t_ns - self._first_t_ns) * 1e-9
            reach = 3.0 * self.start.sigma_m + cfg.max_speed_mps * dt
            return station, min(self._max_search_m, reach + half), "start", None, math.nan, 0.0
        return middle, whole, "map", None, math.nan, 0.0

    # -- fixes --------------------------------------------------------------------------------

    def _take_as(self, nf: NavFrame, motion: tuple[float, float] | None) -> Scaled | None:
        """The frame's fix as the graph takes it, chained over `motion` (None: unknown).

        The decorrelation from the previous fix in the graph is x = a |da| + c |dc| for the
        motion (da, dc) along and across the path since then (`fix_decorrelation_per_m`).
        """
        assert nf.fix is not None  # noqa: S101
        x = moved = None
        if motion is not None:
            a, c = self.model.decorrelation_per_m
            x, moved = a * abs(motion[0]) + c * abs(motion[1]), math.hypot(*motion)
        nf.fix_inflation = self.model.kappa(x)
        return self.model.scaled(nf.fix, x, moved)

    # -- events ---------------------------------------------------------------------------------

    def feed(self, event: Event) -> list[NavFrame]:
        """Take one sensor event; returns the frames whose pose became known, in time order.

        Raises:
            TypeError: Not an IMU sample, altitude sample or camera frame.
            ValueError: A stream's times do not increase.
        """
        if isinstance(event, ImuSample):
            self.fuser.add_imu(event.t_ns, event.gyro_radps, event.accel_mps2)
        elif isinstance(event, AltitudeSample):
            self.fuser.add_altitude(event.t_ns, event.altitude_m)
        elif isinstance(event, CameraFrame):
            newest = self._frames[-1].t_ns if self._frames else self._last_pushed_ns
            if newest is not None and event.t_ns <= newest:
                raise ValueError(f"frame times must increase: {event.t_ns} after {newest}")
            if event.frame_index < 0:
                event = replace(event, frame_index=self._n_frames)
            self._n_frames += 1
            self._frames.append(event)
        else:
            raise TypeError(
                f"the navigator takes IMU, altitude and camera events, got {type(event)}"
            )
        return self._drain(final=False)

    def _drain(self, final: bool) -> list[NavFrame]:
        """Navigate the waiting frames the IMU and altitude cover (all of them at the end)."""
        out: list[NavFrame] = []
        while self._frames and (final or self.fuser.covers(self._frames[0].t_ns)):
            fr = self._frames.popleft()
            self.last_frame_ns = fr.t_ns
            out += self._step(fr.t_ns, fr.image_gray_u8, fr.frame_index, why=fr.bad_reason)
            self.fuser.forget()
        return out

    # -- the step -------------------------------------------------------------------------------

    def _step(
        self, t_ns: int, image_u8: npt.NDArray[np.uint8] | None, frame_index: int, why: str = ""
    ) -> list[NavFrame]:
        """Navigate one camera frame.

        Args:
            t_ns: Frame time, after the previous frame's [ns].
            image_u8: The greyscale image at the map camera's size, or None (unreadable).
            frame_index: The frame's index in the flight.
            why: Why the image is None (recorded).

        Returns:
            The frames whose pose became known with this step, in time order: usually this
            one; at start-up, the buffered ones with the start-up solution; frames that come
            before the first fix are returned without a pose.
        """
        t_start = time.perf_counter()
        tm: dict[str, float] = {}
        t_ns = int(t_ns)
        if self._last_pushed_ns is not None and t_ns <= self._last_pushed_ns:
            raise ValueError(f"frame times must increase: {t_ns} after {self._last_pushed_ns}")
        if self._first_t_ns is None:
            self._first_t_ns = t_ns
        nf = NavFrame(frame_index=int(frame_index), t_ns=t_ns)
        if image_u8 is None:
            nf.image = why or "unreadable"
        out: list[NavFrame] = []
        if self.fuser.started:
            self._bridge(t_ns)

        # 1. predict
        ta = time.perf_counter()
        pred = self.fuser.predict(t_ns) if self.fuser.started else None
        tm["predict"] = _ms(ta)

        # 2. window, 3. localize
        station, search_half, how, pred_xy, sigma_along, yaw_offset = self._window(t_ns, pred)
        cfg = self.config
        if pred is not None and cfg.derotate and cfg.heading_dither_deg > 0:
            yaw_offset += math.radians(cfg.heading_dither_deg) * float(self._dither_rng.normal())
        nf.search, nf.predicted_xy, nf.predicted_sigma_along_m = how, pred_xy, sigma_along
        nf.search_half_m = search_half
        ta = time.perf_counter()
        raw_u8 = image_u8
        if image_u8 is not None and self.frame_warp is not None:
            image_u8, ypr = warped_frame(self.frame_warp, image_u8, pred, self._map_altitude_m)
            nf.image = NOT_COVERED if image_u8 is None else nf.image
            nf.levelled_ypr_rad = ypr if tilts_with_body(self.frame_warp) else None
        if image_u8 is not None:
            alt = None
            if pred is not None and self.config.scale_to_map_altitude:
                alt = float(pred[0].pose().z())
            nf.fix = self.localizer.localize(
                image_u8, station, t_ns, search_half, yaw_offset, altitude_m=alt
            )
        tm["localize"] = _ms(ta)
        odometry = None
        if self.odometry is not None:
            ta = time.perf_counter()
            kf, alt_m = self.fuser.last if self.fuser.started else None, self._map_altitude_m
            odometry = self.odometry.step(t_ns, image_u8, pred, kf, alt_m, raw_u8)
            tm["vo"] = _ms(ta)
        scaled = None
        if nf.fix is not None and nf.fix.status is FixStatus.OK:
            scaled = self._take_as(nf, self._motion(t_ns, pred))
            last, every_ns = self._last_tilt_ns, self.config.tilt_every_s * 1e9
            due = last is None or t_ns - last >= every_ns
            if self.tilt_meter is not None and raw_u8 is not None and due:
                ta = time.perf_counter()
                measure_tilt(self.tilt_meter, raw_u8, nf, pred, self._map_altitude_m)
                self._last_tilt_ns = t_ns if nf.tilt_up_body is not None else last
                tm["tilt"] = _ms(ta)

        # 4. factors and update
        ta = time.perf_counter()
        out += self._push(nf, scaled, pred, odometry)
        tm["update"] = _ms(ta)
        tm["total"] = _ms(t_start)
        nf.timings_ms = tm
        if nf.fix_used:
            self._misses = self._rejected = 0
            self._last_used_ns = t_ns
        else:
            self._misses += 1
            self._rejected += image_u8 is not None
        return sorted(out, key=lambda f: f.t_ns)

    def _bridge(self, t_ns: int) -> None:
        """IMU-only keyframes across a gap between frames longer than the keyframe step."""
        dt_ns = round(self.config.fuse.keyframe_dt_s * 1e9)
        assert self._last_pushed_ns is not None  # noqa: S101
        while t_ns - self._last_pushed_ns > 1.5 * dt_ns:
            t = self._last_pushed_ns + dt_ns
            self._store(self.fuser.push(t, -1))
            self._last_pushed_ns = t

    def _store(self, kfs: list[Keyframe]) -> list[NavFrame]:
        done = []
        for kf in kfs:
            if self.keep_graph:
                self._keyframes.append(kf)
            nf = self._waiting.pop(kf.t_ns, None)
            if nf is None:
                continue
            nf.set_state(kf, self.config.map_bias_sigma_m)
            nf.recovery = kf.recovery
            if kf.fix >= 0:
                nf.fix_used = kf.accepted
                nf.gate_d2 = kf.gate_d2
            done.append(nf)
        return done

    def _add_fix(self, nf: NavFrame, scaled: Scaled, pred: Any | None = None) -> int:
        """Put the frame's fix in the graph's table; its row.

        Its error is chained to the previous fix's over the motion the prediction `pred`
        gives since the last used fix, or, where there is none (the start-up, and the
        frames buffered during it), over the distance between the two fixes
        (`_fix_motion`), not taken as independent.
        """
        fix = nf.fix
        assert fix is not None  # noqa: S101
        motion = self._motion(nf.t_ns, pred)
        scaled = self._take_as(nf, motion or self._fix_motion(fix)) or scaled
        cov, yaw, std_yaw, rho, rho_view = scaled
        self._last_added_xy = np.asarray(fix.world_xy, dtype=np.float64)
        k = self.model.yaw_per_z_rad_per_m
        return self.fixes.append(
            fix.t_ns,
            fix.world_xy,
            cov,
            yaw,
            std_yaw,
            *self._fix_z,
            rho_prev=rho,
            rho_view_prev=rho_view,
            ref_ypr_rad=nf.levelled_ypr_rad,
            tilt_up_body=nf.tilt_up_body,
            std_tilt_rad=nf.tilt_sigma_rad,
            yaw_per_z_rad_per_m=k,
            yaw_z_ref_m=float(fix.scale) * self.refmap.altitude_m if math.isfinite(k) else math.nan,
        )

    def _push(
        self,
        nf: NavFrame,
        scaled: Scaled | None,
        pred: Any | None,
        odometry: Odometry | None = None,
    ) -> list[NavFrame]:
        fuser = self.fuser
        if fuser.n_keyframes == 0:  # searching: no start-up consensus yet
            return self._search(nf, scaled)
        row = -1
        if scaled is not None:
            assert nf.fix is not None  # noqa: S101
            if fuser.started:
                ok = self._agrees(nf, scaled, pred)
            else:
                ok = self._fits_startup(nf, scaled)
            if ok:
                row = self._add_fix(nf, scaled, pred)
        self._waiting[nf.t_ns] = nf
        was_started = fuser.started
        pim = pred[2] if pred is not None else None
        kfs = fuser.push(nf.t_ns, row, pim, odometry=odometry)
        self._last_pushed_ns = nf.t_ns
        if not was_started:
            return self._started(kfs) if fuser.started else []
        done = self._store(kfs)
        self._after_step(nf, pred)
        return done

    def finish(self) -> list[NavFrame]:
        """End of the flight: solve the frames still waiting for the start-up.

        The frames still waiting for the IMU are navigated with what there is; those waiting
        for the start-up get its solution of what there is, or are returned without a pose.
        """
        out = self._drain(final=True)
        out += [self._release(f) for f in self._pre]
        self._pre = []
        if self._waiting and not self.fuser.started and self.fuser.pending:
            try:
                out += self._started(self.fuser.force_start())
            except GeonavError as exc:
                logger.warning("no start-up solution at the end of the flight: %s", exc)
        out += list(self._waiting.values())
        self._waiting.clear()
        return sorted(out, key=lambda f: f.t_ns)

    def smooth(self) -> dict[int, Keyframe]:
        """Offline: smooth every factor at once; the smoothed keyframes by time.

        Raises:
            RuntimeError: The navigator was not made with ``keep_graph=True``.
        """
        if not self.keep_graph:
            raise RuntimeError("smooth() needs Navigator(keep_graph=True)")
        if not self._keyframes:
            return {}
        self.fuser.smooth(self._keyframes)
        return {kf.t_ns: kf for kf in self._keyframes}

    @property
    def cov_scale(self) -> float:
        """Scale of the fixes' position covariance the graph takes [-]."""
        return self.model.cov_scale

    @property
    def yaw_var_scale(self) -> float:
        """Scale of the fixes' heading variance the graph takes [-]."""
        return self.model.yaw_var_scale

    @property
    def recoveries(self) -> list[SolverRecovery]:
        """What was done about GTSAM failures (online and offline), in order."""
        return list(self.fuser.recoveries)
