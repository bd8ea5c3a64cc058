"""`geonav nav --live`: navigate sensor streams as they arrive, and tell an autopilot.

Three threads. The source (`replay.live.playback.Playback`: a logged flight played in
wall-clock time, or `--rate` times faster; or `replay.live.mavlink_in.MavlinkSource`:
an autopilot's IMU and barometer, frames from a folder or a stream) delivers IMU,
altitude and camera events as they come; IMU samples also go straight to the outputs'
`StatePropagator`. The navigator (this thread) takes the events in arrival order, as
`geonav nav` does a log;
a camera frame that finds more than `max_behind` frames queued behind it is dropped
(kept as a frame without image, ``image = "dropped"``) so the navigator never falls
further behind the camera. The outputs send, every 1 / `out_rate_hz` of sensor time, the
newest solved state propagated on the IMU to now (`replay.live.outputs`), so a slow frame
never stalls them; nothing but heartbeats goes out before the start-up is consistent.

The run folder gets what any online nav run gets (``trajectory.tum``, ``frames.jsonl``,
``track.geojson``, ``run.json``, ``metrics.json`` with ground truth), plus
``outputs.jsonl`` (every state sent, `replay.live.messages.json_record`, with its wall
time) and a ``live`` section in ``run.json`` and ``metrics.json``: messages sent, send
errors, frames dropped, the most frames queued, the output's interval in sensor time
(median, worst) and its largest gap in wall time, the latency from a frame's arrival to
its solved state and to the first message that carries it (median, p95), whether the run
was stopped, and the source's health counts. Ctrl-C or SIGTERM ends a live run: what it
has is written as any run's.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import signal
import socket
import threading
import time
import urllib.parse
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from factors.errors import FactorsError
from geonav.errors import GeonavError, InputError
from geonav.evaluate import json_safe
from geonav.files import atomic_dir
from geonav.localize.localizer import Localizer
from geonav.nav.events import ImuSample
from geonav.nav.nav_frame import LOST, SEARCHING, TRACKING, NavFrame
from geonav.nav.navigator import Navigator
from geonav.nav.navigator_config import NavigatorConfig, StartPose
from geonav.records import CameraFrame
from geonav.refmap.store import ReferenceMap
from replay.flight.reader import Flight
from replay.live.mavlink_in import MavlinkSource
from replay.live.messages import LiveState, json_record
from replay.live.outputs import Health, JsonUdpSink, MavlinkSink, Sink
from replay.live.playback import Playback
from replay.live.propagate import StatePropagator
from replay.runs.faults import Faults
from replay.runs.nav import frame_warp_for, log_nav_frame, recoveries_json, write_nav_outputs
from replay.runs.nav_fixes import fuse_config_for
from replay.runs.nav_metrics import nav_run_metrics

logger = logging.getLogger(__name__)

HEARTBEAT_S = 1.0
"""Sensor seconds between heartbeats."""


def nav_live(
    map_dir: Path | str,
    flight_dir: Path | str,
    out_dir: Path | str,
    rate: float = 1.0,
    frame_delay_ms: float = 0.0,
    mavlink_in: str | None = None,
    frames: str | None = None,
    altitude_offset_m: float = 0.0,
    end_after_silence_s: float | None = None,
    mavlink_out: str | None = None,
    mavlink_message: str = "gps_input",
    json_out: str | None = None,
    out_rate_hz: float = 10.0,
    rrd: Path | str | None = None,
    config: NavigatorConfig | None = None,
    start: StartPose | None = None,
    threads: int = 2,
    max_frames: int | None = None,
    max_behind: int = 2,
    overwrite: bool = False,
) -> Path:
    """Navigate a flight played as live streams; send the state at `out_rate_hz`.

    Args:
        map_dir: Reference map with codes.
        flight_dir: The flight to play (EuRoC layout, IMU and camera).
        out_dir: Run folder to write (atomically, at the end).
        rate: Sensor seconds per wall second.
        frame_delay_ms: Camera frames arrive this long after their exposure [ms].
        mavlink_in: Instead of playing the flight: IMU and barometer from this pymavlink
            connection string (`replay.live.mavlink_in`); the flight then gives only the
            sensors' calibration.
        frames: With `mavlink_in`: the camera frames' folder, video or stream.
        altitude_offset_m: With `mavlink_in`: the barometer's altitude of world z = 0 [m].
        end_after_silence_s: With `mavlink_in`: end the run after the link has been
            silent this long; None: wait (the run ends on Ctrl-C or SIGTERM).
        mavlink_out: A pymavlink connection string to send to; None: none.
        mavlink_message: ``gps_input`` or ``odometry``.
        json_out: HOST:PORT for JSON Lines over UDP; None: none.
        out_rate_hz: Output messages per second of sensor time.
        rrd: A Rerun recording: a file (written at the end, like any nav run's), or a
            viewer's URL (``rerun+http://HOST:9876/proxy``) to watch the run live.
        config: Navigator settings.
        start: A start position to search around; None searches the whole map.
        threads: onnxruntime threads.
        max_frames: Stop after this many camera frames.
        max_behind: Camera frames that may wait before the oldest is dropped.
        overwrite: Replace an existing run folder.

    Raises:
        InputError: A bad map, flight, connection or option (one line).
        GeonavError: The graph could not be solved.
    """
    if not (math.isfinite(out_rate_hz) and 0.0 < out_rate_hz <= 1000.0):
        raise InputError(f"--out-rate: expected 0 to 1000 Hz, got {out_rate_hz}")
    if max_behind < 0:
        raise InputError(f"max_behind must be >= 0, got {max_behind}")
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise InputError(f"{out}: exists (use --overwrite to replace it)")
    flight = Flight.open(flight_dir)
    if not flight.has_camera:
        raise InputError(f"{flight_dir}: the flight has no camera stream (mav0/cam0)")
    source: Playback | MavlinkSource
    body_T_imu = flight.imu_info.body_T_imu
    if mavlink_in is not None:
        if frames is None:
            raise InputError("--mavlink-in needs --frames")
        source = MavlinkSource(mavlink_in, frames, altitude_offset_m,
                               idle_end_s=end_after_silence_s)  # fmt: skip
        body_T_imu = np.eye(4)  # its samples arrive in the body frame
    else:
        source = Playback(flight, rate, frame_delay_ms * 1e-3, max_frames)
    refmap = ReferenceMap.open(map_dir)
    sinks: list[Sink] = []
    rrd_part: Path | None = None
    try:
        if not refmap.has_codes:
            raise InputError(f"{map_dir}: has no codes yet (run geonav map train)")
        warp = frame_warp_for(flight, flight_dir, refmap, map_dir)
        world = refmap.ortho.world
        if mavlink_out is not None:
            sinks.append(MavlinkSink(mavlink_out, mavlink_message, world))
        if json_out is not None:
            sinks.append(JsonUdpSink(json_out, world))
        cfg = config or NavigatorConfig()
        cfg = replace(cfg, fuse=fuse_config_for(cfg.fuse, flight))
        logged = flight.read_altitude() if mavlink_in is None else None
        altitude = mavlink_in is not None or (logged is not None and len(logged.t_ns) > 0)
        nav = Navigator(
            refmap, flight.imu_noise(), cfg, body_T_imu, altitude=altitude, start=start,
            keep_graph=False, localizer=Localizer(refmap, config=cfg.localizer, threads=threads),
            frame_warp=warp,
        )  # fmt: skip
        recorder, rrd_part = _recorder(rrd, out, refmap, flight)
        live = _Live(nav, source, sinks, out_rate_hz, max_behind, world, recorder)
        try:
            done = live.run()
        finally:
            if recorder is not None:
                recorder.close()
        if not done:
            health = getattr(source, "health", {})
            raise InputError(
                f"{frames or flight_dir}: no camera frame arrived on the IMU's clock"
                + "".join(f", {n} {k.replace('_', ' ')}" for k, n in health.items() if n)
            )
        info = {
            "kind": "nav",
            "source": "map",
            "mode": "online",
            "live": True,
            "map": str(Path(map_dir).resolve()),
            "flight": str(Path(flight_dir).resolve()),
            "frames_total": len(done),
            "fix_cov_scale": nav.cov_scale,
            "start": None if start is None else asdict(start),
            "config": asdict(cfg),
            "recoveries": recoveries_json(nav.recoveries, done),
            "live_settings": {
                "rate": rate,
                "frame_delay_ms": frame_delay_ms,
                "out_rate_hz": out_rate_hz,
                "mavlink_in": mavlink_in,
                "frames": frames,
                "altitude_offset_m": altitude_offset_m,
                "mavlink_out": mavlink_out,
                "mavlink_message": mavlink_message,
                "json_out": json_out,
                "max_behind": max_behind,
            },
            "live_stats": live.stats(),
        }
        with atomic_dir(out, overwrite=overwrite) as tmp:
            write_nav_outputs(tmp, done, refmap, "online", str(flight_dir))
            with (tmp / "outputs.jsonl").open("w") as fh:
                for rec in live.sent:
                    fh.write(json.dumps(json_safe(rec), separators=(",", ":")) + "\n")
            (tmp / "run.json").write_text(json.dumps(json_safe(info), indent=2) + "\n")
            gt = flight.read_ground_truth() if flight.has_ground_truth else None
            if gt is not None and len(gt):
                metrics = nav_run_metrics(done, gt, nav.cov_scale, Faults(), "online")
                metrics["recoveries"] = info["recoveries"]
                metrics["live"] = info["live_stats"]
                (tmp / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2) + "\n")
        if rrd_part is not None:
            Path(str(rrd)).parent.mkdir(parents=True, exist_ok=True)
            rrd_part.replace(Path(str(rrd)))
    except FactorsError as exc:
        raise GeonavError(str(exc)) from None
    finally:
        for s in sinks:
            s.close()
        if isinstance(source, MavlinkSource):
            source.close()
        if rrd_part is not None:
            rrd_part.unlink(missing_ok=True)  # a run that failed leaves no recording
        refmap.close()
    logger.info("%s: %d frames, %d with a pose, %d states sent", out, len(done),
                sum(f.has_pose for f in done), len(live.sent))  # fmt: skip
    return out


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


VIEWER_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
"""An `rrd` that starts with one of these is a viewer's address, not a file."""


def _recorder(
    rrd: Path | str | None, out: Path, refmap: ReferenceMap, flight: Flight
) -> tuple[Any, Path | None]:
    """The Rerun recorder of a live run and the part file it writes (None: none)."""
    if rrd is None:
        return None, None
    from replay.viz.rerun_log import RerunRecorder

    url = str(rrd) if str(rrd).startswith(VIEWER_SCHEMES) else None
    if url is not None:
        where = urllib.parse.urlsplit(url)
        try:
            socket.create_connection(
                (where.hostname or "127.0.0.1", where.port or 9876), 2.0
            ).close()
        except OSError as e:
            raise InputError(f"--rrd {url}: no Rerun viewer listens there ({e})") from None
    part = None if url else out.parent / f".{out.name}.{Path(rrd).name}.part"
    recorder = RerunRecorder(part, recording_name=out.name, viewer_url=url)
    recorder.log_map(refmap)
    gt = flight.read_ground_truth() if flight.has_ground_truth else None
    if gt is not None:
        recorder.log_truth(gt)
    return recorder, part


class _Live:
    """The three threads of one live run (see the module docstring)."""

    def __init__(
        self,
        nav: Navigator,
        playback: Playback | MavlinkSource,
        sinks: list[Sink],
        out_rate_hz: float,
        max_behind: int,
        world: Any,
        recorder: Any = None,
    ) -> None:
        self.nav, self.playback, self.sinks = nav, playback, sinks
        self.recorder = recorder
        self._images: dict[int, Any] = {}
        self.out_rate_hz, self.max_behind, self.world = out_rate_hz, max_behind, world
        self.propagator = StatePropagator(nav.fuser.params)
        self.events: queue.Queue[Any] = queue.Queue()
        self.texts: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
        self.stop = threading.Event()
        self.sent: list[dict[str, Any]] = []
        self._queued_frames = 0
        self._lock = threading.Lock()
        self.dropped = 0
        self.most_behind = 0
        self.latency_ms: list[float] = []
        """Wall time from each frame's arrival to its solved state [ms]."""
        self.image_to_message_ms: list[float] = []
        """... to the first message sent from that state or a later one [ms]."""
        self._unsent: list[tuple[int, float]] = []  # solved frames no message carries yet
        self._arrived: dict[int, float] = {}
        self.t0 = time.monotonic()
        self.error: BaseException | None = None
        self._status = SEARCHING  # of the newest frame with a pose
        self.last_fix_ns: int | None = None
        """The newest frame whose fix the graph used [ns]."""
        self.interrupted = False
        """The run was stopped by Ctrl-C or SIGTERM (its frames so far are kept)."""

    def _source(self) -> None:
        try:
            for event in self.playback.events(self.stop):
                if isinstance(event, ImuSample):
                    self.propagator.add_imu(event.t_ns, event.gyro_radps, event.accel_mps2)
                elif isinstance(event, CameraFrame):
                    with self._lock:
                        self._queued_frames += 1
                self.events.put((time.monotonic(), event))
        except BaseException as e:  # handed to the navigator's thread
            self.error = e
        finally:
            self.events.put(None)

    def _outputs(self) -> None:
        while not self.playback.started.wait(0.05):
            if self.stop.is_set():
                return
        period = 1.0 / (self.out_rate_hz * self.playback.rate)
        next_wall = time.monotonic()
        last_beat = -math.inf
        status = "searching"
        last_t = -1
        while not self.stop.is_set():
            now_ns = self.playback.sensor_now_ns()
            state = self.propagator.state_at(now_ns)
            if state is not None and state.status != status:
                status = state.status
                self.texts.put((status, f"geonav: {status}"))
            while not self.texts.empty():
                event, text = self.texts.get()
                for s in self.sinks:
                    s.text(event, text)
            if now_ns * 1e-9 - last_beat >= HEARTBEAT_S:
                last_beat = now_ns * 1e-9
                with self._lock:
                    behind = self._queued_frames
                last_fix = self.last_fix_ns
                no_fix = math.nan if last_fix is None else max(0.0, (now_ns - last_fix) * 1e-9)
                for s in self.sinks:
                    s.heartbeat(status, Health(now_ns, behind, no_fix))
            if state is not None and state.t_ns > last_t:  # nothing new: the IMU stopped
                last_t = state.t_ns
                self._send(state, now_ns)
            next_wall += period
            self.stop.wait(max(0.0, next_wall - time.monotonic()))

    def _send(self, state: LiveState, now_ns: int) -> None:
        for s in self.sinks:
            s.state(state, now_ns)
        wall = time.monotonic()
        self.sent.append({**json_record(state, self.world, now_ns), "sent_wall_s": wall - self.t0})
        solved_ns = state.t_ns - round(state.propagated_s * 1e9)  # the frame it came from
        with self._lock:
            while self._unsent and self._unsent[0][0] <= solved_ns:
                self.image_to_message_ms.append(1e3 * (wall - self._unsent.pop(0)[1]))

    def _take(self, done: list[NavFrame]) -> list[NavFrame]:
        now = time.monotonic()
        started = self.propagator.has_state  # the start-up's frames waited for it
        for nf in done:
            if nf.fix_used:
                self.last_fix_ns = max(self.last_fix_ns or nf.t_ns, nf.t_ns)
            # a solver restart, or tracking again after being lost: the estimate jumped
            reset = bool(nf.recovery) or (nf.status == TRACKING and self._status == LOST)
            if nf.has_pose and nf.status != SEARCHING:
                self._status = nf.status
            self.propagator.update(nf, reset=reset)
            if reset:
                self.texts.put(("recovered", f"geonav: solver {nf.recovery}"))
            image = self._images.pop(nf.t_ns, None)
            if self.recorder is not None:
                newest = image if nf.t_ns == self.nav.last_frame_ns else None
                log_nav_frame(self.recorder, self.nav, nf, newest, True, lambda _t: None)
            arrived = self._arrived.pop(nf.t_ns, None)
            if arrived is not None and nf.has_pose and started:
                self.latency_ms.append(1e3 * (now - arrived))
                with self._lock:
                    self._unsent.append((nf.t_ns, arrived))
        return done

    def run(self) -> list[NavFrame]:
        """Play, navigate and send until the stream ends or the run is stopped.

        Ctrl-C or SIGTERM stops it; the frames so far are returned, in time order.
        """
        frames: list[NavFrame] = []
        restore = None
        if threading.current_thread() is threading.main_thread():
            restore = signal.signal(signal.SIGTERM, _interrupt)
        source = threading.Thread(target=self._source, name="geonav-source", daemon=True)
        outputs = threading.Thread(target=self._outputs, name="geonav-outputs", daemon=True)
        source.start()
        outputs.start()
        try:
            self._navigate(frames)
        except KeyboardInterrupt:  # the operator ends a live run: keep what it has
            logger.warning("stopped: ending the run with the frames so far")
            self.interrupted = True
        finally:
            self.stop.set()
            if restore is not None:
                signal.signal(signal.SIGTERM, restore)
            source.join(timeout=5.0)
            outputs.join(timeout=5.0)
        if self.error is not None:
            raise self.error
        frames.extend(self._take(self.nav.finish()))
        frames.sort(key=lambda f: f.t_ns)
        return frames

    def _navigate(self, frames: list[NavFrame]) -> None:
        while (item := self.events.get()) is not None:
            if self.error is not None:
                return
            arrived, event = item
            if isinstance(event, CameraFrame):
                with self._lock:
                    self._queued_frames -= 1
                    behind = self._queued_frames
                self.most_behind = max(self.most_behind, behind)
                if behind > self.max_behind and event.ok:
                    event = replace(event, image_gray_u8=None, bad_reason="dropped")
                    self.dropped += 1
                self._arrived[event.t_ns] = arrived
                if self.recorder is not None:
                    self._images[event.t_ns] = event.image_gray_u8
            frames.extend(self._take(self.nav.feed(event)))

    def stats(self) -> dict[str, Any]:
        """The ``live`` section of run.json and metrics.json."""
        t = np.array([r["t_ns"] for r in self.sent if r.get("has_pose")], dtype=np.int64)
        dt = np.diff(t) * 1e-9 if len(t) > 1 else np.zeros(0)
        lat = np.array(self.latency_ms)
        to_msg = np.array(self.image_to_message_ms)
        wall = np.array([r["sent_wall_s"] for r in self.sent])
        gaps = np.diff(wall) if len(wall) > 1 else np.zeros(0)
        span = (t[-1] - t[0]) * 1e-9 if len(t) > 1 else 0.0
        return {
            "states_sent": len(self.sent),
            "stopped": self.interrupted,
            "messages_sent": {type(s).__name__: s.sent for s in self.sinks},
            "send_errors": sum(s.errors for s in self.sinks),
            "out_rate_measured_hz": (len(t) - 1) / span if span > 0 else None,
            "out_interval_median_s": float(np.median(dt)) if len(dt) else None,
            "out_interval_max_s": float(np.max(dt)) if len(dt) else None,
            "first_state_t_ns": int(t[0]) if len(t) else None,
            "frames_dropped": self.dropped,
            "frames_behind_max": self.most_behind,
            "frame_to_state_ms_median": float(np.median(lat)) if len(lat) else None,
            "frame_to_state_ms_p95": float(np.percentile(lat, 95)) if len(lat) else None,
            "image_to_message_ms_median": float(np.median(to_msg)) if len(to_msg) else None,
            "image_to_message_ms_p95": float(np.percentile(to_msg, 95)) if len(to_msg) else None,
            "send_gap_wall_s_max": float(np.max(gaps)) if len(gaps) else None,
            **getattr(self.playback, "health", {}),
        }
