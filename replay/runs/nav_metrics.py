"""The metrics of a ``geonav nav --map`` run: errors, consistency, fault recovery, timings."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.evaluate import (
    chi2_band_95,
    effective_sample_size,
    error_metrics,
    nees_values,
    timing_metrics,
    truth_at,
    wrap,
)
from geonav.nav.nav_frame import SEARCHING, STATUSES, NavFrame
from geonav.records import GroundTruth
from replay.runs.faults import Faults

RECOVERED_M = 1.0
"""A fault is recovered from when the fused horizontal error is back below this [m]..."""
RECOVERED_FRAMES = 10
"""... for this many frames in a row."""
COVERAGE_D2 = 9.0
"""Squared Mahalanobis distance of the 3-sigma ellipse (2-D) [-]."""
COVERAGE_EXPECTED = 1.0 - math.exp(-COVERAGE_D2 / 2.0)
"""Fraction of a consistent estimator's 2-D errors inside the 3-sigma ellipse (0.989)."""
FIX_OUTLIER_D2 = 25.0
"""A used fix is over 5 sigma when its squared Mahalanobis error exceeds this [-]."""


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


def _dark_consistency(nees: npt.NDArray[np.float64]) -> dict[str, float]:
    """NEES mean and 3-sigma coverage of the frames without images (the IMU alone)."""
    z = nees[np.isfinite(nees)]
    if not len(z):
        return {"nees_mean": math.nan, "coverage_3sigma": math.nan}
    return {"nees_mean": float(np.mean(z)), "coverage_3sigma": float(np.mean(z <= COVERAGE_D2))}


def status_metrics(frames: list[NavFrame]) -> dict[str, Any]:
    """``status_frames`` and ``status_time_s`` of frames in time order.

    Each frame's time is the time to the next frame; the last frame's is the median frame
    interval, so the times add up to the flight's frame span (plus one interval). Every
    status of `STATUSES` is a key (zero when none); an unknown status gets a key too.
    ``frames_searching_after_start``: frames searching after the start-up (the first frame
    that is not searching); the start-up's own buffered frames, searching with the pose
    the start-up solved, come before it.
    """
    dt_ns = np.diff(np.array([f.t_ns for f in frames], dtype=np.int64))
    if len(frames):
        last_ns = round(float(np.median(dt_ns.astype(np.float64)))) if len(dt_ns) else 0
        dt_ns = np.append(dt_ns, last_ns)
    names = list(STATUSES) + sorted({f.status for f in frames} - set(STATUSES))
    counts = dict.fromkeys(names, 0)
    times_ns = dict.fromkeys(names, 0)
    for f, d in zip(frames, dt_ns, strict=True):
        counts[f.status] += 1
        times_ns[f.status] += int(d)
    first = next((k for k, f in enumerate(frames) if f.status != SEARCHING), len(frames))
    return {
        "status_frames": counts,
        "status_time_s": {k: v / 1e9 for k, v in times_ns.items()},
        "frames_searching_after_start": sum(f.status == SEARCHING for f in frames[first + 1 :]),
    }


def nav_run_metrics(
    frames: list[NavFrame], gt: GroundTruth, cov_scale: float, faults: Faults, mode: str
) -> dict[str, Any]:
    """metrics.json of a ``nav --map`` run.

    The DESIGN keys over the frames with a pose (fused) and over the used fixes
    (``localizer_*``, with the covariance the graph used: the paper's times the map's
    calibrated scale). ``localizer_success_rate`` is the fraction of frames with an
    image whose fix was used (status OK and through the gate); ``fixes_at_rest`` is 0
    (every fix is used, hovering or not; the key stays for the metrics contract). Also: NEES band
    (for independent frames, and for the NEES series' effective sample size), yaw and z
    NEES (one degree of freedom each), the fault-recovery counts (frames until the fused
    error is back under 1 m for 10 frames in a row, and until the first used fix; a
    blackout's worst error, and the NEES and 3-sigma coverage of its frames), wrong
    and biased fixes injected / used. The navigator's statuses (`status_metrics`);
    ``coverage_3sigma``: the fraction of the frames with a pose (and truth) whose
    horizontal error lies inside the 3-sigma ellipse of their covariance, beside
    ``coverage_3sigma_expected`` (a consistent estimator's, 1 - exp(-4.5));
    ``fixes_used_over_5sigma``: used fixes more than 5 sigma from the truth under the
    covariance the graph used.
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
        f.fix is not None and f.fix.accepted and not f.fix_used for f in frames
    )
    out["fixes_at_rest"] = 0
    out["localizer_success_rate"] = len(used) / max(1, len(with_image))
    out.update(status_metrics(sorted(frames, key=lambda f: f.t_ns)))
    out["coverage_3sigma"] = math.nan
    out["coverage_3sigma_expected"] = COVERAGE_EXPECTED
    out["fixes_used_over_5sigma"] = 0
    biased = [k for k, f in enumerate(frames) if f.fault == "biased_fix"]
    out["biased_fixes_injected"] = len(biased)
    out["biased_fixes_used"] = sum(frames[k].fix_used for k in biased)
    err = np.full(n, np.nan)
    nees = np.full(n, np.nan)  # horizontal, per frame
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
        inside = z[truth.valid & np.isfinite(z)]
        out["coverage_3sigma"] = float(np.mean(inside <= COVERAGE_D2)) if len(inside) else math.nan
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
        for f, ek, zk, ok_k in zip(have, e, z, truth.valid, strict=True):
            err[index[f.t_ns]] = ek
            nees[index[f.t_ns]] = zk if ok_k else np.nan
    out.update(timing_metrics([f.timings_ms.get("total", math.nan) for f in frames]))
    for stage in ("predict", "localize", "vo", "update"):  # "vo": null without visual odometry
        ms = np.array([f.timings_ms.get(stage, math.nan) for f in frames], dtype=np.float64)
        ms = ms[np.isfinite(ms)]
        out[f"stage_ms_median_{stage}"] = float(np.median(ms)) if len(ms) else math.nan
    if used:
        t = np.array([f.t_ns for f in used], dtype=np.int64)
        xy = np.array([f.fix.world_xy for f in used])  # type: ignore[union-attr]
        yaw = np.array([f.fix.yaw_rad for f in used])  # type: ignore[union-attr]
        cov = cov_scale * np.array([f.fix.cov_xy_m2 for f in used])  # type: ignore[union-attr]
        truth = truth_at(gt, t)
        fx = error_metrics(
            truth, xy, yaw if np.isfinite(yaw).any() else None, cov, prefix="localizer_"
        )
        out.update(_without_count(fx, "localizer_"))
        d2 = nees_values(xy - truth.world_xy, cov)
        out["fixes_used_over_5sigma"] = int(np.sum(truth.valid & (d2 > FIX_OUTLIER_D2)))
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
            **_dark_consistency(nees[black]),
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
    if biased:
        b_ok = [k for k in biased if frames[k].fix is not None and frames[k].fix.accepted]  # type: ignore[union-attr]
        faults_out["biased_fixes"] = {
            "injected": len(biased),
            "localizer_ok": len(b_ok),
            "used": out["biased_fixes_used"],
            "max_error_m": float(np.nanmax(err[biased])) if np.isfinite(err[biased]).any()
            else math.nan,
        }  # fmt: skip
    first_used = int(used_idx[0]) if len(used_idx) else None
    faults_out["start"] = {
        "frames_to_first_fix": first_used,
        "frames_to_recover": _recovery_frames(err, 0),
        "initial_error_m": float(err[0]) if n and math.isfinite(err[0]) else None,
    }
    out["faults"] = faults_out
    return out
