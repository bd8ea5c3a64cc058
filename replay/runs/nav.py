"""`geonav nav --map`: navigate a flight with the localizer in the loop, online or offline.

`nav_flight` drives a `geonav.nav.navigator.Navigator` over the flight's camera frames (the
whole IMU and altitude streams are given to it up front; the frames are read one at a
time). Online, every frame's pose is what the fixed-lag smoother knew at that frame's
time; offline, the same pass is smoothed by batch Levenberg-Marquardt at the end. The run
folder gets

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
    chi2_band_95,
    effective_sample_size,
    error_metrics,
    json_safe,
    nees_values,
    timing_metrics,
    truth_at,
    wrap,
)
from geonav.files import atomic_dir
from geonav.localize.fixes import FixStatus
from geonav.nav.fuser import MODES
from geonav.nav.navigator import Faults, NavFrame, Navigator, NavigatorConfig, StartPose
from geonav.records import GroundTruth, quat_wxyz_from_rotation
from geonav.refmap.store import ReferenceMap
from replay.flight.reader import Flight
from replay.flight.tum import write_tum
from replay.runs.nav_fixes import fuse_config_for

logger = logging.getLogger(__name__)

RECOVERED_M = 1.0
"""A fault is recovered from when the fused horizontal error is back below this [m]..."""
RECOVERED_FRAMES = 10
"""... for this many frames in a row."""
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
        faults: Faults to inject (blackout, wrong fixes).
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
        cam = flight.camera_info
        if cam is not None and (cam.width_px, cam.height_px) != (
            refmap.camera.width_px,
            refmap.camera.height_px,
        ):
            raise InputError(
                f"{flight_dir}: camera images are {cam.width_px}x{cam.height_px} px, the map "
                f"{map_dir} expects {refmap.camera.width_px}x{refmap.camera.height_px}"
            )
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
            None if offline_out is None else Path(offline_out),
        )  # fmt: skip
    except FactorsError as exc:  # the graph could not be solved, even after recovery
        raise GeonavError(str(exc)) from None
    finally:
        refmap.close()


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
) -> Path:
    cfg = config or NavigatorConfig()
    cfg = replace(cfg, fuse=fuse_config_for(cfg.fuse, flight))
    imu = flight.read_imu()
    gt = flight.read_ground_truth() if flight.has_ground_truth else None
    nav = Navigator(
        refmap,
        imu,
        flight.imu_noise(),
        flight.read_altitude(),
        cfg,
        flight.imu_info.body_T_imu,
        start=start,
        faults=faults,
        keep_graph=mode == "offline" or offline_out is not None,
        threads=threads,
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
    frames: list[NavFrame] = []
    try:
        for i in tqdm(range(n_frames), desc=f"nav ({mode})", unit="frame", disable=not progress):
            fr = flight.frame(i)
            done = nav.step(fr.t_ns, fr.image_gray_u8, i, why=fr.bad_reason)
            for nf in done:
                if recorder is not None:
                    _log(recorder, nav, nf, fr.image_gray_u8 if nf.t_ns == fr.t_ns else None,
                         mode == "online", truth_fn)  # fmt: skip
            frames += done
        rest = nav.finish()
        frames += rest
        if recorder is not None:
            for nf in rest:
                _log(recorder, nav, nf, None, mode == "online", truth_fn)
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
        "faults": asdict(nav.faults),
        "config": asdict(cfg),
        "alignment": None
        if nav.fuser.alignment is None
        else {
            "method": nav.fuser.alignment.method,
            "t_ns": nav.fuser.alignment.t_ns,
            "aligned_t_ns": nav.fuser.alignment.aligned_t_ns,
        },
        "recoveries": nav.recoveries,
        "smoothing_s": smoothing_s,
        "flight_report": str(flight.report) if flight.report.total_bad else "",
    }
    with atomic_dir(out, overwrite=overwrite) as tmp:
        write_nav_outputs(tmp, frames, refmap, mode, str(flight_dir))
        (tmp / "run.json").write_text(json.dumps(json_safe(run_info), indent=2) + "\n")
        if gt is not None and len(gt):
            metrics = nav_run_metrics(frames, gt, nav.cov_scale, nav.faults, mode)
            metrics["smoothing_s"] = smoothing_s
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
                metrics = nav_run_metrics(frames, gt, nav.cov_scale, nav.faults, "offline")
                metrics["smoothing_s"] = seconds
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
            nf.set_state(kf)
    return time.perf_counter() - t0


def _condition(flight: Flight) -> str:
    from replay.runs.report import condition_of

    return condition_of(flight)


def _write_metrics(folder: Path, name: str, metrics: dict[str, Any]) -> None:
    from replay.runs.report import nav_report_markdown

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


def _log(
    recorder: Any,
    nav: Navigator,
    nf: NavFrame,
    image: npt.NDArray[np.uint8] | None,
    with_pose: bool,
    truth_fn: Any,
) -> None:
    fix = nf.fix
    weights = None
    if fix is not None:
        if image is not None and len(nav.localizer.last_weights) == fix.window[1] - fix.window[0]:
            weights = nav.localizer.last_weights
        if fix.accepted and not nf.fix_used and not nf.fix_at_rest:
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


def _without_count(metrics: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if k != prefix + "count"}


def _recovery_frames(err_m: npt.NDArray[np.float64], start: int) -> int | None:
    """Frames from `start` until the error is below RECOVERED_M for RECOVERED_FRAMES in a row."""
    run = 0
    for j in range(start, len(err_m)):
        run = run + 1 if err_m[j] < RECOVERED_M else 0
        if run >= RECOVERED_FRAMES:
            return j - RECOVERED_FRAMES + 1 - start
    return None


def nav_run_metrics(
    frames: list[NavFrame], gt: GroundTruth, cov_scale: float, faults: Faults, mode: str
) -> dict[str, Any]:
    """metrics.json of a ``nav --map`` run.

    The DESIGN keys over the frames with a pose (fused) and over the used fixes
    (``localizer_*``, with the covariance the graph used: the paper's times the map's
    calibrated scale). ``localizer_success_rate`` is the fraction of frames with an
    image whose fix was used (status OK and through the gate) or left out at rest
    (``fixes_at_rest``, `NavigatorConfig.fix_rest_distance_m`). Also: NEES band
    (for independent frames, and for the NEES series' effective sample size), yaw and z
    NEES (one degree of freedom each), the fault-recovery counts (frames until the fused
    error is back under 1 m for 10 frames in a row, and until the first used fix), wrong
    fixes injected / used.
    """
    n = len(frames)
    have = [f for f in frames if f.world_T_body is not None and f.cov_enu_m2 is not None]
    out: dict[str, Any] = {"mode": mode, "frames": n, "frames_with_pose": len(have)}
    with_image = [f for f in frames if f.image == "ok"]
    used = [f for f in frames if f.fix_used and f.fix is not None]
    out["frames_without_image"] = sum(f.image not in ("ok", "blackout") for f in frames)
    out["frames_blackout"] = sum(f.image == "blackout" for f in frames)
    out["localizer_ok"] = sum(f.fix is not None and f.fix.accepted for f in frames)
    out["fixes_used"] = len(used)
    out["fixes_gated_out"] = sum(
        f.fix is not None and f.fix.accepted and not f.fix_used and not f.fix_at_rest
        for f in frames
    )
    at_rest = sum(f.fix_at_rest for f in frames)
    out["fixes_at_rest"] = at_rest
    out["localizer_success_rate"] = (len(used) + at_rest) / max(1, len(with_image))
    err = np.full(n, np.nan)
    if have:
        t = np.array([f.t_ns for f in have], dtype=np.int64)
        truth = truth_at(gt, t)
        T = np.array([f.world_T_body for f in have])
        yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
        cov = np.array([f.cov_enu_m2[:2, :2] for f in have])  # type: ignore[index]
        out.update(_without_count(error_metrics(truth, T[:, :2, 3], yaw, cov)))
        lo, hi = chi2_band_95(2, len(have))
        out["nees_band_95"] = [lo, hi]
        out["nees_in_band"] = bool(lo <= out["nees_mean"] <= hi)
        z = nees_values(T[:, :2, 3] - truth.world_xy, cov)
        n_eff = effective_sample_size(z[truth.valid])
        lo, hi = chi2_band_95(2, n_eff)
        out["nees_n_effective"] = n_eff
        out["nees_band_95_effective"] = [lo, hi]
        out["nees_in_band_effective"] = bool(lo <= out["nees_mean"] <= hi)
        sig = np.array([f.yaw_sigma_rad for f in have], dtype=np.float64)
        dyaw = wrap(yaw - truth.yaw)
        ok = truth.valid & np.isfinite(sig) & (sig > 0)
        out["nees_yaw_mean"] = float(np.mean((dyaw[ok] / sig[ok]) ** 2)) if ok.any() else math.nan
        z_true = np.interp(t.astype(np.float64), gt.t_ns.astype(np.float64), gt.world_t_body[:, 2])
        out["rmse_z_m"] = float(np.sqrt(np.mean((T[:, 2, 3] - z_true) ** 2)))
        var_z = np.array([f.cov_enu_m2[2, 2] for f in have])  # type: ignore[index]
        ok = truth.valid & (var_z > 0)
        dz2 = (T[:, 2, 3] - z_true) ** 2
        out["nees_z_mean"] = float(np.mean(dz2[ok] / var_z[ok])) if ok.any() else math.nan
        index = {f.t_ns: k for k, f in enumerate(frames)}
        e = np.hypot(*(T[:, :2, 3] - truth.world_xy).T)
        for f, ek in zip(have, e, strict=True):
            err[index[f.t_ns]] = ek
    out.update(timing_metrics([f.timings_ms.get("total", math.nan) for f in frames]))
    for stage in ("predict", "localize", "vo", "update"):
        ms = np.array([f.timings_ms.get(stage, math.nan) for f in frames], dtype=np.float64)
        ms = ms[np.isfinite(ms)]
        out[f"stage_ms_median_{stage}"] = float(np.median(ms)) if len(ms) else math.nan
    if used:
        t = np.array([f.t_ns for f in used], dtype=np.int64)
        xy = np.array([f.fix.world_xy for f in used])  # type: ignore[union-attr]
        yaw = np.array([f.fix.yaw_rad for f in used])  # type: ignore[union-attr]
        cov = cov_scale * np.array([f.fix.cov_xy_m2 for f in used])  # type: ignore[union-attr]
        fx = error_metrics(
            truth_at(gt, t), xy, yaw if np.isfinite(yaw).any() else None, cov, prefix="localizer_"
        )
        out.update(_without_count(fx, "localizer_"))
    # fault recovery
    used_idx = np.array([k for k, f in enumerate(frames) if f.fix_used], dtype=np.int64)
    faults_out: dict[str, Any] = {}
    black = [k for k, f in enumerate(frames) if f.image == "blackout"]
    if black:
        end = black[-1] + 1
        after = used_idx[used_idx >= end]
        faults_out["blackout"] = {
            "frames": len(black),
            "start_frame": black[0],
            "max_error_m": float(np.nanmax(err[black[0] : end])) if end > black[0] else math.nan,
            "frames_to_first_fix": int(after[0] - end) if len(after) else None,
            "frames_to_recover": _recovery_frames(err, end),
        }
    wrong = [k for k, f in enumerate(frames) if f.fault == "wrong_fix"]
    if wrong:
        wrong_ok = [k for k in wrong if frames[k].fix is not None and frames[k].fix.accepted]  # type: ignore[union-attr]
        wrong_used = [k for k in wrong if frames[k].fix_used]
        faults_out["wrong_fixes"] = {
            "injected": len(wrong),
            "localizer_ok": len(wrong_ok),
            "used": len(wrong_used),
            "rejected_fraction": 1.0 - len(wrong_used) / max(1, len(wrong)),
        }
    first_used = int(used_idx[0]) if len(used_idx) else None
    faults_out["start"] = {
        "frames_to_first_fix": first_used,
        "frames_to_recover": _recovery_frames(err, 0),
        "initial_error_m": float(err[0]) if n and math.isfinite(err[0]) else None,
    }
    out["faults"] = faults_out
    return out
