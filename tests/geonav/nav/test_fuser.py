"""geonav.nav.fuser: fixes + IMU (+ altitude) on a simulated flight and on GTSAM's KITTI log."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import pytest

from factors.imu import ImuNoise
from factors.kernel_pose import chi2_quantile
from geonav.nav.fuser import FuseConfig, FusionResult, fuse_fixes, keyframe_schedule
from geonav.records import FixTable, ImuBlock

logger = logging.getLogger(__name__)

KITTI_GPS_SIGMA_M = math.sqrt(0.07)
"""GTSAM's KITTI example gives GPS a precision of 1/0.07 per axis."""


# -- KITTI (also used by bench/kitti.py) --------------------------------------------------------


@dataclass
class Kitti:
    metadata: dict[str, float]
    gps_t_s: np.ndarray
    gps_xyz: np.ndarray
    imu_t_s_raw: np.ndarray
    imu_dt_s_raw: np.ndarray
    imu_accel_raw: np.ndarray
    imu_gyro_raw: np.ndarray
    imu: ImuBlock
    config: FuseConfig


def load_kitti(max_s: float | None = None) -> Kitti:
    """GTSAM's KITTI IMU (100 Hz) and GPS (1 Hz); the lone first IMU sample is dropped.

    That sample sits 1.9 s before the next one (its dt column is its own timestamp);
    GTSAM's example skips it too by starting at the second GPS fix.
    """
    try:
        imu_path = gtsam.findExampleDataFile("KittiEquivBiasedImu.txt")
        gps_path = gtsam.findExampleDataFile("KittiGps_converted.txt")
        meta_path = gtsam.findExampleDataFile("KittiEquivBiasedImu_metadata.txt")
    except (RuntimeError, IndexError):
        pytest.skip("the KITTI example data is not in this gtsam wheel")
    if not all(Path(p).is_file() for p in (imu_path, gps_path, meta_path)):
        pytest.skip("the KITTI example data is not in this gtsam wheel")
    lines = Path(meta_path).read_text().splitlines()
    meta = dict(zip(lines[0].split(), map(float, lines[1].split()), strict=True))
    raw = np.loadtxt(imu_path, skiprows=1)
    gps = np.loadtxt(gps_path, skiprows=1, delimiter=",")
    if max_s is not None:
        t_end = raw[0, 0] + max_s
        raw, gps = raw[raw[:, 0] <= t_end], gps[gps[:, 0] <= t_end]
    body = raw[1:]
    imu = ImuBlock(
        np.round(body[:, 0] * 1e9).astype(np.int64),
        np.ascontiguousarray(body[:, 5:8]),
        np.ascontiguousarray(body[:, 2:5]),
    )
    cfg = FuseConfig(gravity_mps2=9.8)
    return Kitti(
        meta, gps[:, 0], gps[:, 1:4], raw[:, 0], raw[:, 1], raw[:, 2:5], raw[:, 5:8], imu, cfg
    )


KITTI_BIAS_RW_SCALE = 15.0
"""GTSAM's example grows its bias BetweenFactor sigma with the square root of the IMU
samples counted since the start (its counter is never reset), not of those in the
interval: over the 470 s log that averages about sqrt(235) = 15 times the metadata's
per-sample sigma as a continuous random walk. This is that average."""


def kitti_noise(kitti: Kitti, bias_rw_scale: float = KITTI_BIAS_RW_SCALE) -> ImuNoise:
    """The metadata's sigmas; its bias sigmas are per 100 Hz sample (x10 per sqrt(Hz)),
    times `bias_rw_scale` (1: the metadata as a random walk)."""
    m = kitti.metadata
    rate = 1.0 / m["AverageDeltaT"]
    rw = math.sqrt(rate) * bias_rw_scale
    return ImuNoise(
        gyro_noise_density_radps_rthz=m["GyroscopeSigma"],
        gyro_random_walk_radps2_rthz=m["GyroscopeBiasSigma"] * rw,
        accel_noise_density_mps2_rthz=m["AccelerometerSigma"],
        accel_random_walk_mps3_rthz=m["AccelerometerBiasSigma"] * rw,
        gyro_bias_init_sigma_radps=5e-5,  # the example's bias prior
        accel_bias_init_sigma_mps2=0.1,
    )


def kitti_fixes(
    kitti: Kitti, every: int = 1, gaps: list[tuple[float, float]] | None = None
) -> tuple[FixTable, np.ndarray]:
    """GPS from the second fix on as fixes (every `every`th), withheld inside `gaps` [s, abs].

    Returns:
        The fixes and a mask over all GPS rows: True where the row is not a fix.
    """
    n = len(kitti.gps_t_s)
    use = np.zeros(n, bool)
    use[1:] = True
    if every > 1:
        use &= np.arange(n) % every == 0
    for a, b in gaps or []:
        use &= ~((kitti.gps_t_s > a) & (kitti.gps_t_s < b))
    idx = np.flatnonzero(use)
    fixes = FixTable.from_xy(
        np.round(kitti.gps_t_s[idx] * 1e9).astype(np.int64),
        kitti.gps_xyz[idx, :2],
        KITTI_GPS_SIGMA_M,
        z_m=kitti.gps_xyz[idx, 2],
        std_z_m=KITTI_GPS_SIGMA_M,
    )
    return fixes, ~use


def errors_at_gps(kitti: Kitti, res: FusionResult) -> dict[str, np.ndarray]:
    """Estimate minus GPS at every GPS time inside the run (the nearest keyframe, moved to the
    GPS time with its own velocity), and the estimate's horizontal covariance there."""
    t_kf = res.t_ns * 1e-9
    t = kitti.gps_t_s
    inside = np.flatnonzero((t >= t_kf[0]) & (t <= t_kf[-1]))
    k = np.clip(np.searchsorted(t_kf, t[inside]), 1, len(t_kf) - 1)
    k = np.where(np.abs(t_kf[k - 1] - t[inside]) < np.abs(t_kf[k] - t[inside]), k - 1, k)
    dt = t[inside] - t_kf[k]
    est = res.world_t_body[k, :2] + res.velocity_world_mps[k, :2] * dt[:, None]
    return {
        "t_s": t[inside],
        "gps_index": inside,
        "err": est - kitti.gps_xyz[inside, :2],
        "cov": res.cov_enu_m2[k][:, :2, :2],
    }


# -- simulated flight ------------------------------------------------------------------------

CORNERS_XY = [[0.0, 0.0], [250.0, 0.0], [250.0, 150.0]]
GAP_S = (40.0, 70.0)  # fixes withheld (30 s)
CHI2_2DOF_3SIGMA = chi2_quantile(0.9973, 2)


@dataclass
class SimFlight:
    traj: Any
    imu: ImuBlock
    altitude: Any
    noise: ImuNoise
    fixes: FixTable
    fix_rmse_m: float


@pytest.fixture(scope="module")
def sim() -> SimFlight:
    """90 s along an L-shaped path (hover, ramp, cruise 5 m/s, a 90 deg turn), ADIS16448
    IMU at 200 Hz, barometer at 25 Hz (0.3 m), fixes at 10 Hz with sigma 1 m."""
    from geonav.geo.path import PathPolyline
    from geonav.records import AltitudeBlock
    from replay.sim.trajectory import IMU_PRESETS, Trajectory, TrajectoryConfig, simulate_imu

    traj = Trajectory.along(
        PathPolyline.from_world_xy(CORNERS_XY), TrajectoryConfig(duration_s=90.0)
    )
    spec = IMU_PRESETS["adis16448"]
    samples = simulate_imu(traj, 200.0, spec, seed=1)
    rng = np.random.default_rng(7)
    t_fix = np.arange(0, int(traj.t1_s * 1e9), 100_000_000, dtype=np.int64)
    truth = traj.world_t_body(t_fix * 1e-9)[:, :2]
    measured = truth + rng.normal(0, 1.0, truth.shape)
    t_alt = np.arange(0, int(traj.t1_s * 1e9), 40_000_000, dtype=np.int64)
    alt = traj.world_t_body(t_alt * 1e-9)[:, 2] + rng.normal(0, 0.3, len(t_alt))
    noise = ImuNoise.from_euroc(
        {
            "gyroscope_noise_density": spec.gyroscope_noise_density,
            "gyroscope_random_walk": spec.gyroscope_random_walk,
            "accelerometer_noise_density": spec.accelerometer_noise_density,
            "accelerometer_random_walk": spec.accelerometer_random_walk,
        }
    )
    return SimFlight(
        traj,
        ImuBlock(samples.t_ns, samples.gyro_radps, samples.accel_mps2),
        AltitudeBlock(t_alt, alt),
        noise,
        FixTable.from_xy(t_fix, measured, 1.0),
        float(np.sqrt(np.mean(np.sum((measured - truth) ** 2, axis=1)))),
    )


def horizontal_errors(sim: SimFlight, res: FusionResult) -> tuple[np.ndarray, np.ndarray]:
    """Estimate minus truth (K, 2) [m] and the NEES of each keyframe (K,)."""
    err = res.world_t_body[:, :2] - sim.traj.world_t_body(res.t_ns * 1e-9)[:, :2]
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(res.cov_enu_m2[:, :2, :2]), err)
    return err, nees


def withheld(fixes: FixTable, gap_s: tuple[float, float]) -> FixTable:
    t = fixes.t_ns * 1e-9
    keep = ~((t > gap_s[0]) & (t < gap_s[1]))
    return FixTable.from_xy(fixes.t_ns[keep], np.column_stack([fixes.x_m, fixes.y_m])[keep], 1.0)


def test_keyframes_at_fixes_and_through_gaps() -> None:
    fix_t = np.array([1_000, 1_100, 2_000, 2_050], np.int64) * 1_000_000
    t, rows = keyframe_schedule(fix_t, 0, 2_500_000_000, 0.2)
    assert set(fix_t.tolist()) <= set(t.tolist())
    assert t[0] == fix_t[0] and t[-1] == 2_500_000_000
    assert np.all(np.diff(t) > 0) and np.diff(t).max() <= 200_000_000
    assert list(rows[np.isin(t, fix_t)]) == [0, 1, 2, 3]
    assert np.all(rows[~np.isin(t, fix_t)] == -1)


def test_fused_error_is_below_the_fixes_own(sim: SimFlight) -> None:
    res = fuse_fixes(sim.imu, sim.fixes, sim.altitude, sim.noise, mode="online")
    err, nees = horizontal_errors(sim, res)
    rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    logger.info("fused %.3f m vs fixes %.3f m, NEES %.2f", rmse, sim.fix_rmse_m, nees.mean())
    assert rmse < 0.5 * sim.fix_rmse_m  # measured: 0.39 vs 1.40
    assert 1.0 < nees.mean() < 3.0  # 2 dof: consistent
    # Started without a heading: found from the IMU and the fixes during the ramp.
    assert res.alignment.method == "imu_motion" and res.alignment.static
    yaw0 = sim.traj.yaw(np.array([res.alignment.t_ns * 1e-9]))[0]
    a = res.alignment.world_R_body
    yaw_err = math.atan2(a[1, 0], a[0, 0]) - yaw0
    assert abs(yaw_err) < 3 * res.alignment.yaw_sigma
    z_err = res.world_t_body[:, 2] - sim.traj.world_t_body(res.t_ns * 1e-9)[:, 2]
    assert np.sqrt(np.mean(z_err**2)) < 0.2  # barometer 0.3 m per sample
    assert res.fix_accepted[res.fix_index >= 0].mean() > 0.99
    # 10 Hz fixes: a keyframe at each, none between; one more at the end of the IMU.
    assert np.array_equal(res.fix_index[:-1], np.arange(len(sim.fixes)))
    assert res.fix_index[-1] == -1 and res.t_ns[-1] == sim.imu.t_ns[-1]


def test_a_30_s_gap_is_bridged_inside_the_3_sigma_envelope(sim: SimFlight) -> None:
    fixes = withheld(sim.fixes, GAP_S)
    res = fuse_fixes(sim.imu, fixes, sim.altitude, sim.noise, mode="online")
    t = res.t_ns * 1e-9
    gap = (t > GAP_S[0]) & (t < GAP_S[1])
    assert np.diff(res.t_ns[gap]).max() <= 200_000_000  # IMU-only keyframes every 0.2 s
    err, nees = horizontal_errors(sim, res)
    inside = np.mean(nees[gap] <= CHI2_2DOF_3SIGMA)
    drift = float(np.hypot(*err[gap][-1]))
    sigma = np.sqrt(np.trace(res.cov_enu_m2[gap][-1][:2, :2]))
    logger.info(
        "30 s gap: drift %.1f m, predicted sigma %.1f m, inside 3 sigma %.3f", drift, sigma, inside
    )
    assert inside >= 0.95
    assert sigma > 5 * np.sqrt(np.trace(res.cov_enu_m2[gap][0][:2, :2]))  # it grows
    # Offline smoothing uses the fixes after the gap too.
    off = fuse_fixes(sim.imu, fixes, sim.altitude, sim.noise, mode="offline")
    off_err, off_nees = horizontal_errors(sim, off)
    assert np.sqrt(np.mean(np.sum(off_err[gap] ** 2, 1))) < 0.5 * np.sqrt(
        np.mean(np.sum(err[gap] ** 2, 1))
    )
    assert np.mean(off_nees[gap] <= CHI2_2DOF_3SIGMA) >= 0.95


def test_fix_yaw_starts_at_once_and_outliers_are_gated(sim: SimFlight) -> None:
    t_end = 25e9
    keep = sim.fixes.t_ns < t_end
    t = sim.fixes.t_ns[keep]
    xy = np.column_stack([sim.fixes.x_m, sim.fixes.y_m])[keep].copy()
    yaw = sim.traj.yaw(t * 1e-9) + np.random.default_rng(3).normal(0, 0.02, len(t))
    xy[150] += [30.0, -20.0]  # one wild fix at 15 s
    fixes = FixTable.from_xy(t, xy, 1.0, yaw_rad=yaw, std_yaw_rad=0.02)
    imu = ImuBlock(
        *(a[sim.imu.t_ns <= t_end] for a in (sim.imu.t_ns, sim.imu.gyro_radps, sim.imu.accel_mps2))
    )
    res = fuse_fixes(imu, fixes, sim.altitude, sim.noise, mode="online")
    assert res.alignment.method == "fix_yaw" and res.alignment.aligned_t_ns == t[0]
    assert not res.fix_accepted[res.fix_index == 150][0]
    assert res.gate_d2[res.fix_index == 150][0] > 100
    err, _ = horizontal_errors(sim, res)
    assert np.abs(err).max() < 1.5
    yaw_err = np.angle(np.exp(1j * (res.yaw - sim.traj.yaw(res.t_ns * 1e-9))))
    assert np.degrees(np.sqrt(np.mean(yaw_err**2))) < 1.0


def test_headings_erring_with_the_altitude_are_coupled_to_z(sim: SimFlight) -> None:
    # Heading fixes off by k (z_ref - z): their images magnified as if from z_ref, which
    # errs slowly (0.3 m + 0.4 m sin). Taken as independent, the fused yaw follows that
    # error with a small claimed sigma; coupled to the barometer's z, it does not.
    from geonav.nav.fuser import GrowingFixes

    t_end = 60e9
    k, sigma = math.radians(0.7), 0.002  # rad/m, rad
    keep = sim.fixes.t_ns < t_end
    t = sim.fixes.t_ns[keep]
    xy = np.column_stack([sim.fixes.x_m, sim.fixes.y_m])[keep]
    z_true = sim.traj.world_t_body(t * 1e-9)[:, 2]
    dz = 0.3 + 0.4 * np.sin(2 * np.pi * t * 1e-9 / 40.0)
    rng = np.random.default_rng(5)
    yaw = sim.traj.yaw(t * 1e-9) + k * dz + rng.normal(0, sigma, len(t))
    imu = ImuBlock(
        *(a[sim.imu.t_ns <= t_end] for a in (sim.imu.t_ns, sim.imu.gyro_radps, sim.imu.accel_mps2))
    )

    def fused_yaw(coupled: bool) -> tuple[float, float]:
        fixes = GrowingFixes()
        for i in range(len(t)):
            fixes.append(
                int(t[i]), xy[i], np.eye(2), float(yaw[i]), sigma,
                yaw_per_z_rad_per_m=k if coupled else math.nan,
                yaw_z_ref_m=float(z_true[i] + dz[i]) if coupled else math.nan,
            )  # fmt: skip
        res = fuse_fixes(imu, fixes, sim.altitude, sim.noise, mode="online")  # type: ignore[arg-type]
        late = res.t_ns > 10e9  # past the start-up
        err = np.angle(np.exp(1j * (res.yaw - sim.traj.yaw(res.t_ns * 1e-9))))[late]
        nees = np.mean((err / res.yaw_sigma_rad[late]) ** 2)
        return float(np.sqrt(np.mean(err**2))), float(nees)

    rmse_free, nees_free = fused_yaw(False)
    rmse_coupled, nees_coupled = fused_yaw(True)
    logger.info(
        "yaw: independent %.3f deg NEES %.1f, coupled %.3f deg NEES %.2f",
        math.degrees(rmse_free), nees_free, math.degrees(rmse_coupled), nees_coupled,
    )  # fmt: skip
    assert nees_free > 10.0
    assert rmse_coupled < 0.3 * rmse_free
    assert 0.2 < nees_coupled < 3.0


def test_a_drifting_altitude_gets_an_offset_state(sim: SimFlight) -> None:
    # A barometer drifting 0.05 m/sqrt(s) (0.47 m sd after 90 s) over 0.3 m white noise.
    # Taken as white with the default sigma, the smoothed z claims centimetres over the
    # whole flight; with the offset state A(k), its z NEES is that of a consistent
    # estimate, and the estimate itself is no worse.
    from geonav.records import AltitudeBlock

    t = sim.altitude.t_ns
    z_true = sim.traj.world_t_body(t * 1e-9)[:, 2]
    drift = 0.05  # m/sqrt(s)
    nees: dict[bool, list[float]] = {False: [], True: []}
    rmse: dict[bool, list[float]] = {False: [], True: []}
    for seed in range(4):
        rng = np.random.default_rng(100 + seed)
        walk = np.cumsum(rng.normal(0.0, drift * math.sqrt(0.04), len(t)))  # 25 Hz
        alt = AltitudeBlock(t, z_true + walk + rng.normal(0.0, 0.3, len(t)))
        for modelled in (False, True):
            cfg = FuseConfig(
                altitude_drift_m_per_sqrt_s=drift if modelled else 0.0,
                altitude_noise_m=0.3,
                altitude_offset_sigma_m=0.01,
            )
            res = fuse_fixes(sim.imu, sim.fixes, alt, sim.noise, mode="offline", config=cfg)
            dz = res.world_t_body[:, 2] - sim.traj.world_t_body(res.t_ns * 1e-9)[:, 2]
            nees[modelled].append(float(np.mean(dz**2 / res.cov_enu_m2[:, 2, 2])))
            rmse[modelled].append(float(np.sqrt(np.mean(dz**2))))
    # Online the factors stay white (the drift over the 10 s lag is small): the same run.
    online = [
        fuse_fixes(
            sim.imu, sim.fixes, alt, sim.noise, config=FuseConfig(altitude_drift_m_per_sqrt_s=d)
        )
        for d in (0.0, drift)
    ]
    assert np.array_equal(online[0].world_t_body, online[1].world_t_body)
    for bad in (
        {"altitude_drift_m_per_sqrt_s": -0.01},
        {"altitude_drift_m_per_sqrt_s": math.nan},
        {"altitude_noise_m": 0.0},
        {"altitude_offset_sigma_m": math.inf},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            FuseConfig(**bad)  # type: ignore[arg-type]
    logger.info("z NEES as white %s, with the offset state %s", nees[False], nees[True])
    # Four flights, each a random walk worth a few independent draws: a consistent
    # estimate's mean NEES lies well inside [0.3, 3].
    assert 0.3 < np.mean(nees[True]) < 3.0
    assert np.mean(nees[False]) > 10 * np.mean(nees[True])
    assert np.mean(rmse[True]) < 1.05 * np.mean(rmse[False])


def test_repeated_views_at_rest_do_not_average_down(sim: SimFlight) -> None:
    # 30 fixes in the 3 s hover, 1 m sigma: taken as independent the position variance
    # falls (to 0.18 m^2 here: the IMU lets the hover drift); with 80% of the error a
    # view state repeated at rest (rho 0.999 from fix to fix) it stays near
    # 0.8 + 0.2 / 30 m^2, as generalised least squares of a mean under that covariance
    # says.
    from geonav.nav.fuser import GrowingFixes

    t_end = 2.95e9
    keep = sim.fixes.t_ns < t_end
    t = sim.fixes.t_ns[keep]
    xy = np.column_stack([sim.fixes.x_m, sim.fixes.y_m])[keep]
    yaw = sim.traj.yaw(t * 1e-9)
    imu = ImuBlock(
        *(a[sim.imu.t_ns <= t_end] for a in (sim.imu.t_ns, sim.imu.gyro_radps, sim.imu.accel_mps2))
    )
    cfg = FuseConfig(fix_coloured_fraction=0.1, fix_view_fraction=0.8)

    def last_variance(view: bool) -> float:
        fixes = GrowingFixes()
        for i in range(len(t)):
            fixes.append(
                int(t[i]), xy[i], np.eye(2), float(yaw[i]), 0.02, rho_prev=0.0,
                rho_view_prev=(0.0 if i == 0 else 0.999) if view else math.nan,
            )  # fmt: skip
        res = fuse_fixes(imu, fixes, sim.altitude, sim.noise, config=cfg)  # type: ignore[arg-type]
        return float(np.mean(np.diag(res.cov_enu_m2[res.fix_index == len(t) - 1][0][:2, :2])))

    n = len(t)
    corr = 0.8 * 0.999 ** np.abs(np.subtract.outer(np.arange(n), np.arange(n))) + 0.2 * np.eye(n)
    gls = 1.0 / float(np.sum(np.linalg.inv(corr)))
    assert n == 30 and 0.79 < gls < 0.82
    with_view, without = last_variance(True), last_variance(False)
    assert with_view == pytest.approx(gls, rel=0.1)
    assert without < 0.3 * with_view


def test_no_motion_no_heading(sim: SimFlight) -> None:
    from geonav.nav.fuser import AlignmentError

    t = sim.fixes.t_ns[sim.fixes.t_ns < 2.5e9]  # hovering: the fixes never spread
    fixes = FixTable.from_xy(t, np.zeros((len(t), 2)), 1.0)
    imu = ImuBlock(
        *(a[sim.imu.t_ns <= 2.5e9] for a in (sim.imu.t_ns, sim.imu.gyro_radps, sim.imu.accel_mps2))
    )
    with pytest.raises(AlignmentError, match="heading"):
        fuse_fixes(imu, fixes, None, sim.noise)


# -- KITTI -------------------------------------------------------------------------------------


def test_kitti_gps_every_second_and_a_10_s_gap() -> None:
    kitti = load_kitti(max_s=150.0)
    gap = (kitti.gps_t_s[1] + 90.0, kitti.gps_t_s[1] + 100.0)
    fixes, held = kitti_fixes(kitti, gaps=[gap])
    res = fuse_fixes(kitti.imu, fixes, None, kitti_noise(kitti), config=kitti.config)
    assert res.alignment.method == "track" and not res.alignment.static  # a moving car
    e = errors_at_gps(kitti, res)
    horiz = np.hypot(*e["err"].T)
    used = ~held[e["gps_index"]]
    in_gap = (e["t_s"] > gap[0]) & (e["t_s"] < gap[1])
    cov = e["cov"][in_gap] + np.eye(2) * KITTI_GPS_SIGMA_M**2
    d2 = np.einsum("ni,nij,nj->n", e["err"][in_gap], np.linalg.inv(cov), e["err"][in_gap])
    logger.info(
        "KITTI: %.2f m vs used GPS, %.1f m at the end of the gap, NEES %.2f",
        float(np.sqrt(np.mean(horiz[used] ** 2))),
        horiz[in_gap][-1],
        d2.mean(),
    )
    assert np.sqrt(np.mean(horiz[used] ** 2)) < 0.5
    assert horiz[in_gap][-1] < 10.0
    assert np.mean(d2 <= CHI2_2DOF_3SIGMA) >= 0.75


def test_fuse_imports_neither_torch_cv2_rerun_nor_replay() -> None:
    import json
    import subprocess
    import sys

    code = "import sys, json, geonav.nav.fuser; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    mods = {m.split(".")[0] for m in json.loads(out.stdout.splitlines()[-1])}
    assert not mods & {"torch", "cv2", "rerun", "onnxruntime", "replay"}
