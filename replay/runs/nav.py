"""`geonav nav --map`: navigate a flight with the localizer in the loop, online or offline.

`nav_flight` feeds a `geonav.nav.navigator.Navigator` the flight's sensor events in time
order (`replay.flight.events.flight_events`: IMU and altitude samples, camera frames read
one at a time), with the faults asked for injected on that stream
(`replay.runs.faults`). Online, every frame's pose is what the fixed-lag smoother knew at
that frame's time; offline, the same pass is smoothed by batch Levenberg-Marquardt at the
end. The run folder gets

- ``trajectory.tum``: the fused pose of every frame that has one (TUM, seconds);
- ``track.geojson``: the same track as a GeoJSON LineString (WGS84 lon/lat when the map
  has a CRS; world metres, with ``properties.frame = "local"``, when it has none), plus
  the used fixes as a MultiPoint;
- ``frames.jsonl``: one `geonav.nav.navigator.NavFrame` per camera frame (pose, covariance,
  biases, the localizer's record, gate verdict, window choice, stage timings);
- ``run.json``: what was run on what, with the resolved configuration;
- ``metrics.json`` when the flight has ground truth (the keys of DESIGN.md, plus fault
  recovery: see `nav_run_metrics`);
- the Rerun recording when asked for (``--rrd FILE``).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from factors.errors import FactorsError
from geonav.errors import GeonavError, InputError
from geonav.evaluate import (
    json_safe,
    truth_at,
)
from geonav.files import atomic_dir
from geonav.imaging.camera import BODY_R_CAM
from geonav.imaging.live_camera import ReferenceWarp
from geonav.localize.fixes import FixStatus
from geonav.localize.localizer import Localizer
from geonav.nav.config import MODES
from geonav.nav.nav_frame import NavFrame
from geonav.nav.navigator import Navigator
from geonav.nav.navigator_config import NavigatorConfig, StartPose
from geonav.records import CameraFrame, GroundTruth, SolverRecovery, quat_wxyz_from_rotation
from geonav.refmap.store import ReferenceMap
from replay.flight.events import flight_events
from replay.flight.format import live_camera
from replay.flight.reader import Flight
from replay.flight.tum import write_tum
from replay.runs.faults import BiasedFixLocalizer, Faults, WrongFixLocalizer, blackout
from replay.runs.nav_fixes import fuse_config_for
from replay.runs.nav_metrics import nav_run_metrics
from replay.runs.report import condition_of, nav_report_markdown

logger = logging.getLogger(__name__)

START_OFFSET_SIGMA_M = 5.0
"""The sigma claimed for an offset start (`nav_flight(start_offset_m=...)`) [m]."""


def nav_flight(
    map_dir: Path | str,
    flight_dir: Path | str,
    out_dir: Path | str,
    mode: str = "online",
    rrd: Path | str | None = None,
    config: NavigatorConfig | None = None,
    start: StartPose | None = None,
    faults: Faults | None = None,
    start_offset_m: float | None = None,
    offline_out: Path | str | None = None,
    threads: int = 2,
    max_frames: int | None = None,
    tolerant: bool = False,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Navigate a flight against a map; write the run folder (and the .rrd).

    Args:
        map_dir: Reference map with codes (`geonav map train`).
        flight_dir: Flight folder (EuRoC layout) with IMU and camera.
        out_dir: Run folder to write (atomically).
        mode: ``online`` (fixed-lag smoother, causal) or ``offline`` (batch smoothing).
        rrd: Write a Rerun recording here (e.g. ``RUN/replay.rrd``); None: none.
        config: Navigator settings (gravity and altitude sigma come from the flight).
        start: A start position to search around; None searches the whole map.
        faults: Faults to inject (blackout, wrong fixes, biased fixes).
        start_offset_m: Fault injection: the start position is the truth at the first frame
            moved this far to the left of the true heading, claimed with sigma 5 m
            (`START_OFFSET_SIGMA_M`); needs ground truth. Overrides `start`.
        offline_out: With ``mode="online"``: also smooth the same pass offline and write that
            run here (one localizer pass for both; the .rrd is the online run's).
        threads: onnxruntime threads.
        max_frames: Stop after this many frames.
        tolerant: Accept a flight with unreadable frames; they fall back to the IMU and are
            counted in metrics.json (``frames_without_image``).
        overwrite: Replace an existing run folder.
        progress: Show a progress bar.

    Returns:
        The run folder.

    Raises:
        InputError: A bad map, flight or option (one line naming the file).
        GeonavError: The graph could not be solved.
    """
    if mode not in MODES:
        raise InputError(f"--mode: expected one of {MODES}, got {mode!r}")
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise InputError(f"{out}: exists (use --overwrite to replace it)")
    flight = Flight.open(flight_dir, tolerant=tolerant)
    if not flight.has_camera:
        raise InputError(f"{flight_dir}: the flight has no camera stream (mav0/cam0)")
    refmap = ReferenceMap.open(map_dir)
    try:
        if not refmap.has_codes:
            raise InputError(f"{map_dir}: has no codes yet (run geonav map train)")
        warp = frame_warp_for(flight, flight_dir, refmap, map_dir)
        if start_offset_m is not None:
            start = _offset_start(flight, flight_dir, start_offset_m)
        if offline_out is not None:
            if mode != "online":
                raise InputError("offline_out needs mode='online'")
            if Path(offline_out).exists() and not overwrite:
                raise InputError(f"{offline_out}: exists (use --overwrite to replace it)")
        return _run(
            refmap, flight, Path(map_dir), Path(flight_dir), out, mode, rrd, config, start,
            faults, threads, max_frames, overwrite, progress,
            None if offline_out is None else Path(offline_out), warp,
        )  # fmt: skip
    except FactorsError as exc:  # the graph could not be solved, even after recovery
        raise GeonavError(str(exc)) from None
    finally:
        refmap.close()


MAX_UNCOVERED = 0.15
"""Share of the map's view a tilted live camera may leave uncovered (filled with the image's
mean) and still be localized; level at the map's altitude it must cover all of it."""


def frame_warp_for(
    flight: Flight, flight_dir: Path | str, refmap: ReferenceMap, map_dir: Path | str
) -> ReferenceWarp | None:
    """The warp of the flight's camera into the map's, or None where they are the same.

    Raises:
        InputError: A mount that cannot be, or a camera that cannot cover the map's view.
    """
    info = flight.camera_info
    if info is None:
        return None
    meta = Path(flight_dir) / "mav0" / "geonav.yaml"
    try:
        live = live_camera(info, flight.meta.camera_mount)
    except ValueError as exc:
        raise InputError(f"{meta}: {exc}") from None
    ref = refmap.camera
    same = (
        live.distortion_model == "none"
        and (live.width_px, live.height_px) == (ref.width_px, ref.height_px)
        and np.allclose(live.K, ref.K, atol=1e-6)
        and np.allclose(live.body_T_cam[:3, :3], BODY_R_CAM, atol=1e-9)
        and live.mount == "gimbal"
    )
    if same:
        return None
    try:
        ReferenceWarp(live, ref).maps(refmap.altitude_m)  # level, at the map's altitude
    except ValueError as exc:
        raise InputError(f"{flight_dir}: {exc} (the map {map_dir})") from None
    warp = ReferenceWarp(live, ref, max_uncovered=MAX_UNCOVERED)
    return warp


def _run(
    refmap: ReferenceMap,
    flight: Flight,
    map_dir: Path,
    flight_dir: Path,
    out: Path,
    mode: str,
    rrd: Path | str | None,
    config: NavigatorConfig | None,
    start: StartPose | None,
    faults: Faults | None,
    threads: int,
    max_frames: int | None,
    overwrite: bool,
    progress: bool,
    offline_out: Path | None = None,
    warp: ReferenceWarp | None = None,
) -> Path:
    cfg = config or NavigatorConfig()
    cfg = replace(cfg, fuse=fuse_config_for(cfg.fuse, flight))
    faults = faults or Faults()
    imu = flight.read_imu()
    altitude = flight.read_altitude()
    gt = flight.read_ground_truth() if flight.has_ground_truth else None
    base = Localizer(refmap, config=cfg.localizer, threads=threads)
    inner: Localizer | WrongFixLocalizer = base
    wrong: set[int] = set()  # times of the faulted frames, filled as the run goes
    biased: set[int] = set()
    if faults.wrong_fix_fraction > 0:
        stations = refmap.grid.station_m
        inner = WrongFixLocalizer(base, faults, (float(stations[0]), float(stations[-1])))
        wrong = inner.wrong_t_ns
    localizer: Localizer | WrongFixLocalizer | BiasedFixLocalizer = inner
    if faults.biased_every_s is not None:
        first_ns = int(flight.camera_t_ns[0]) if len(flight.camera_t_ns) else None
        localizer = BiasedFixLocalizer(inner, faults, first_ns)
        biased = localizer.biased_t_ns
    nav = Navigator(
        refmap,
        flight.imu_noise(),
        cfg,
        flight.imu_info.body_T_imu,
        altitude=altitude is not None and len(altitude.t_ns) > 0,
        start=start,
        keep_graph=mode == "offline" or offline_out is not None,
        localizer=localizer,
        frame_warp=warp,
    )
    recorder = None
    rrd_part: Path | None = None
    if rrd is not None:
        from replay.viz.rerun_log import RerunRecorder

        rrd_part = out.parent / f".{out.name}.{Path(rrd).name}.part"
        recorder = RerunRecorder(rrd_part, recording_name=out.name)
        recorder.log_map(refmap)
        if gt is not None:
            recorder.log_truth(gt)
        recorder.log_imu(imu)
    truth_fn = _truth_fn(gt)
    n_frames = (
        len(flight.camera_t_ns) if max_frames is None else min(max_frames, len(flight.camera_t_ns))
    )
    events = flight_events(flight, imu, altitude, n_frames)
    if faults.blackout_start_s is not None:
        events = blackout(events, faults)
    frames: list[NavFrame] = []
    images: dict[int, npt.NDArray[np.uint8] | None] = {}  # arrived, not returned yet

    def take(done: list[NavFrame]) -> None:
        for nf in done:
            image = images.pop(nf.t_ns, None)
            if nf.t_ns in wrong:
                nf.fault = "wrong_fix"
            elif nf.t_ns in biased:
                nf.fault = "biased_fix"
            if recorder is not None:
                log_nav_frame(recorder, nav, nf, image if nf.t_ns == nav.last_frame_ns else None,
                     mode == "online", truth_fn)  # fmt: skip
        frames.extend(done)

    try:
        bar = tqdm(total=n_frames, desc=f"nav ({mode})", unit="frame", disable=not progress)
        for event in events:
            if isinstance(event, CameraFrame):
                images[event.t_ns] = event.image_gray_u8
                bar.update(1)
            take(nav.feed(event))
        bar.close()
        images.clear()
        take(nav.finish())
        smoothing_s = 0.0
        if mode == "offline":
            smoothing_s = _smooth(nav, frames)
            if recorder is not None:
                for nf in frames:
                    if nf.world_T_body is not None and nf.cov_enu_m2 is not None:
                        recorder.log_fused(nf.frame_index, nf.t_ns, nf.world_T_body,
                                           nf.cov_enu_m2[:2, :2], truth_fn(nf.t_ns))  # fmt: skip
    except BaseException:
        if recorder is not None:
            recorder.close()
        if rrd_part is not None:
            rrd_part.unlink(missing_ok=True)
        raise
    if recorder is not None:
        recorder.close()
    frames.sort(key=lambda f: f.t_ns)
    run_info = {
        "kind": "nav",
        "source": "map",
        "mode": mode,
        "map": str(map_dir.resolve()),
        "flight": str(flight_dir.resolve()),
        "frames_total": n_frames,
        "fix_cov_scale": nav.cov_scale,
        "fix_yaw_var_scale": nav.yaw_var_scale,
        "start": None if start is None else asdict(start),
        "faults": asdict(faults),
        "config": asdict(cfg),
        "alignment": None
        if nav.fuser.alignment is None
        else {
            "method": nav.fuser.alignment.method,
            "t_ns": nav.fuser.alignment.t_ns,
            "aligned_t_ns": nav.fuser.alignment.aligned_t_ns,
            "consistent": nav.fuser.alignment.consistent,
            "tries": nav.fuser.alignment.tries,
        },
        "recoveries": recoveries_json(nav.recoveries, frames),
        "smoothing_s": smoothing_s,
        "flight_report": str(flight.report) if flight.report.total_bad else "",
    }
    with atomic_dir(out, overwrite=overwrite) as tmp:
        write_nav_outputs(tmp, frames, refmap, mode, str(flight_dir))
        (tmp / "run.json").write_text(json.dumps(json_safe(run_info), indent=2) + "\n")
        if gt is not None and len(gt):
            metrics = nav_run_metrics(frames, gt, nav.cov_scale, faults, mode)
            metrics["smoothing_s"] = smoothing_s
            metrics["recoveries"] = run_info["recoveries"]
            metrics["condition"] = _condition(flight)
            _write_metrics(tmp, out.name, metrics)
    if rrd is not None and rrd_part is not None:
        final = Path(rrd)
        final.parent.mkdir(parents=True, exist_ok=True)
        rrd_part.replace(final)
    if offline_out is not None:
        seconds = _smooth(nav, frames)
        info = {**run_info, "mode": "offline", "smoothing_s": seconds, "from_online_pass": True}
        with atomic_dir(offline_out, overwrite=overwrite) as tmp:
            write_nav_outputs(tmp, frames, refmap, "offline", str(flight_dir))
            (tmp / "run.json").write_text(json.dumps(json_safe(info), indent=2) + "\n")
            if gt is not None and len(gt):
                metrics = nav_run_metrics(frames, gt, nav.cov_scale, faults, "offline")
                metrics["smoothing_s"] = seconds
                metrics["recoveries"] = recoveries_json(nav.recoveries, frames)
                metrics["condition"] = _condition(flight)
                _write_metrics(tmp, Path(offline_out).name, metrics)
    used = sum(f.fix_used for f in frames)
    logger.info("%s: %d frames, %d with a pose, %d fixes used (%s)", out, len(frames),
                sum(f.has_pose for f in frames), used, mode)  # fmt: skip
    return out


def _smooth(nav: Navigator, frames: list[NavFrame]) -> float:
    """Offline: replace the frames' states with the batch smoothing's; its wall time [s]."""
    t0 = time.perf_counter()
    smoothed = nav.smooth()
    for nf in frames:
        kf = smoothed.get(nf.t_ns)
        if kf is not None:
            nf.set_state(kf, nav.config.map_bias_sigma_m)
    return time.perf_counter() - t0


def _condition(flight: Flight) -> str:
    return condition_of(flight)


def _write_metrics(folder: Path, name: str, metrics: dict[str, Any]) -> None:
    (folder / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2) + "\n")
    (folder / "report.md").write_text(nav_report_markdown([(name, metrics)]))


def _offset_start(flight: Flight, flight_dir: Path | str, offset_m: float) -> StartPose:
    gt = flight.read_ground_truth() if flight.has_ground_truth else None
    if gt is None or not len(gt) or not len(flight.camera_t_ns):
        raise InputError(f"{flight_dir}: --start-offset needs ground truth and camera frames")
    tr = truth_at(gt, flight.camera_t_ns[:1])
    yaw = float(tr.yaw[0])
    xy = tr.world_xy[0] + offset_m * np.array([-math.sin(yaw), math.cos(yaw)])
    return StartPose((float(xy[0]), float(xy[1])), START_OFFSET_SIGMA_M)


def _truth_fn(gt: GroundTruth | None) -> Any:
    def at(t_ns: int) -> npt.NDArray[np.float64] | None:
        if gt is None or not len(gt):
            return None
        tr = truth_at(gt, np.array([t_ns]))
        return tr.world_xy[0] if tr.valid[0] else None

    return at


def log_nav_frame(
    recorder: Any,
    nav: Navigator,
    nf: NavFrame,
    image: npt.NDArray[np.uint8] | None,
    with_pose: bool,
    truth_fn: Any,
) -> None:
    """Log one frame of a nav run: its pose (when `with_pose`), its fix as the graph used it."""
    fix = nf.fix
    weights = None
    if fix is not None:
        if image is not None and len(nav.localizer.last_weights) == fix.window[1] - fix.window[0]:
            weights = nav.localizer.last_weights
        if fix.accepted and not nf.fix_used:
            fix = replace(fix, status=FixStatus.REJECTED_GATE)
        if np.all(np.isfinite(fix.cov_xy_m2)):  # show the covariance the graph used
            fix = replace(fix, cov_xy_m2=nav.cov_scale * fix.cov_xy_m2)
    pose = nf.world_T_body if with_pose else None
    cov = nf.cov_enu_m2[:2, :2] if (with_pose and nf.cov_enu_m2 is not None) else None
    timings = {k: v for k, v in nf.timings_ms.items() if k != "localize"}
    recorder.log_frame(
        nf.frame_index,
        nf.t_ns,
        pose,
        cov,
        fix,
        {f"nav_{k}": v for k, v in timings.items()},
        live_u8=image,
        window_weights=weights,
        truth_xy=truth_fn(nf.t_ns),
    )


# -- outputs -------------------------------------------------------------------------------


def recoveries_json(recoveries: list[SolverRecovery], frames: list[NavFrame]) -> list[Any]:
    """`recoveries` for run.json and metrics.json, each with its camera frame's index.

    The index is None for an IMU-only keyframe and for the offline smoothing.
    """
    index = {f.t_ns: f.frame_index for f in frames}
    return [{**r.to_json(), "frame": index.get(r.t_ns)} for r in recoveries]


def write_nav_outputs(
    folder: Path, frames: list[NavFrame], refmap: ReferenceMap, mode: str, source: str
) -> None:
    """trajectory.tum, track.geojson and frames.jsonl of a nav run into `folder`."""
    have = [f for f in frames if f.world_T_body is not None]
    T = np.array([f.world_T_body for f in have]).reshape(-1, 4, 4)
    write_tum(
        folder / "trajectory.tum",
        np.array([f.t_ns for f in have], dtype=np.int64),
        T[:, :3, 3],
        quat_wxyz_from_rotation(T[:, :3, :3]),
        comment=f"geonav nav --map ({mode}) of {source}",
    )
    used = np.array([f.fix.world_xy for f in frames if f.fix_used and f.fix is not None])
    (folder / "track.geojson").write_text(
        json.dumps(track_geojson(refmap, T[:, :2, 3], used.reshape(-1, 2), mode)) + "\n"
    )
    with (folder / "frames.jsonl").open("w") as fh:
        for f in frames:
            fh.write(json.dumps(json_safe(f.to_json()), separators=(",", ":")) + "\n")


def track_geojson(
    refmap: ReferenceMap,
    track_xy: npt.NDArray[np.float64],
    fixes_xy: npt.NDArray[np.float64],
    mode: str,
) -> dict[str, Any]:
    """A FeatureCollection: the fused track (LineString) and the used fixes (MultiPoint)."""
    world = refmap.ortho.world
    geodetic = world.is_geodetic

    def coords(xy: npt.NDArray[np.float64]) -> list[list[float]]:
        if not len(xy):
            return []
        if geodetic:
            ll = world.lonlat_from_world(xy)
            return [[round(float(a), 9), round(float(b), 9)] for a, b in ll]
        return [[round(float(a), 4), round(float(b), 4)] for a, b in xy]

    props = {"frame": "wgs84" if geodetic else "local", "mode": mode}
    return {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {**props, "name": "fused track"},
                "geometry": {"type": "LineString", "coordinates": coords(track_xy)},
            },
            {
                "type": "Feature",
                "properties": {**props, "name": "used fixes"},
                "geometry": {"type": "MultiPoint", "coordinates": coords(fixes_xy)},
            },
        ],
    }


# -- metrics -------------------------------------------------------------------------------
