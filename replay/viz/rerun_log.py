"""Rerun recording of a navigation run: `RerunRecorder` (`replay.viz.rerun_viewer` opens it).

The recording shows, in the world frame (ENU, metres; `rr.ViewCoordinates.RIGHT_HAND_Z_UP`):
the orthophoto as a textured quad on the ground, the reference grid, the planned path, the
ground truth, the localizer fixes (accepted green, rejected red) with their 3-sigma
covariance ellipses, and the fused track with its pose and 3-sigma ellipse; beside it the
live image over its best reference, the kernel-weight heat map over the window, and time
series of the IMU, the per-stage timings and the errors; `replay.viz.rerun_layout` lays it out.

Timelines are ``t_ns`` (a timestamp, the log's clock) and ``frame`` (the camera frame
index). The map, grid, path and truth are static and logged once. The fused track (one
segment a frame) and the fixes (one point a frame) are temporal; the default blueprint
shows them with a per-entity visible time range from the start to the time cursor, so
scrubbing shows the history up to that moment, while pose, ellipses and window show the
cursor's frame. Images (live, reference, heat map, window weights) are logged at most
`image_rate_hz`, so that a long flight stays within the viewer's memory. Everything in the
world view is drawn flat, just above the orthophoto (small z offsets keep the layers
apart); altitude is left to the plots.

Only `replay` imports rerun (DESIGN.md); entity paths live in `replay.viz.rerun_paths`.
"""

from __future__ import annotations

import logging
import math
import uuid
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr

from geonav.localize.fixes import LocalizerFix
from geonav.records import GroundTruth, ImuBlock
from geonav.refmap.store import ReferenceMap
from replay.viz import rerun_paths as P
from replay.viz.rerun_layout import (
    BLUE,
    GREEN,
    GRID_COLOUR,
    MAGENTA,
    PATH_COLOUR,
    RED,
    Z_FIX,
    Z_FUSED,
    Z_GRID,
    Z_PATH,
    Z_TRUTH,
    Z_WINDOW,
    decimate,
    default_blueprint,
    ellipse_xy,
    ground_quad,
    sigma3,
    timestamps,
    viridis_rgb,
    weight_heatmap,
    xyz,
)
from replay.viz.rerun_viewer import has_display, rerun_command

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


class RerunRecorder:
    """Writes one run's Rerun recording (an .rrd file, a spawned viewer, or memory).

    Owns its `rr.RecordingStream` (never the global one). Call `log_map` first (it also
    aims the default view at the path), then `log_truth` / `log_imu` once, `log_frame` per
    camera frame, and `close` (or use it as a context manager).

    Args:
        rrd_path: File to write; None keeps the recording in memory (see `memory`) unless
            `spawn` streams it to a viewer.
        application_id: Rerun application id; blueprints are per application.
        image_rate_hz: Most images (live, reference, heat map, window) per second of log
            time [Hz].
        spawn: Also start a viewer and stream to it.
        jpeg_quality: JPEG-compress live and reference images at this quality (None: raw).
        recording_name: Name shown in the viewer (default: the folder of `rrd_path`).
        viewer_url: Also stream to the Rerun viewer or gRPC server at this URL
            (``rerun+http://HOST:9876/proxy``).
    """

    def __init__(
        self,
        rrd_path: Path | None,
        *,
        application_id: str = "geonav",
        image_rate_hz: float = 2.0,
        spawn: bool = False,
        jpeg_quality: int | None = 90,
        recording_name: str | None = None,
        viewer_url: str | None = None,
    ) -> None:
        if not (math.isfinite(image_rate_hz) and image_rate_hz > 0):
            raise ValueError(f"image_rate_hz must be a positive number, got {image_rate_hz!r}")
        self.rrd_path = None if rrd_path is None else Path(rrd_path)
        self.viewer_url = viewer_url
        self.image_period_ns = round(1e9 / image_rate_hz)
        self.jpeg_quality = jpeg_quality
        self.rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()))
        self.rec.set_log_time_enabled(False)
        self.memory: rr.MemoryRecording | None = None
        if spawn and not has_display():
            logger.warning("no display: not starting a Rerun viewer")
            spawn = False
        if spawn:
            exe = rerun_command()
            try:
                rr.spawn(
                    connect=self.rrd_path is None,
                    executable_path=exe[0] if len(exe) == 1 else None,
                    recording=self.rec,
                )
            except RuntimeError as exc:  # no viewer: still write the file
                logger.warning("could not start the Rerun viewer: %s", str(exc).splitlines()[0])
                spawn = False
        if self.rrd_path is not None or viewer_url is not None:
            sinks: list[Any] = []
            if self.rrd_path is not None:
                self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(self.rrd_path))
            if viewer_url is not None:
                sinks.append(rr.GrpcSink(viewer_url))
            elif spawn:
                sinks.append(rr.GrpcSink())
            self.rec.set_sinks(*sinks)
        elif not spawn:
            self.memory = self.rec.memory_recording()
        self.rec.send_blueprint(default_blueprint())
        name = recording_name or (self.rrd_path.parent.name if self.rrd_path else None)
        if name:
            self.rec.send_recording_name(name)
        self.rec.log(P.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._style()
        self._last_image_ns: int | None = None
        self._refmap: ReferenceMap | None = None
        self._axis_length_m = 5.0
        self._last_fused_xy: FloatArray | None = None
        self._closed = False

    def _style(self) -> None:
        log = self.rec.log
        for path, names in ((P.IMU_GYRO, ["x", "y", "z"]), (P.IMU_ACCEL, ["x", "y", "z"])):
            log(path, rr.SeriesLines(names=names, colors=[RED, GREEN, BLUE]), static=True)
        log(P.ERROR_FUSED, rr.SeriesLines(names="fused", colors=BLUE), static=True)
        log(P.FUSED_SIGMA3, rr.SeriesLines(names="fused 3σ", colors=(120, 190, 255)), static=True)
        log(P.ERROR_FIX, rr.SeriesPoints(names="fix", colors=GREEN, marker_sizes=2.0), static=True)
        log(P.FIX_SIGMA3, rr.SeriesPoints(names="fix 3σ", colors=(150, 220, 150)), static=True)

    def log_map(self, refmap: ReferenceMap, max_side_px: int = 2048) -> None:
        """Static: the orthophoto under the path, the reference grid and the planned path.

        The orthophoto is rendered north up by the map's own renderer
        (`replay.viz.plots.map_overview`) over the path's bounding box grown by a view
        footprint, and drawn as a textured quad at z = 0 in the world frame. The default
        blueprint is re-sent to look down on that box.
        """
        from replay.viz.plots import map_overview

        self._refmap = refmap
        path_xy = refmap.path.world_xy
        grid_xy = refmap.grid.world_xyyaw[:, :2]
        pts = np.concatenate([path_xy, grid_xy]) if len(grid_xy) else path_xy
        margin = max(refmap.camera.footprint_m(refmap.altitude_m)) + 10.0
        box = np.concatenate([pts.min(axis=0) - margin, pts.max(axis=0) + margin])
        over = map_overview(refmap.root, box, max_side_px=max_side_px)
        if over is not None:
            self.rec.log(P.ORTHO, ground_quad(*over), static=True)
        keep = decimate(len(grid_xy), 50_000)
        self.rec.log(
            P.GRID,
            rr.Points3D(
                xyz(grid_xy[keep], Z_GRID), radii=rr.Radius.ui_points(0.6), colors=GRID_COLOUR
            ),
            static=True,
        )
        self.rec.log(
            P.PATH,
            rr.LineStrips3D(
                [xyz(path_xy, Z_PATH)], radii=rr.Radius.ui_points(1.5), colors=PATH_COLOUR
            ),
            static=True,
        )
        corners = refmap.camera.footprint_world([0.0, 0.0, 0.0], refmap.altitude_m)[0]
        self.rec.log(
            P.FUSED_FOOTPRINT,
            rr.LineStrips3D(
                [xyz(np.vstack([corners, corners[:1]]), 0.0)],
                radii=rr.Radius.ui_points(0.75),
                colors=(*BLUE, 150),
            ),
            static=True,
        )
        fp = min(refmap.camera.footprint_m(refmap.altitude_m))
        self._axis_length_m = max(2.0, 0.3 * fp)
        eye_box = np.concatenate([pts.min(axis=0) - fp / 2, pts.max(axis=0) + fp / 2])
        self.rec.send_blueprint(default_blueprint(eye_box))

    def log_truth(self, gt: GroundTruth, max_points: int = 20_000) -> None:
        """The true track: a static line strip, and the true position over time as columns."""
        if len(gt) == 0:
            return
        keep = decimate(len(gt), max_points)
        xy = gt.world_t_body[keep, :2]
        self.rec.log(
            P.TRUTH,
            rr.LineStrips3D([xyz(xy, Z_TRUTH)], radii=rr.Radius.ui_points(3.0), colors=MAGENTA),
            static=True,
        )
        self.rec.log(P.TRUTH_POSE, rr.Points3D.from_fields(colors=MAGENTA), static=True)
        self.rec.send_columns(
            P.TRUTH_POSE,
            indexes=[rr.TimeColumn(P.TIMELINE_TIME, timestamp=timestamps(gt.t_ns[keep]))],
            columns=rr.Points3D.columns(
                positions=xyz(xy, Z_TRUTH), radii=np.full(len(xy), -4.0, np.float32)
            ),
        )

    def log_imu(self, imu: ImuBlock, max_rate_hz: float = 50.0) -> None:
        """Gyro and accelerometer x/y/z as time series on ``t_ns``, block means at max_rate_hz."""
        n = len(imu)
        if n == 0:
            return
        t = np.asarray(imu.t_ns, dtype=np.int64)
        dt = float(np.median(np.diff(t))) if n > 1 else math.inf
        k = max(1, math.ceil(1e9 / (dt * max_rate_hz))) if math.isfinite(dt) and dt > 0 else 1
        m = n // k if n >= k else 1
        k = min(k, n)

        def blocks(a: npt.NDArray[Any]) -> FloatArray:
            return np.asarray(a[: m * k], dtype=np.float64).reshape(m, k, -1).mean(axis=1)

        times = timestamps(blocks(t[:, None])[:, 0].round().astype(np.int64))
        for path, values in ((P.IMU_GYRO, imu.gyro_radps), (P.IMU_ACCEL, imu.accel_mps2)):
            self.rec.send_columns(
                path,
                indexes=[rr.TimeColumn(P.TIMELINE_TIME, timestamp=times)],
                columns=rr.Scalars.columns(scalars=blocks(values)),
            )

    def log_frame(
        self,
        frame_index: int,
        t_ns: int,
        fused_world_T_body: npt.ArrayLike | None,
        fused_cov_xy_m2: npt.ArrayLike | None,
        fix: LocalizerFix | None,
        timings_ms: Mapping[str, float],
        live_u8: npt.NDArray[np.uint8] | None = None,
        best_ref_u8: npt.NDArray[np.uint8] | None = None,
        window_xy: npt.ArrayLike | None = None,
        window_weights: npt.ArrayLike | None = None,
        window_lateral_index: npt.ArrayLike | None = None,
        window_station_m: npt.ArrayLike | None = None,
        truth_xy: npt.ArrayLike | None = None,
    ) -> None:
        """Log one camera frame on both timelines.

        Args:
            frame_index: Camera frame index (the ``frame`` timeline).
            t_ns: Frame time on the log's clock [ns] (the ``t_ns`` timeline).
            fused_world_T_body: Fused body pose in the world frame, (4, 4); None: no pose.
            fused_cov_xy_m2: Fused horizontal position covariance, world frame (2, 2) [m^2].
            fix: This frame's localizer result, any status; None: not localized.
            timings_ms: Per-stage wall time [ms]; the fix's own timings are added under
                their names unless given here.
            live_u8: The live camera image (H, W) uint8.
            best_ref_u8: The best reference view (H, W) uint8; None renders it from the
                map given to `log_map` (the fix's `best_index`).
            window_xy: World positions of the window's references (K, 2) [m]; None takes
                them from the map's grid over `fix.window`.
            window_weights: Kernel weight of each window reference (K,).
            window_lateral_index: Lateral index of each (K,); None: from the grid.
            window_station_m: Along-track station of each (K,) [m]; None: from the grid.
            truth_xy: True horizontal position at t_ns, world frame (2,) [m]: adds errors.
        """
        if self._closed:
            raise ValueError("RerunRecorder is closed")
        rec = self.rec
        rec.set_time(P.TIMELINE_FRAME, sequence=int(frame_index))
        rec.set_time(P.TIMELINE_TIME, timestamp=np.datetime64(int(t_ns), "ns"))
        truth = None if truth_xy is None else np.asarray(truth_xy, dtype=np.float64).reshape(2)
        if truth is not None:  # also on the frame timeline, which the IMU-rate columns lack
            rec.log(P.TRUTH_POSE, rr.Points3D(xyz(truth, Z_TRUTH), radii=-4.0))

        self._log_fused(fused_world_T_body, fused_cov_xy_m2, truth)
        self._log_fix(fix, truth)
        times = dict(fix.timings_ms) if fix is not None else {}
        times.update(timings_ms)
        for stage, ms in times.items():
            if math.isfinite(ms):
                rec.log(P.timing_path(stage), rr.Scalars(float(ms)))

        due = self._last_image_ns is None or (
            t_ns - self._last_image_ns >= 0.95 * self.image_period_ns
        )
        if due:
            logged = self._log_images(live_u8, best_ref_u8, fix)
            logged |= self._log_window(
                fix, window_xy, window_weights, window_lateral_index, window_station_m
            )
            if logged:
                self._last_image_ns = int(t_ns)

    def log_fused(
        self,
        frame_index: int,
        t_ns: int,
        fused_world_T_body: npt.ArrayLike,
        fused_cov_xy_m2: npt.ArrayLike | None,
        truth_xy: npt.ArrayLike | None = None,
    ) -> None:
        """Log only the fused pose of a frame (an offline pass after `log_frame` without one)."""
        if self._closed:
            raise ValueError("RerunRecorder is closed")
        self.rec.set_time(P.TIMELINE_FRAME, sequence=int(frame_index))
        self.rec.set_time(P.TIMELINE_TIME, timestamp=np.datetime64(int(t_ns), "ns"))
        truth = None if truth_xy is None else np.asarray(truth_xy, dtype=np.float64).reshape(2)
        self._log_fused(fused_world_T_body, fused_cov_xy_m2, truth)

    def _log_fused(
        self,
        fused_world_T_body: npt.ArrayLike | None,
        fused_cov_xy_m2: npt.ArrayLike | None,
        truth: FloatArray | None,
    ) -> None:
        rec = self.rec
        if fused_world_T_body is not None:
            T = np.asarray(fused_world_T_body, dtype=np.float64).reshape(4, 4)
            xy = T[:2, 3]
            rec.log(
                P.FUSED_POSE,
                rr.Transform3D(translation=[xy[0], xy[1], Z_FUSED], mat3x3=T[:3, :3]),
                rr.TransformAxes3D(axis_length=self._axis_length_m),
                rr.Points3D([[0.0, 0.0, 0.0]], radii=rr.Radius.ui_points(4.0), colors=BLUE),
            )
            if self._last_fused_xy is not None:  # one segment a frame: the view shows history
                segment = np.stack([self._last_fused_xy, xy])
                rec.log(
                    P.FUSED_TRACK,
                    rr.LineStrips3D(
                        [xyz(segment, Z_FUSED)], radii=rr.Radius.ui_points(1.5), colors=BLUE
                    ),
                )
            self._last_fused_xy = xy.copy()
            if truth is not None:
                rec.log(P.ERROR_FUSED, rr.Scalars(float(np.hypot(*(xy - truth)))))
        if fused_cov_xy_m2 is not None and self._last_fused_xy is not None:
            cov = np.asarray(fused_cov_xy_m2, dtype=np.float64).reshape(2, 2)
            ring = ellipse_xy(self._last_fused_xy, cov)
            if ring is not None:
                rec.log(
                    P.FUSED_COV,
                    rr.LineStrips3D(
                        [xyz(ring, Z_FUSED)], radii=rr.Radius.ui_points(1.5), colors=BLUE
                    ),
                )
                rec.log(P.FUSED_SIGMA3, rr.Scalars(sigma3(cov)))

    def _log_fix(self, fix: LocalizerFix | None, truth: FloatArray | None) -> None:
        rec = self.rec
        if fix is None or not np.all(np.isfinite(fix.world_xy)):
            rec.log(P.FIX_CURRENT, rr.Clear(recursive=False))
            rec.log(P.FIX_ELLIPSE, rr.Clear(recursive=False))
            return
        colour = GREEN if fix.accepted else RED
        label = fix.status.value
        rec.log(
            P.FIX_CURRENT,
            rr.Points3D(
                xyz(fix.world_xy, Z_FIX),
                radii=rr.Radius.ui_points(4.0),
                colors=colour,
                labels=label,
                show_labels=False,
            ),
        )
        ring = ellipse_xy(fix.world_xy, fix.cov_xy_m2)
        if ring is None:
            rec.log(P.FIX_ELLIPSE, rr.Clear(recursive=False))
        else:
            rec.log(
                P.FIX_ELLIPSE,
                rr.LineStrips3D([xyz(ring, Z_FIX)], radii=rr.Radius.ui_points(1.0), colors=colour),
            )
            rec.log(P.FIX_SIGMA3, rr.Scalars(sigma3(fix.cov_xy_m2)))
        rec.log(
            P.FIXES_ACCEPTED if fix.accepted else P.FIXES_REJECTED,
            rr.Points3D(xyz(fix.world_xy, Z_FIX), radii=rr.Radius.ui_points(1.5), colors=colour),
        )
        if truth is not None:
            rec.log(P.ERROR_FIX, rr.Scalars(float(np.hypot(*(fix.world_xy - truth)))))

    def _log_images(
        self,
        live_u8: npt.NDArray[np.uint8] | None,
        best_ref_u8: npt.NDArray[np.uint8] | None,
        fix: LocalizerFix | None,
    ) -> bool:
        if best_ref_u8 is None and fix is not None and fix.best_index >= 0 and self._refmap:
            try:
                best_ref_u8 = self._refmap.view(fix.best_index)
            except Exception as exc:  # a picture is not worth failing a run for
                logger.debug("no reference view %d: %s", fix.best_index, exc)
        logged = False
        for path, img in ((P.LIVE_IMAGE, live_u8), (P.REFERENCE_IMAGE, best_ref_u8)):
            if img is None:
                continue
            image = rr.Image(np.ascontiguousarray(img, dtype=np.uint8))
            self.rec.log(path, image if self.jpeg_quality is None else image.compress(
                jpeg_quality=self.jpeg_quality))  # fmt: skip
            logged = True
        return logged

    def _log_window(
        self,
        fix: LocalizerFix | None,
        window_xy: npt.ArrayLike | None,
        weights: npt.ArrayLike | None,
        lateral_index: npt.ArrayLike | None,
        station_m: npt.ArrayLike | None,
    ) -> bool:
        if weights is None:
            return False
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if len(w) == 0:
            return False
        grid = self._refmap.grid if self._refmap is not None else None
        if grid is not None and fix is not None:  # fill in what was not given from the grid
            idx = np.arange(len(grid))[slice(*fix.window)]
            if len(idx) == len(w):
                window_xy = grid.world_xyyaw[idx, :2] if window_xy is None else window_xy
                station_m = grid.station_m[idx] if station_m is None else station_m
                lateral_index = grid.lateral_index[idx] if lateral_index is None else lateral_index
        logged = False
        if window_xy is not None:
            xy = np.asarray(window_xy, dtype=np.float64).reshape(-1, 2)
            if len(xy) == len(w):
                top = np.nanmax(w) if np.any(np.isfinite(w)) else math.nan
                norm = np.nan_to_num(np.clip(w / top if top > 0 else w, 0.0, 1.0))
                # Points are drawn opaque: show only where the weight is, bigger where heavier.
                sel = norm >= 0.02
                self.rec.log(
                    P.WINDOW,
                    rr.Points3D(
                        xyz(xy[sel], Z_WINDOW),
                        radii=-(1.0 + 2.0 * norm[sel]),  # UI points
                        colors=viridis_rgb(norm[sel]),
                    ),
                )
                logged = True
        if station_m is not None and lateral_index is not None:
            try:
                heat = weight_heatmap(w, station_m, lateral_index)
            except ValueError as exc:
                logger.debug("no heat map: %s", exc)
            else:
                self.rec.log(P.HEATMAP_WEIGHTS, rr.Image(heat, magnification_filter="Nearest"))
                logged = True
        return logged

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        if self._closed:
            return
        try:
            # a viewer that stopped listening must not hold the run
            self.rec.flush(timeout_sec=5.0) if self.viewer_url else self.rec.flush()
        except RuntimeError as exc:  # a viewer that went away; the file sink is flushed anyway
            logger.warning("rerun: %s", exc)
        if self.memory is None:
            self.rec.disconnect()
        self._closed = True
        logger.info("rerun recording %s", self.rrd_path or "in memory")

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
