"""Start-up on logs as they come: a hand-held start, an x-up IMU, large turn-on biases.

The case of issue "Real IMUs": per seed, a simulated flight (`replay.sim`) along an L
path of 330 m, cruising at the trajectory's default speed, behind `--hand-held` seconds
of the vehicle carried and shaken by hand (`replay.sim.handheld.HandHeldStart`:
accelerations of about 3 m/s^2 RMS, rotations up to 1 rad/s), its ADIS16448-grade IMU
mounted x-up (T_BS) with turn-on biases of `--gyro-bias` rad/s and `--accel-bias`
m/s^2 sigma per axis, and position fixes at 1 Hz with sigma 0.1 m (from the truth, plus
noise) withheld for three 10 s gaps. Each seed is fused by `geonav.nav.fix_stream
.fuse_fixes` online and offline with no heading given. Printed as one JSON object: per
run whether it started (or how it failed), the time from the log's start to the
start-up solution, online and offline RMSE of the horizontal position after it, the
worst error at a gap's end, the mean NEES of the 2-D position with the 95% band of that
mean (for independent keyframes, and for the effective number of independent ones that
the NEES series' autocorrelation gives, `geonav.evaluate.effective_sample_size`) pooled
over the seeds, and the solver recoveries.

With `--causal-limit` each gap's end is also solved in batch on the log cut there (every
measurement up to that time, none after): the floor of any causal estimate's error at
that time, printed beside the online one.

A fusion that runs past `--limit-s` counts as not started ("TimeLimit"). Run:
`.venv/bin/python bench/startup.py [--seeds 20] [--hand-held 20] [--modes online]`.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np

from geonav.evaluate import chi2_band_95, effective_sample_size
from geonav.geo.path import PathPolyline
from geonav.nav.config import ONLINE_BACKENDS, FuseConfig
from geonav.nav.fix_stream import fuse_fixes
from geonav.records import AltitudeBlock, FixTable, ImuBlock
from replay.sim.fix_flight import FixFlight, fix_flight
from replay.sim.handheld import HandHeldStart, imu_rotation
from replay.sim.imu import IMU_PRESETS
from replay.sim.trajectory import Trajectory, TrajectoryConfig

CORNERS_XY = [[0.0, 0.0], [200.0, 0.0], [200.0, 130.0]]
FIX_SIGMA_M = 0.1
GAP_S = 10.0


def flight(seed: int, args: argparse.Namespace) -> tuple[FixFlight, list[float]]:
    """One seed's simulated flight (the motion, the sensor streams) and its gaps' starts."""
    traj = Trajectory.along(
        PathPolyline.from_world_xy(CORNERS_XY), TrajectoryConfig(seed=seed, altitude_m=40.0)
    )
    motion = HandHeldStart(traj, args.hand_held, seed=seed + 100)
    spec = replace(
        IMU_PRESETS["adis16448"],
        gyro_bias_init_radps=args.gyro_bias,
        accel_bias_init_mps2=args.accel_bias,
    )
    t_fix_s = np.arange(1.0, motion.t1_s, 1.0)
    # three 10 s gaps, spread over the flight after the hand-held start
    flight_s = motion.t1_s - args.hand_held
    gap_starts = [args.hand_held + flight_s * f for f in (0.25, 0.5, 0.75)]
    held = np.zeros(len(t_fix_s), bool)
    for a in gap_starts:
        held |= (t_fix_s > a) & (t_fix_s < a + GAP_S)
    f = fix_flight(motion, spec, t_fix_s[~held], FIX_SIGMA_M, seed, seed + 200,
                   body_R_imu=imu_rotation(args.imu_mount))  # fmt: skip
    return f, gap_starts


def one_seed(seed: int, args: argparse.Namespace) -> dict[str, Any]:
    """One flight, fused online and offline."""
    f, gap_starts = flight(seed, args)
    motion = f.motion
    out: dict[str, Any] = {
        "seed": seed,
        "true_gyro_bias_radps": float(np.linalg.norm(f.bias_gyro_radps[0])),
        "true_accel_bias_mps2": float(np.linalg.norm(f.bias_accel_mps2[0])),
    }
    config = FuseConfig(online_backend=args.backend, startup_hold_s=args.startup_hold_s)
    for mode in args.modes.split(","):
        t0 = time.perf_counter()
        signal.alarm(args.limit_s)
        try:
            res = fuse_fixes(
                f.imu,
                f.fixes,
                f.altitude,
                f.noise,
                mode=mode,
                config=config,
                body_T_imu=f.body_T_imu,
            )
        except Exception as exc:  # a figure: how it fails
            out[mode] = {"started": False, "error": f"{type(exc).__name__}: {exc}"[:300]}
            continue
        finally:
            signal.alarm(0)
            print(f"seed {seed} {mode}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        t_s = res.t_ns * 1e-9
        err = res.world_T_body[:, :2, 3] - motion.world_t_body(t_s)[:, :2]
        cov = res.cov_enu_m2[:, :2, :2]
        regular = np.isfinite(cov).all(axis=(1, 2)) & (np.linalg.det(np.nan_to_num(cov)) > 0)
        nees = np.full(len(err), np.nan)  # singular: none
        inv = np.linalg.inv(cov[regular])
        nees[regular] = np.einsum("ni,nij,nj->n", err[regular], inv, err[regular])
        after_gap = [int(np.searchsorted(t_s, a + GAP_S)) for a in gap_starts]
        gap_end = [float(np.hypot(*err[i])) for i in after_gap if i < len(err)]
        if mode == "online" and args.causal_limit:
            out["gap_end_error_causal_batch_m"] = [
                causal_batch_error(f, t_s[i], config) for i in after_gap if i < len(err)
            ]
        out[mode] = {
            "started": True,
            "startup_s": float(res.alignment.aligned_t_ns * 1e-9),
            "heading_method": res.alignment.method,
            "startup_consistent": res.alignment.consistent,
            "startup_tries": res.alignment.tries,
            "rmse_horizontal_m": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))),
            "max_horizontal_m": float(np.hypot(*err.T).max()),
            "gap_end_error_m": gap_end,
            "nees_mean": float(np.nanmean(nees)),
            "nees_sum": float(np.nansum(nees)),
            "keyframes": int(np.isfinite(nees).sum()),
            "nees_n_effective": effective_sample_size(nees),
            "singular_covariances": int((~regular).sum()),
            "recoveries": [r.action for r in res.recoveries],
            "wall_s": time.perf_counter() - t0,
        }
    return out


def causal_batch_error(f: FixFlight, t_end_s: float, config: FuseConfig) -> float:
    """Horizontal error at `t_end_s` of the batch solution of the log cut there.

    Every measurement up to that time, none after: the best a causal estimator can do
    under the same models, the floor of an online estimate's error at that time.
    """
    t_end_ns = round(t_end_s * 1e9) + 1
    imu, fixes, alt = f.imu, f.fixes, f.altitude
    keep, keep_fix, keep_alt = imu.t_ns <= t_end_ns, fixes.t_ns <= t_end_ns, alt.t_ns <= t_end_ns
    res = fuse_fixes(
        ImuBlock(imu.t_ns[keep], imu.gyro_radps[keep], imu.accel_mps2[keep]),
        FixTable.from_xy(
            fixes.t_ns[keep_fix],
            np.column_stack([fixes.x_m[keep_fix], fixes.y_m[keep_fix]]),
            FIX_SIGMA_M,
        ),
        AltitudeBlock(alt.t_ns[keep_alt], alt.altitude_m[keep_alt]),
        f.noise,
        mode="offline",
        config=config,
        body_T_imu=f.body_T_imu,
    )
    k = int(np.argmin(np.abs(res.t_ns * 1e-9 - t_end_s)))
    truth = f.motion.world_t_body(np.array([res.t_ns[k] * 1e-9]))[0, :2]
    return float(np.hypot(*(res.world_T_body[k, :2, 3] - truth)))


class TimeLimit(Exception):
    """A fusion ran past `--limit-s`."""


def _alarm(signum: int, frame: Any) -> None:
    raise TimeLimit("ran past the time limit")


def causal_summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The causal batch's gap-end errors over the seeds, beside the online ones."""
    pairs = [
        (o, c)
        for r in runs
        if r["online"]["started"]
        for o, c in zip(
            r["online"]["gap_end_error_m"], r["gap_end_error_causal_batch_m"], strict=True
        )
    ]
    if not pairs:
        return {}
    online, causal = np.array(pairs).T
    return {
        "median_gap_end_causal_batch_m": float(np.median(causal)),
        "worst_gap_end_causal_batch_m": float(causal.max()),
        "median_gap_end_online_over_causal_batch": float(np.median(online / causal)),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=20, help="flights (default: 20)")
    parser.add_argument("--first-seed", type=int, default=0, help="(default: 0)")
    parser.add_argument("--hand-held", type=float, default=20.0, help="seconds (default: 20)")
    parser.add_argument("--imu-mount", default="x-up", help="(default: x-up)")
    parser.add_argument("--gyro-bias", type=float, default=0.05, help="sigma, rad/s (0.05)")
    parser.add_argument("--accel-bias", type=float, default=0.25, help="sigma, m/s^2 (0.25)")
    parser.add_argument(
        "--modes", default="online,offline", help="fusion modes (default: online,offline)"
    )
    parser.add_argument(
        "--limit-s", type=int, default=300, help="time limit of one fusion, s (default: 300)"
    )
    parser.add_argument(
        "--backend", default="fixed_lag", choices=ONLINE_BACKENDS, help="online back end"
    )
    parser.add_argument(
        "--startup-hold-s",
        type=float,
        default=FuseConfig().startup_hold_s,
        help=f"FuseConfig.startup_hold_s (default: {FuseConfig().startup_hold_s:g})",
    )
    parser.add_argument(
        "--causal-limit",
        action="store_true",
        help="also solve, for every gap, the log cut at its end in batch: the error floor",
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    signal.signal(signal.SIGALRM, _alarm)
    runs = [one_seed(s, args) for s in range(args.first_seed, args.first_seed + args.seeds)]
    summary: dict[str, Any] = {"args": vars(args), "runs": runs}
    for mode in args.modes.split(","):
        ok = [r[mode] for r in runs if r[mode]["started"]]
        n = sum(r["keyframes"] for r in ok)
        n_eff = sum(r["nees_n_effective"] for r in ok)
        summary[mode] = {
            "started": f"{len(ok)} of {len(runs)}",
            "median_startup_s": float(np.median([r["startup_s"] for r in ok])) if ok else None,
            "median_rmse_m": float(np.median([r["rmse_horizontal_m"] for r in ok])) if ok else None,
            "worst_gap_end_m": max(
                (max(r["gap_end_error_m"], default=0.0) for r in ok), default=None
            ),
            "median_gap_end_m": (
                float(np.median([g for r in ok for g in r["gap_end_error_m"]])) if ok else None
            ),
            "consistent_startups": sum(1 for r in ok if r["startup_consistent"]),
            **(causal_summary(runs) if mode == "online" and args.causal_limit else {}),
            "nees_mean_pooled": sum(r["nees_sum"] for r in ok) / n if n else None,
            "nees_band_95": chi2_band_95(2, n) if n else None,
            "nees_band_95_effective": chi2_band_95(2, n_eff) if n else None,
        }
    json.dump(summary, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
