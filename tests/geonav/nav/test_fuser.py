"""geonav.nav.fuser: fixes + IMU (+ altitude) on a simulated flight and on GTSAM's KITTI log."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np
import numpy.typing as npt
import pytest

from factors.kernel_pose import chi2_quantile
from geonav.nav.config import FuseConfig
from geonav.nav.fix_stream import fuse_fixes
from geonav.records import FixTable, FusionResult, ImuBlock
from replay.flight.kitti import (
    KITTI_GPS_SIGMA_M,
    errors_at_gps,
    kitti_fixes,
    kitti_noise,
    load_kitti,
)
from replay.sim.fix_flight import FixFlight, fix_flight

logger = logging.getLogger(__name__)

# -- simulated flight ------------------------------------------------------------------------

CORNERS_XY = [[0.0, 0.0], [250.0, 0.0], [250.0, 150.0]]
GAP_S = (40.0, 70.0)  # fixes withheld (30 s)
FloatArray = npt.NDArray[np.float64]
CHI2_2DOF_3SIGMA = chi2_quantile(0.9973, 2)


SimFlight = FixFlight


@pytest.fixture(scope="module")
def sim() -> SimFlight:
    """90 s along an L-shaped path (hover, ramp, cruise 5 m/s, a 90 deg turn), ADIS16448
    IMU at 200 Hz, barometer at 25 Hz (0.3 m), fixes at 10 Hz with sigma 1 m."""
    from geonav.geo.path import PathPolyline
    from replay.sim.imu import IMU_PRESETS
    from replay.sim.trajectory import Trajectory, TrajectoryConfig

    traj = Trajectory.along(
        PathPolyline.from_world_xy(CORNERS_XY), TrajectoryConfig(duration_s=90.0)
    )
    t_fix = np.arange(0, int(traj.t1_s * 1e9), 100_000_000, dtype=np.int64)
    return fix_flight(traj, IMU_PRESETS["adis16448"], t_fix * 1e-9, 1.0, imu_seed=1, noise_seed=7)


def horizontal_errors(sim: SimFlight, res: FusionResult) -> tuple[np.ndarray, np.ndarray]:
    """Estimate minus truth (K, 2) [m] and the NEES of each keyframe (K,)."""
    err = res.world_t_body[:, :2] - sim.motion.world_t_body(res.t_ns * 1e-9)[:, :2]
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(res.cov_enu_m2[:, :2, :2]), err)
    return err, nees


def withheld(fixes: FixTable, gap_s: tuple[float, float]) -> FixTable:
    t = fixes.t_ns * 1e-9
    keep = ~((t > gap_s[0]) & (t < gap_s[1]))
    return FixTable.from_xy(fixes.t_ns[keep], np.column_stack([fixes.x_m, fixes.y_m])[keep], 1.0)


def test_keyframes_at_fixes_and_evenly_through_gaps_to_the_imu_end(sim: SimFlight) -> None:
    # Fixes at 1.0, 1.1, 2.0 and 2.05 s, the IMU to 2.5 s, keyframes at most 0.2 s apart:
    # each fix is a keyframe; the 0.9 s gap gets 4 evenly spaced IMU-only keyframes (0.18 s
    # apart) and the 0.45 s after the last fix 2 (0.15 s apart), the last at the IMU's end.
    fix_t = np.array([1_000, 1_100, 2_000, 2_050], np.int64) * 1_000_000
    fixes = FixTable.from_xy(fix_t, sim.motion.world_t_body(fix_t * 1e-9)[:, :2], 1.0)
    upto = sim.imu.t_ns <= 2_500_000_000
    imu = ImuBlock(sim.imu.t_ns[upto], sim.imu.gyro_radps[upto], sim.imu.accel_mps2[upto])
    fixes_yaw = replace(fixes, yaw_rad=sim.motion.yaw(fix_t * 1e-9), std_yaw_rad=np.full(4, 0.1))
    res = fuse_fixes(imu, fixes_yaw, None, sim.noise)
    gap = [1_100 + 180 * i for i in range(1, 5)]
    tail = [2_050 + 150 * i for i in range(1, 4)]
    expected = [1_000, 1_100, *gap, 2_000, 2_050, *tail]
    assert res.t_ns.tolist() == [t * 1_000_000 for t in expected]
    assert res.t_ns[-1] == imu.t_ns[-1]
    assert res.fix_index.tolist() == [0, 1, -1, -1, -1, -1, 2, 3, -1, -1, -1]


def test_fused_error_is_below_the_fixes_own(sim: SimFlight) -> None:
    res = fuse_fixes(sim.imu, sim.fixes, sim.altitude, sim.noise, mode="online")
    err, nees = horizontal_errors(sim, res)
    rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    logger.info("fused %.3f m vs fixes %.3f m, NEES %.2f", rmse, sim.fix_rmse_m, nees.mean())
    assert rmse < 0.5 * sim.fix_rmse_m  # measured: 0.39 vs 1.40
    assert 1.0 < nees.mean() < 3.0  # 2 dof: consistent
    # Started without a heading: found from the IMU and the fixes during the ramp.
    assert res.alignment.method == "imu_motion" and res.alignment.static
    yaw0 = sim.motion.yaw(np.array([res.alignment.t_ns * 1e-9]))[0]
    a = res.alignment.world_R_body
    yaw_err = math.atan2(a[1, 0], a[0, 0]) - yaw0
    assert abs(yaw_err) < 3 * res.alignment.yaw_sigma
    z_err = res.world_t_body[:, 2] - sim.motion.world_t_body(res.t_ns * 1e-9)[:, 2]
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
    yaw = sim.motion.yaw(t * 1e-9) + np.random.default_rng(3).normal(0, 0.02, len(t))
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
    yaw_err = np.angle(np.exp(1j * (res.yaw - sim.motion.yaw(res.t_ns * 1e-9))))
    assert np.degrees(np.sqrt(np.mean(yaw_err**2))) < 1.0


@pytest.mark.parametrize("offset_m", [7.0, 40.0, 150.0])
def test_a_run_of_shifted_fixes_is_never_taken_over_the_gate(
    sim: SimFlight, offset_m: float
) -> None:
    # From 20 s on every fix is shifted by the same offset: a consistent alias (a wrong map
    # of look-alike ground). However long the rejections last, no fix outside the gate is
    # used; the IMU-only covariance grows and stays honest about the truth, and where it
    # grows to hold the offset (7 m, after some seconds) the shifted fixes pass the gate
    # like any other. (The old rule took a fix over the gate after 3 s of rejections: at
    # 40 m, d2 72 against the gate's 18.4, 8 sigma off.)
    t_end, t_shift = 40e9, 20e9
    keep = sim.fixes.t_ns < t_end
    t = sim.fixes.t_ns[keep]
    xy = np.column_stack([sim.fixes.x_m, sim.fixes.y_m])[keep].copy()
    xy[t >= t_shift] += [0.0, offset_m]
    imu = ImuBlock(
        *(a[sim.imu.t_ns <= t_end] for a in (sim.imu.t_ns, sim.imu.gyro_radps, sim.imu.accel_mps2))
    )
    cfg = FuseConfig()
    res = fuse_fixes(imu, FixTable.from_xy(t, xy, 1.0), sim.altitude, sim.noise, config=cfg)
    assert cfg.gate_probability is not None
    thr = chi2_quantile(cfg.gate_probability, 2)
    late = (res.fix_index >= 0) & (res.t_ns >= t_shift)
    assert res.gate_d2[late].max() > thr  # the run started outside the gate
    assert np.all(res.gate_d2[res.fix_accepted & late] <= thr)
    err, nees = horizontal_errors(sim, res)
    if offset_m > 100:
        assert not (res.fix_accepted & late).any()
    coasting = late & ~res.fix_accepted
    assert np.mean(nees[coasting] <= CHI2_2DOF_3SIGMA) >= 0.95
    assert np.abs(err[res.t_ns < t_shift]).max() < 1.5


def test_headings_erring_with_the_altitude_are_coupled_to_z(sim: SimFlight) -> None:
    # Heading fixes off by k (z_ref - z): their images magnified as if from z_ref, which
    # errs slowly (0.3 m + 0.4 m sin). Taken as independent, the fused yaw follows that
    # error with a small claimed sigma; coupled to the barometer's z, it does not.
    from geonav.nav.fix_table import GrowingFixes

    t_end = 60e9
    k, sigma = math.radians(0.7), 0.002  # rad/m, rad
    keep = sim.fixes.t_ns < t_end
    t = sim.fixes.t_ns[keep]
    xy = np.column_stack([sim.fixes.x_m, sim.fixes.y_m])[keep]
    z_true = sim.motion.world_t_body(t * 1e-9)[:, 2]
    dz = 0.3 + 0.4 * np.sin(2 * np.pi * t * 1e-9 / 40.0)
    rng = np.random.default_rng(5)
    yaw = sim.motion.yaw(t * 1e-9) + k * dz + rng.normal(0, sigma, len(t))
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
        err = np.angle(np.exp(1j * (res.yaw - sim.motion.yaw(res.t_ns * 1e-9))))[late]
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
    z_true = sim.motion.world_t_body(t * 1e-9)[:, 2]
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
            dz = res.world_t_body[:, 2] - sim.motion.world_t_body(res.t_ns * 1e-9)[:, 2]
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
    from geonav.nav.fix_table import GrowingFixes

    t_end = 2.95e9
    keep = sim.fixes.t_ns < t_end
    t = sim.fixes.t_ns[keep]
    xy = np.column_stack([sim.fixes.x_m, sim.fixes.y_m])[keep]
    yaw = sim.motion.yaw(t * 1e-9)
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


def test_fixes_erring_together_for_tens_of_metres_are_fused_consistently(sim: SimFlight) -> None:
    # Fixes as across dates: 90% of a 1 m error correlated over 30 m of flight (a
    # Gauss-Markov error, rho = exp(-moved / 30 m) from fix to fix), 10% white. Taken as
    # independent, the graph averages the stretch down and claims a covariance far too
    # small (measured: NEES 40.7, RMSE 1.63 m, above the fixes' 1.43 m); with the model
    # (the fix table's rho_prev and FuseConfig.fix_coloured_fraction) it is consistent
    # and no worse than its fixes (NEES 1.98, RMSE 1.35 m, every keyframe inside 3 sigma).
    from geonav.nav.fix_table import GrowingFixes

    t, truth, err, rho = _correlated_fixes(sim, 30.0, seed=1)
    fix_rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))

    def fused(modelled: bool) -> tuple[float, float, float]:
        fixes = GrowingFixes()
        for i in range(len(t)):
            r = (0.0 if i == 0 else float(rho[i])) if modelled else math.nan
            fixes.append(int(t[i]), truth[i] + err[i], np.eye(2), math.nan, math.nan, rho_prev=r)
        cfg = FuseConfig(fix_coloured_fraction=0.9)
        res = fuse_fixes(sim.imu, fixes, sim.altitude, sim.noise, config=cfg)  # type: ignore[arg-type]
        e, nees = horizontal_errors(sim, res)
        rmse = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
        return rmse, float(nees.mean()), float(np.mean(nees <= CHI2_2DOF_3SIGMA))

    rmse, nees, inside = fused(True)
    logger.info("modelled: %.3f m (fixes %.3f m), NEES %.2f", rmse, fix_rmse, nees)
    assert rmse < fix_rmse and 1.0 < nees < 4.0 and inside > 0.95
    _, nees_w, inside_w = fused(False)
    assert nees_w > 10.0 and inside_w < 0.8


def _correlated_fixes(
    sim: SimFlight, length_m: float, seed: int
) -> tuple[npt.NDArray[np.int64], FloatArray, FloatArray, FloatArray]:
    """Fix times, truth, errors (0.9 of a 1 m error correlated over `length_m`), rho."""
    t = sim.fixes.t_ns
    truth = sim.motion.world_t_body(t * 1e-9)[:, :2]
    rho = np.exp(-np.r_[0.0, np.hypot(*np.diff(truth, axis=0).T)] / length_m)
    rng = np.random.default_rng(seed)
    col = np.zeros((len(t), 2))
    col[0] = rng.normal(0, 1, 2)
    for i in range(1, len(t)):
        col[i] = rho[i] * col[i - 1] + math.sqrt(1 - rho[i] ** 2) * rng.normal(0, 1, 2)
    err = math.sqrt(0.9) * col + math.sqrt(0.1) * rng.normal(0, 1, (len(t), 2))
    return t, truth, err, rho


def test_the_gate_expects_the_error_state_correlated_fixes_carry(sim: SimFlight) -> None:
    # Fixes erring together over 30 m: the gate's prediction is the position plus the
    # error state the fix chains to, with their joint covariance and the fix's fresh
    # error (1 - beta rho^2) R. Its squared distances are then chi-square with 2 dof
    # (mean 2); against the position alone and the fix's whole covariance they would
    # average far less (the carried error counted as new), and a fix that jumps 3 m
    # away from its predecessors would pass (d2 about 8 against a bound of 18.4).
    from geonav.nav.fix_table import GrowingFixes

    t, truth, err, rho = _correlated_fixes(sim, 30.0, seed=2)
    jump = int(np.searchsorted(t, t[0] + 30e9))  # a moment of steady tracking
    err_jumped = err.copy()
    err_jumped[jump] += (3.0, 0.0)
    cfg = FuseConfig(fix_coloured_fraction=0.9)

    def run(e: FloatArray) -> FusionResult:
        fixes = GrowingFixes()
        for i in range(len(t)):
            r = 0.0 if i == 0 else float(rho[i])
            fixes.append(int(t[i]), truth[i] + e[i], np.eye(2), math.nan, math.nan, rho_prev=r)
        return fuse_fixes(sim.imu, fixes, sim.altitude, sim.noise, config=cfg)  # type: ignore[arg-type]

    res = run(err)
    d2 = res.gate_d2[np.isfinite(res.gate_d2)]
    logger.info("gate d2: mean %.2f over %d fixes", d2.mean(), len(d2))
    assert len(d2) > 100 and 1.5 < d2.mean() < 2.7
    jumped = run(err_jumped)
    k = int(np.flatnonzero(jumped.fix_index == jump)[0])
    assert jumped.gate_d2[k] > chi2_quantile(0.9999, 2) and not jumped.fix_accepted[k]
    assert res.fix_accepted[int(np.flatnonzero(res.fix_index == jump)[0])]


def test_no_motion_no_heading(sim: SimFlight) -> None:
    from geonav.nav.startup import AlignmentError

    t = sim.fixes.t_ns[sim.fixes.t_ns < 2.5e9]  # hovering: the fixes never spread
    fixes = FixTable.from_xy(t, np.zeros((len(t), 2)), 1.0)
    imu = ImuBlock(
        *(a[sim.imu.t_ns <= 2.5e9] for a in (sim.imu.t_ns, sim.imu.gyro_radps, sim.imu.accel_mps2))
    )
    with pytest.raises(AlignmentError, match="heading"):
        fuse_fixes(imu, fixes, None, sim.noise)


# -- KITTI -------------------------------------------------------------------------------------


def test_kitti_track_meets_the_withheld_gps_between_fixes_and_through_a_10_s_gap() -> None:
    # Every other GPS fix is fused; the track is scored against the ones it never saw
    # (and those in a 10 s gap), each within the 3-sigma ellipse of the estimate's
    # covariance plus the GPS's own.
    try:
        kitti = load_kitti(max_s=150.0)
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    gap = (kitti.gps_t_s[1] + 90.0, kitti.gps_t_s[1] + 100.0)
    fixes, held = kitti_fixes(kitti, every=2, gaps=[gap])
    res = fuse_fixes(kitti.imu, fixes, None, kitti_noise(kitti), config=kitti.config)
    assert res.alignment.method == "track" and not res.alignment.static  # a moving car
    e = errors_at_gps(kitti, res)
    horiz = np.hypot(*e["err"].T)
    withheld = held[e["gps_index"]]
    in_gap = (e["t_s"] > gap[0]) & (e["t_s"] < gap[1])
    between = withheld & ~in_gap
    cov = e["cov"] + np.eye(2) * KITTI_GPS_SIGMA_M**2
    d2 = np.einsum("ni,nij,nj->n", e["err"], np.linalg.inv(cov), e["err"])
    logger.info(
        "KITTI: %.2f m vs withheld GPS, %.1f m at the end of the gap, NEES %.2f / %.2f",
        float(np.sqrt(np.mean(horiz[between] ** 2))),
        horiz[in_gap][-1],
        d2[between].mean(),
        d2[in_gap].mean(),
    )
    assert between.sum() > 50
    assert np.sqrt(np.mean(horiz[between] ** 2)) < 0.6
    assert horiz[in_gap][-1] < 10.0
    assert np.mean(d2[between] <= CHI2_2DOF_3SIGMA) >= 0.9
    assert np.mean(d2[in_gap] <= CHI2_2DOF_3SIGMA) >= 0.75


def test_fuse_imports_neither_torch_cv2_rerun_nor_replay() -> None:
    import json
    import subprocess
    import sys

    code = "import sys, json, geonav.nav.fuser; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    mods = {m.split(".")[0] for m in json.loads(out.stdout.splitlines()[-1])}
    assert not mods & {"torch", "cv2", "rerun", "onnxruntime", "replay"}
