"""`geonav nav --fixes`: navigate a flight from its IMU and a table of fixes from any source.

The flight's IMU (with the noise model and extrinsic of its ``imu0/sensor.yaml``), its
altitude stream if it has one, and FIXES.csv (the kernel localizer's ``fixes.csv``, GNSS,
anything in the flight's world frame) go through `geonav.nav.fuser.fuse_fixes`, online
(fixed-lag smoother, causal) or offline (batch smoothing). The run folder gets

- ``trajectory.tum``: the fused pose at every keyframe (TUM, what evo reads);
- ``frames.jsonl``: one JSON object per keyframe (pose, velocity, biases, ENU position
  covariance, yaw sigma, the fix it used and the gate's verdict, the step's time);
- ``config.json``: what was run on what, with the resolved configuration;
- ``metrics.json`` when the flight has ground truth: the keys of DESIGN.md (errors of the
  fused keyframes; ``localizer_*`` for the fixes the gate accepted, against the same truth).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from geonav.errors import InputError
from geonav.evaluate import error_metrics, json_safe, timing_metrics, truth_at
from geonav.files import atomic_dir
from geonav.nav.config import MODES, FuseConfig
from geonav.nav.fix_stream import fuse_fixes
from geonav.records import FixTable, FusionResult, GroundTruth, read_fixes_csv
from replay.flight.reader import Flight
from replay.flight.tum import write_tum

logger = logging.getLogger(__name__)

FRAME_RECORD_VERSION = 1
"""Version of the objects in a nav run's frames.jsonl."""


def fuse_config_for(cfg: FuseConfig, flight: Flight) -> FuseConfig:
    """`cfg` with the flight's gravity and what its altitude source declares.

    Its white noise floors `FuseConfig.altitude_sigma_m` and is `altitude_noise_m`; a
    declared drift (``altitude_random_walk``) turns on the offline smoother's offset state
    (`FuseConfig.altitude_drift_m_per_sqrt_s`), with the declared initial offset sigma
    (``altitude_offset_sigma``) when there is one.
    """
    info = flight.altitude_info
    cfg = replace(cfg, gravity_mps2=flight.meta.gravity_mps2)
    if info is None:
        return cfg
    cfg = replace(cfg, altitude_sigma_m=max(cfg.altitude_sigma_m, info.noise_m))
    if info.noise_m > 0:
        cfg = replace(cfg, altitude_noise_m=info.noise_m)
    if info.random_walk_m_per_sqrt_s > 0:
        cfg = replace(cfg, altitude_drift_m_per_sqrt_s=info.random_walk_m_per_sqrt_s)
    if info.offset_sigma_m > 0:
        cfg = replace(cfg, altitude_offset_sigma_m=info.offset_sigma_m)
    return cfg


def nav_fixes(
    flight_dir: Path | str,
    fixes_csv: Path | str,
    out_dir: Path | str,
    mode: str = "online",
    keyframe_dt_s: float | None = None,
    config: FuseConfig | None = None,
    overwrite: bool = False,
    tolerant: bool = False,
    progress: bool = False,
) -> Path:
    """Fuse a flight's IMU (and altitude) with fixes; write the run folder.

    Args:
        flight_dir: Flight folder (EuRoC layout).
        fixes_csv: FIXES.csv: t_ns,x_m,y_m,std_x_m,std_y_m [,yaw_rad,std_yaw_rad,z_m,std_z_m,
            cov_xy_m2], in the flight's world frame (ENU metres) and clock.
        out_dir: Run folder to write (atomically).
        mode: "online" or "offline".
        keyframe_dt_s: Longest time between keyframes [s] (default: FuseConfig's, 0.2).
        config: Fusion settings (gravity and altitude sigma come from the flight).
        overwrite: Replace an existing run folder.
        tolerant: Accept a flight with bad rows (they are skipped).
        progress: Show a progress bar.

    Returns:
        The run folder.

    Raises:
        InputError: A bad flight, fixes file or mode (one line naming the file).
    """
    if mode not in MODES:
        raise InputError(f"--mode: expected one of {MODES}, got {mode!r}")
    flight = Flight.open(flight_dir, tolerant=tolerant)
    fixes = read_fixes_csv(fixes_csv)
    imu = flight.read_imu()
    altitude = flight.read_altitude()
    info = flight.imu_info
    noise = flight.imu_noise()
    cfg = fuse_config_for(config or FuseConfig(), flight)
    if keyframe_dt_s is not None:
        cfg = replace(cfg, keyframe_dt_s=keyframe_dt_s)
    in_span = (fixes.t_ns >= imu.t_ns[0]) & (fixes.t_ns <= imu.t_ns[-1])
    if not in_span.any():
        raise InputError(
            f"{fixes_csv}: no fix lies within the flight's IMU time span "
            f"[{imu.t_ns[0]}, {imu.t_ns[-1]}] ns (expected t_ns on the flight's clock)"
        )
    res = fuse_fixes(
        imu,
        fixes,
        altitude,
        noise,
        mode=mode,
        config=cfg,
        body_T_imu=info.body_T_imu,
        progress=progress,
    )
    run_info = {
        "kind": "nav",
        "source": "fixes",
        "mode": mode,
        "flight": str(Path(flight_dir).resolve()),
        "fixes": str(Path(fixes_csv).resolve()),
        "imu_noise": asdict(noise),
        "config": asdict(cfg),
        "heading_init": {
            "method": res.alignment.method,
            "static": res.alignment.static,
            "aligned_t_ns": res.alignment.aligned_t_ns,
            "consistent": res.alignment.consistent,
            "tries": res.alignment.tries,
        },
        "recoveries": [r.to_json() for r in res.recoveries],
        "fixes_total": len(fixes),
        "fixes_outside_imu": res.dropped_fixes,
        "smoothing_s": res.smoothing_s,
    }
    out = Path(out_dir)
    gt = flight.read_ground_truth() if flight.has_ground_truth else None
    with atomic_dir(out, overwrite=overwrite) as tmp:
        write_tum(
            tmp / "trajectory.tum",
            res.t_ns,
            res.world_t_body,
            res.world_quat_wxyz_body,
            comment=f"geonav nav --fixes ({mode}) of {flight_dir} with {fixes_csv}",
        )
        _write_frames(tmp / "frames.jsonl", res)
        (tmp / "config.json").write_text(json.dumps(json_safe(run_info), indent=2) + "\n")
        if gt is not None and len(gt):
            metrics = nav_metrics(res, fixes, gt)
            metrics["recoveries"] = run_info["recoveries"]
            (tmp / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2) + "\n")
    logger.info(
        "%s: %d keyframes, %d of %d fixes accepted (%s)",
        out,
        len(res),
        int(res.fix_accepted.sum()),
        len(fixes),
        mode,
    )
    return out


def _write_frames(path: Path, res: FusionResult) -> None:
    quat = res.world_quat_wxyz_body
    yaw = res.yaw
    recovery: dict[int, str] = {}
    for r in res.recoveries:
        recovery[r.t_ns] = "; ".join(filter(None, [recovery.get(r.t_ns, ""), r.action]))
    with path.open("w") as f:
        for k in range(len(res)):
            fix = int(res.fix_index[k])
            record: dict[str, Any] = {
                "record_version": FRAME_RECORD_VERSION,
                "t_ns": int(res.t_ns[k]),
                "world_t_body": res.world_t_body[k].tolist(),
                "world_quat_wxyz_body": quat[k].tolist(),
                "yaw_rad": float(yaw[k]),
                "velocity_world_mps": res.velocity_world_mps[k].tolist(),
                "bias_accel_mps2": res.bias_accel_mps2[k].tolist(),
                "bias_gyro_radps": res.bias_gyro_radps[k].tolist(),
                "cov_enu_m2": res.cov_enu_m2[k].tolist(),
                "yaw_sigma_rad": float(res.yaw_sigma_rad[k]),
                "fix_row": fix if fix >= 0 else None,
                "fix_accepted": bool(res.fix_accepted[k]),
                "gate_d2": float(res.gate_d2[k]),
                "step_ms": float(res.step_ms[k]),
                "recovery": recovery.get(int(res.t_ns[k]), ""),
            }
            f.write(json.dumps(json_safe(record)) + "\n")


def nav_metrics(res: FusionResult, fixes: FixTable, gt: GroundTruth) -> dict[str, Any]:
    """metrics.json of a nav run: fused keyframes and accepted fixes against ground truth.

    Along and cross track follow the ground-truth velocity (the true yaw when hovering),
    NEES is of the horizontal position (2 dof), per-frame times are the online steps.
    """
    truth = truth_at(gt, res.t_ns)
    out: dict[str, Any] = {
        "frames": len(res) + res.dropped_fixes,
        "frames_with_pose": len(res),
        **_without_count(
            error_metrics(truth, res.world_t_body[:, :2], res.yaw, res.cov_enu_m2[:, :2, :2])
        ),
        **timing_metrics(res.step_ms),
        "mode": res.mode,
        "fixes": len(fixes),
        "fixes_accepted": int(res.fix_accepted.sum()),
        "localizer_success_rate": float(res.fix_accepted.sum()) / max(1, len(fixes)),
    }
    z_true = np.interp(
        res.t_ns.astype(np.float64), gt.t_ns.astype(np.float64), gt.world_t_body[:, 2]
    )
    out["rmse_z_m"] = float(np.sqrt(np.mean((res.world_t_body[:, 2] - z_true) ** 2)))
    rows = res.fix_index[res.fix_accepted]
    if len(rows):
        fx_truth = truth_at(gt, fixes.t_ns[rows])
        fx_yaw = fixes.yaw_rad[rows]
        cov = np.stack([fixes.cov_xy(int(i)) for i in rows])
        fx = error_metrics(
            fx_truth,
            np.column_stack([fixes.x_m[rows], fixes.y_m[rows]]),
            fx_yaw if np.isfinite(fx_yaw).any() else None,
            cov,
            prefix="localizer_",
        )
        out.update(_without_count(fx, "localizer_"))
    gap = _longest_gap_s(res)
    out["longest_gap_without_fix_s"] = gap
    return out


def _without_count(metrics: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if k != prefix + "count"}


def _longest_gap_s(res: FusionResult) -> float:
    t = res.t_ns[res.fix_accepted]
    if len(t) < 2:
        return math.nan
    return float(np.diff(t).max() * 1e-9)
