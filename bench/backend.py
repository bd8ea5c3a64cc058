"""Back-end costs: update time over a long flight, batch smoothing, factor linearization.

A 10 Hz keyframe chain along a gentle constant-twist turn (5 m/s, GTSAM's
ConstantTwistScenario): a CombinedImuFactor between keyframes, a kernel fix on x, y and
yaw (`KernelPoseFactor.built_in`, noisy: 1 m, 2 deg) and an altitude factor at each.
Printed as one JSON object:

- update time (the back end's update plus the newest pose's marginal, what
  `geonav.nav.fuser` does per keyframe), median and p95 over the 500 keyframes ending at
  keyframe 1,000 and at 10,000, in CPU and wall time, for full-history iSAM2 and for the
  fixed-lag smoother (10 s lag, the online default), and their 10,000 / 1,000 ratios;
  also the fixed-lag smoother marginalizing at every update, with GTSAM's relinearization
  threshold (0.1), with CHOLESKY and with one threshold for rotations too (0.5 rad);
- batch Levenberg-Marquardt over 2,000 keyframes, and the marginals of all its poses,
  damped per variable (the default) and uniformly;
- linearization cost of the kernel factor (the built-in pair, each of its two factors) and
  of the exact CustomFactor, against a bare PoseTranslationPrior3D; and iSAM2 over 2,000
  keyframes with the CustomFactor instead of the built-in pair.

Run: `.venv/bin/python bench/backend.py [--quick]` (a few minutes on 2 cores; --quick
stops at 2,000 keyframes).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from factors.altitude import altitude_factor
from factors.backend import BatchBackend, FixedLagBackend, Isam2Backend
from factors.backend_config import BatchConfig, FixedLagConfig, IsamConfig
from factors.imu import ImuNoise, bias_prior_factor, preintegration_params
from factors.kernel_pose import KernelPoseFactor

DT = 0.1
RATE = 200.0
FIX_COV = np.diag([1.0, 1.0, np.radians(2.0) ** 2])


def chain(n: int, exact: bool = False, seed: int = 0) -> Iterator[tuple[Any, Any, Any]]:
    """(factors, values, timestamps) per keyframe; values are the noisy truth."""
    rng = np.random.default_rng(seed)
    scenario = gtsam.ConstantTwistScenario(np.array([0, 0, 0.02]), np.array([5.0, 0, 0]))
    noise = ImuNoise()
    params = preintegration_params(noise)
    runner = gtsam.ScenarioRunner(scenario, params, 1 / RATE, gtsam.imuBias.ConstantBias())
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    for j in range(round(DT * RATE)):  # a constant twist: the same every interval
        t = j / RATE
        pim.integrateMeasurement(runner.actualSpecificForce(t), scenario.omega_b(t), 1 / RATE)
    for k in range(n):
        nav = scenario.navState(k * DT)
        pose = nav.pose()
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            g.add(
                gtsam.PriorFactorPose3(
                    X(0), pose, gtsam.noiseModel.Diagonal.Sigmas(np.r_[[0.05] * 3, [1.0] * 3])
                )
            )
            g.add(
                gtsam.PriorFactorVector(
                    V(0), nav.velocity(), gtsam.noiseModel.Isotropic.Sigma(3, 0.5)
                )
            )
            g.add(bias_prior_factor(B(0), noise))
        else:
            g.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        meas = rng.multivariate_normal(np.zeros(3), FIX_COV)
        t = pose.translation()
        fix = KernelPoseFactor(
            t[0] + meas[0], t[1] + meas[1], pose.rotation().yaw() + meas[2], FIX_COV, "huber"
        )
        if exact:
            g.add(fix.exact(X(k)))
        else:
            for f in fix.built_in(X(k), pose.rotation()):
                g.add(f)
        g.add(altitude_factor(X(k), t[2] + rng.normal(0, 0.3), 0.3))
        v.insert(X(k), pose)
        v.insert(V(k), nav.velocity())
        v.insert(B(k), gtsam.imuBias.ConstantBias())
        tk = k * DT
        yield g, v, {X(k): tk, V(k): tk, B(k): tk}


WINDOW = 500
"""Keyframes per timing window, ending at each mark."""


def timed_run(backend: Any, n: int, marks: tuple[int, ...], exact: bool = False) -> dict[str, Any]:
    """Per keyframe: add + update + the newest pose's marginal, in CPU and wall time [ms].

    CPU time (time.process_time; GTSAM runs single-threaded here, so it equals wall time
    on an idle machine) is what the flatness ratio uses: the machine is shared.
    """
    cpu, wall, marg = np.zeros(n), np.zeros(n), np.zeros(n)
    for k, (g, v, stamps) in enumerate(chain(n, exact)):
        c0, t0 = time.process_time(), time.perf_counter()
        backend.add(g, v, stamps)
        backend.update()
        t1 = time.perf_counter()
        backend.marginal_covariance(X(k))
        cpu[k], wall[k] = time.process_time() - c0, time.perf_counter() - t0
        marg[k] = time.perf_counter() - t1
    out: dict[str, Any] = {}
    for m in marks:
        w = slice(max(1, m - WINDOW), m)
        out[f"at_{m}"] = {
            "cpu_median_ms": round(1e3 * float(np.median(cpu[w])), 3),
            "cpu_p95_ms": round(1e3 * float(np.percentile(cpu[w], 95)), 3),
            "wall_median_ms": round(1e3 * float(np.median(wall[w])), 3),
            "wall_p95_ms": round(1e3 * float(np.percentile(wall[w], 95)), 3),
            "marginal_wall_median_ms": round(1e3 * float(np.median(marg[w])), 3),
        }
    if len(marks) >= 2:
        first, last = out[f"at_{marks[0]}"], out[f"at_{marks[-1]}"]
        out["ratio_cpu_median"] = round(last["cpu_median_ms"] / first["cpu_median_ms"], 2)
        out["ratio_cpu_p95"] = round(last["cpu_p95_ms"] / first["cpu_p95_ms"], 2)
    out["recoveries"] = list(backend.recoveries)
    return out


def linearize_us(factor: Any, values: gtsam.Values, reps: int = 20000) -> float:
    factor.linearize(values)
    t0 = time.perf_counter()
    for _ in range(reps):
        factor.linearize(values)
    return (time.perf_counter() - t0) / reps * 1e6


def factor_costs() -> dict[str, float]:
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(2.0, 0.1, -0.2), np.array([10.0, 20.0, 40.0]))
    v = gtsam.Values()
    v.insert(X(0), pose)
    fix = KernelPoseFactor(10.5, 19.0, 2.05, FIX_COV, "huber")
    xy, yaw = fix.built_in(X(0), pose.rotation())
    bare = gtsam.PoseTranslationPrior3D(X(0), pose, gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    out = {
        "pose_translation_prior_3d_us": linearize_us(bare, v),
        "kernel_built_in_xy_us": linearize_us(xy, v),
        "kernel_built_in_yaw_us": linearize_us(yaw, v),
        "kernel_exact_custom_factor_us": linearize_us(fix.exact(X(0)), v, 5000),
    }
    out["kernel_built_in_pair_us"] = out["kernel_built_in_xy_us"] + out["kernel_built_in_yaw_us"]
    return {k: round(val, 2) for k, val in out.items()}


def main() -> int:
    quick = "--quick" in sys.argv
    n_long = 2000 if quick else 10000
    marks = (1000, n_long)
    out: dict[str, Any] = {"bench": "backend", "keyframe_dt_s": DT, "keyframes": n_long}
    out["factor_linearize"] = factor_costs()
    t0 = time.perf_counter()
    out["fixed_lag_default"] = timed_run(FixedLagBackend(), n_long, marks)
    out["fixed_lag_default"]["wall_s"] = round(time.perf_counter() - t0, 1)
    no_batching = FixedLagBackend(FixedLagConfig(marginalize_every_s=0.0))
    out["fixed_lag_marginalize_every_update"] = timed_run(no_batching, 3000, (1000, 3000))
    relin = FixedLagBackend(FixedLagConfig(isam=IsamConfig(relinearize_threshold=0.1)))
    out["fixed_lag_relinearize_0.1_gtsam_default"] = timed_run(relin, 2000, (1000, 2000))
    chol = FixedLagBackend(FixedLagConfig(isam=IsamConfig(factorization="CHOLESKY")))
    out["fixed_lag_cholesky"] = timed_run(chol, 2000, (1000, 2000))
    one = FixedLagBackend(FixedLagConfig(isam=IsamConfig(rotation_relinearize_threshold=None)))
    out["fixed_lag_one_threshold_for_rotations_too"] = timed_run(one, 2000, (1000, 2000))
    t0 = time.perf_counter()
    out["isam2_full_history"] = timed_run(Isam2Backend(), n_long, marks)
    out["isam2_full_history"]["wall_s"] = round(time.perf_counter() - t0, 1)
    out["isam2_full_history_2000"] = timed_run(Isam2Backend(), 2000, (1000, 2000))
    out["isam2_full_history_exact_custom_factor"] = timed_run(
        Isam2Backend(), 2000, (1000, 2000), exact=True
    )
    out["batch_2000_keyframes"] = batch_run(BatchConfig())
    out["batch_2000_keyframes_uniform_damping"] = batch_run(BatchConfig(diagonal_damping=False))
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


def batch_run(config: BatchConfig) -> dict[str, Any]:
    """Batch LM over 2,000 keyframes from the noisy per-keyframe values, and the marginals."""
    batch = BatchBackend(config)
    rng = np.random.default_rng(1)
    for g, v, s in chain(2000):
        noisy = gtsam.Values()
        for key in v.keys():
            if gtsam.Symbol(key).chr() == ord("x"):
                noisy.insert(key, v.atPose3(key).retract(rng.normal(0, [0.01] * 3 + [0.5] * 3)))
            elif gtsam.Symbol(key).chr() == ord("v"):
                noisy.insert(key, v.atVector(key) + rng.normal(0, 0.2, 3))
            else:
                noisy.insert(key, v.atConstantBias(key))
        batch.add(g, noisy, s)
    t0 = time.perf_counter()
    batch.update()
    lm_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(2000):
        batch.marginal_covariance(X(k))
    return {
        "lm_s": round(lm_s, 2),
        "lm_iterations": batch.iterations,
        "marginals_all_poses_s": round(time.perf_counter() - t0, 2),
    }


if __name__ == "__main__":
    raise SystemExit(main())
