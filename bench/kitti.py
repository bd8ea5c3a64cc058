"""Real IMU: GTSAM's KITTI IMU + GPS log, GTSAM's own example beside `geonav.nav.fuser`.

The data ship in the gtsam wheel (``KittiEquivBiasedImu.txt``, 100 Hz, and
``KittiGps_converted.txt``, 1 Hz, local metres; 470 s of driving). Printed as one JSON
object:

1. GTSAM's example (examples/IMUKittiExampleGPS.py), its logic run here without its
   prints: ImuFactor + bias BetweenFactor, iSAM2 (relinearizeSkip 10), a GPS pose prior
   (precision 1/0.07 on position) on every 10th fix as it ships, and on every fix; CHOLESKY
   as it ships and QR. Errors of its causal estimate (each pose right after its update)
   and of its final (smoothed) estimate, against every GPS fix and the unused ones.
2. `geonav.nav.fuser.fuse_fixes` with GPS every 1 s as fixes (sigma sqrt(0.07) m on x, y, z,
   the example's), online (fixed-lag smoother, causal) and offline (batch), and with
   every 10th fix; the heading is found by the fuser itself.
3. GPS withheld for 10 s and 30 s windows (one starting every 60 s): drift at the end of
   each gap, and the consistency of the predicted covariance inside the gaps (mean NEES
   of the 2-D position against the withheld GPS, whose own variance 0.07 m^2 is added,
   with the 95% chi-square band of that mean, and the fraction inside the 3-sigma
   ellipse).

Each of 2 and 3 runs twice: with the metadata's bias sigmas read as a random walk
(``bias_rw_x1``) and 15 times that (``bias_rw_x15``, what the example effectively uses:
replay.flight.kitti.KITTI_BIAS_RW_SCALE).

With `--gps-sigma-stretch A,B,SIGMA` only 3 runs (online, x15), the GPS between A and
B seconds after the second fix given SIGMA m instead of the example's: what the gaps'
consistency would be if the GPS said where it is worse (docs/results.md section 13).

Run: `.venv/bin/python bench/kitti.py` (a few minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from factors.kernel_pose import chi2_quantile
from geonav.nav.fix_stream import fuse_fixes
from replay.flight.kitti import (
    KITTI_BIAS_RW_SCALE,
    KITTI_GPS_SIGMA_M,
    Kitti,
    errors_at_gps,
    kitti_fixes,
    kitti_noise,
    load_kitti,
)


def gtsam_example(
    kitti: Kitti,
    gps_skip: int,
    factorization: str = "CHOLESKY",
    integration_sigma: float | None = None,
) -> dict[str, Any]:
    """GTSAM's IMUKittiExampleGPS.optimize and its errors against GPS.

    As it ships, but for `factorization` and `integration_sigma` (None: the metadata's, 0).
    Errors are of the causal estimate (each pose right after its own update, what the
    example prints as it runs) and of the final iSAM2 estimate (smoothed).
    """
    cal = kitti.metadata
    gravity = 9.8
    params = gtsam.PreintegrationParams.MakeSharedU(gravity)
    params.setAccelerometerCovariance(np.eye(3) * cal["AccelerometerSigma"] ** 2)
    i_sigma = cal["IntegrationSigma"] if integration_sigma is None else integration_sigma
    params.setIntegrationCovariance(np.eye(3) * i_sigma**2)
    params.setGyroscopeCovariance(np.eye(3) * cal["GyroscopeSigma"] ** 2)
    params.setOmegaCoriolis(np.zeros(3))
    noise_gps = gtsam.noiseModel.Diagonal.Precisions(np.asarray([0, 0, 0] + [1.0 / 0.07] * 3))
    sigma_init_x = gtsam.noiseModel.Diagonal.Precisions(np.asarray([0, 0, 0, 1, 1, 1]))
    sigma_init_v = gtsam.noiseModel.Diagonal.Sigmas(np.ones(3) * 1000.0)
    sigma_init_b = gtsam.noiseModel.Diagonal.Sigmas(np.asarray([0.1] * 3 + [5.00e-05] * 3))
    gps_t, gps = kitti.gps_t_s, kitti.gps_xyz
    imu_t, imu_dt = kitti.imu_t_s_raw, kitti.imu_dt_s_raw
    acc, gyr = kitti.imu_accel_raw, kitti.imu_gyro_raw
    first = 1
    pose = gtsam.Pose3(gtsam.Rot3(), gps[first])
    vel = np.zeros(3)
    bias = gtsam.imuBias.ConstantBias()
    p = gtsam.ISAM2Params()
    p.setFactorization(factorization)
    p.relinearizeSkip = 10
    isam = gtsam.ISAM2(p)
    factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    j, count = 0, 0
    update_s: list[float] = []
    causal: dict[int, np.ndarray] = {}
    config = {"gps_every_s": gps_skip, "factorization": factorization, "integration_sigma": i_sigma}
    t_start = time.perf_counter()
    for i in range(first, len(gps)):
        if i == first:
            values.insert(X(i), pose)
            values.insert(V(i), vel)
            values.insert(B(i), bias)
            factors.addPriorPose3(X(i), pose, sigma_init_x)
            factors.addPriorVector(V(i), vel, sigma_init_v)
            factors.addPriorConstantBias(B(i), bias, sigma_init_b)
            continue
        t_prev, t = gps_t[i - 1], gps_t[i]
        pim = gtsam.PreintegratedImuMeasurements(params, bias)
        while j < len(imu_t) and imu_t[j] <= t:
            if imu_t[j] >= t_prev:
                pim.integrateMeasurement(acc[j], gyr[j], imu_dt[j])
                count += 1
            j += 1
        factors.push_back(gtsam.ImuFactor(X(i - 1), V(i - 1), X(i), V(i), B(i - 1), pim))
        sigma_b = gtsam.noiseModel.Diagonal.Sigmas(
            np.asarray(
                [math.sqrt(count) * cal["AccelerometerBiasSigma"]] * 3
                + [math.sqrt(count) * cal["GyroscopeBiasSigma"]] * 3
            )
        )
        factors.push_back(
            gtsam.BetweenFactorConstantBias(B(i - 1), B(i), gtsam.imuBias.ConstantBias(), sigma_b)
        )
        gps_pose = gtsam.Pose3(pose.rotation(), gps[i])
        if i % gps_skip == 0:
            factors.addPriorPose3(X(i), gps_pose, noise_gps)
            values.insert(X(i), gps_pose)
        else:
            values.insert(X(i), pose)
        values.insert(V(i), vel)
        values.insert(B(i), bias)
        if i > first + 2 * gps_skip:
            t0 = time.perf_counter()
            try:
                isam.update(factors, values)
                update_s.append(time.perf_counter() - t0)
                factors.resize(0)
                values.clear()
                result = isam.calculateEstimate()
            except RuntimeError as exc:
                return {**config, "error": " ".join(str(exc).split()[:14]), "failed_at_gps": i}
            pose = result.atPose3(X(i))
            causal[i] = pose.translation()
            vel = result.atVector(V(i))
            bias = result.atConstantBias(B(i))
    wall = time.perf_counter() - t_start
    try:
        result = isam.calculateEstimate()
    except RuntimeError as exc:
        return {**config, "error": " ".join(str(exc).split()[:14]), "failed_at": "the end"}
    idx = np.arange(first, len(gps))
    est = np.array([result.atPose3(X(i)).translation() for i in idx])
    err = np.linalg.norm(est[:, :2] - gps[idx, :2], axis=1)
    used = idx % gps_skip == 0
    ci = np.array(sorted(causal))
    cerr = np.linalg.norm(np.array([causal[i][:2] for i in ci]) - gps[ci, :2], axis=1)
    cused = ci % gps_skip == 0
    return {
        **config,
        "fixes_used": int(used.sum()),
        "causal_rmse_horizontal_vs_all_gps_m": _rms(cerr),
        "causal_rmse_horizontal_vs_unused_gps_m": _rms(cerr[~cused]) if (~cused).any() else None,
        "smoothed_rmse_horizontal_vs_all_gps_m": _rms(err),
        "smoothed_rmse_horizontal_vs_unused_gps_m": _rms(err[~used]) if (~used).any() else None,
        "smoothed_max_horizontal_error_m": float(err.max()),
        "update_ms_median": 1e3 * float(np.median(update_s)),
        "wall_s": round(wall, 2),
    }


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def ours(
    kitti: Kitti,
    mode: str,
    bias_rw_scale: float,
    every: int = 1,
    gaps: list[tuple[float, float]] | None = None,
    std_m: float | np.ndarray = KITTI_GPS_SIGMA_M,
) -> Any:
    fixes, held = kitti_fixes(kitti, every=every, gaps=gaps or [], std_m=std_m)
    noise = kitti_noise(kitti, bias_rw_scale)
    t0 = time.perf_counter()
    res = fuse_fixes(kitti.imu, fixes, None, noise, mode=mode, config=kitti.config)
    wall = time.perf_counter() - t0
    return res, held, wall


def summary(kitti: Kitti, res: Any, wall: float, held: np.ndarray) -> dict[str, Any]:
    e = errors_at_gps(kitti, res)
    horiz = np.hypot(e["err"][:, 0], e["err"][:, 1])
    unused = held[e["gps_index"]]
    return {
        "keyframes": len(res),
        "heading_init": res.alignment.method,
        "heading_init_after_s": round((res.alignment.aligned_t_ns - res.alignment.t_ns) * 1e-9, 2),
        "rmse_horizontal_vs_all_gps_m": _rms(horiz),
        "rmse_horizontal_vs_unused_gps_m": _rms(horiz[unused]) if unused.any() else None,
        "max_horizontal_error_m": float(horiz.max()),
        "fixes_rejected_by_gate": int(np.sum((res.fix_index >= 0) & ~res.fix_accepted)),
        "per_frame_ms_median": float(np.nanmedian(res.step_ms)),
        "per_frame_ms_p95": float(np.nanpercentile(res.step_ms, 95)),
        "wall_s": round(wall, 2),
        "recoveries": list(res.recoveries),
    }


def gap_report(kitti: Kitti, res: Any, gaps: list[tuple[float, float]]) -> dict[str, Any]:
    e = errors_at_gps(kitti, res)
    t = e["t_s"]
    per_gap = []
    d2_all: list[float] = []
    for a, b in gaps:
        inside = (t > a) & (t < b)
        if not inside.any():
            continue
        err, cov = e["err"][inside], e["cov"][inside] + np.eye(2) * KITTI_GPS_SIGMA_M**2
        d2 = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)
        d2_all += d2.tolist()
        last = np.flatnonzero(inside)[-1]
        per_gap.append(
            {
                "start_s": a,
                "end_s": b,
                "drift_at_end_m": float(np.hypot(*e["err"][last])),
                "predicted_sigma_at_end_m": float(math.sqrt(np.trace(e["cov"][last]))),
                "nees_mean": float(d2.mean()),
                "inside_3sigma_fraction": float(np.mean(d2 <= chi2_quantile(0.9973, 2))),
            }
        )
    n = len(d2_all)
    band = (chi2_quantile(0.025, 2 * n) / n, chi2_quantile(0.975, 2 * n) / n)
    nees = float(np.mean(d2_all))
    return {
        "gaps": per_gap,
        "nees_mean_all_gaps": nees,
        "nees_95_band": [band[0], band[1]],
        "nees_inside_band": bool(band[0] <= nees <= band[1]),
        "inside_3sigma_fraction_all_gaps": float(
            np.mean(np.array(d2_all) <= chi2_quantile(0.9973, 2))
        ),
        "drift_at_end_median_m": float(np.median([g["drift_at_end_m"] for g in per_gap])),
        "drift_at_end_max_m": float(np.max([g["drift_at_end_m"] for g in per_gap])),
    }


def withheld(kitti: Kitti, length: float, t_end: float) -> list[tuple[float, float]]:
    """Gaps of `length` s, one starting every 60 s from 60 s on [s, abs]."""
    starts = np.arange(60.0, t_end - length - 5.0, 60.0)
    return [(kitti.gps_t_s[1] + a, kitti.gps_t_s[1] + a + length) for a in starts]


def stretch_sigma(kitti: Kitti, spec: str) -> np.ndarray:
    """Per-GPS-row sigma: SIGMA between A and B s after the second fix, else the example's."""
    a, b, sigma = (float(v) for v in spec.split(","))
    t = kitti.gps_t_s - kitti.gps_t_s[1]
    return np.where((t > a) & (t < b), sigma, KITTI_GPS_SIGMA_M)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--gps-sigma-stretch", metavar="A,B,SIGMA", help="GPS sigma SIGMA m from A to B s"
    )
    args = parser.parse_args()
    if args.gps_sigma_stretch is not None:
        try:
            a, b, sigma = (float(v) for v in args.gps_sigma_stretch.split(","))
        except ValueError:
            parser.error(f"--gps-sigma-stretch wants A,B,SIGMA, got {args.gps_sigma_stretch!r}")
        if not (a < b and sigma > 0):
            parser.error("--gps-sigma-stretch wants A < B and SIGMA > 0")
    logging.basicConfig(level=logging.ERROR)
    kitti = load_kitti()
    t_end = float(kitti.gps_t_s[-1] - kitti.gps_t_s[1])
    out: dict[str, Any] = {
        "bench": "kitti",
        "gps_fixes": len(kitti.gps_t_s),
        "duration_s": round(t_end, 1),
        "gps_sigma_m": KITTI_GPS_SIGMA_M,
    }
    if args.gps_sigma_stretch:
        std = stretch_sigma(kitti, args.gps_sigma_stretch)
        out["gps_sigma_stretch"] = args.gps_sigma_stretch
        res, held, wall = ours(kitti, "online", KITTI_BIAS_RW_SCALE, std_m=std)
        out["online_gps_every_1s"] = summary(kitti, res, wall, held)
        for length in (10.0, 30.0):
            gaps = withheld(kitti, length, t_end)
            res, held, wall = ours(kitti, "online", KITTI_BIAS_RW_SCALE, gaps=gaps, std_m=std)
            out[f"withheld_{int(length)}s_online"] = gap_report(kitti, res, gaps)
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    out["gtsam_example"] = {
        f"gps_every_{skip}s_{fact.lower()}": gtsam_example(kitti, skip, fact)
        for skip in (10, 1)
        for fact in ("CHOLESKY", "QR")
    }
    for scale in (1.0, KITTI_BIAS_RW_SCALE):
        name = f"bias_rw_x{scale:g}"
        ours_out: dict[str, Any] = {}
        for mode in ("online", "offline"):
            res, held, wall = ours(kitti, mode, scale)
            ours_out[f"{mode}_gps_every_1s"] = summary(kitti, res, wall, held)
        res, held, wall = ours(kitti, "online", scale, every=10)
        ours_out["online_gps_every_10s"] = summary(kitti, res, wall, held)
        for length in (10.0, 30.0):
            gaps = withheld(kitti, length, t_end)
            for mode in ("online", "offline"):
                res, held, wall = ours(kitti, mode, scale, gaps=gaps)
                report = gap_report(kitti, res, gaps)
                for g in report["gaps"]:
                    g["start_s"] = round(g["start_s"] - kitti.gps_t_s[1], 1)
                    g["end_s"] = round(g["end_s"] - kitti.gps_t_s[1], 1)
                ours_out[f"withheld_{int(length)}s_{mode}"] = report
        out[f"geonav_fuse_{name}"] = ours_out
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
