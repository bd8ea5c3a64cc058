"""GTSAM's KITTI example log (IMU at 100 Hz, GPS at 1 Hz, shipped inside the gtsam wheel).

What the fuser's KITTI test and bench/kitti.py share: the log as an IMU block and GPS
fixes, the IMU noise of GTSAM's example, and the estimate's errors at the GPS times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from factors.imu import ImuNoise
from geonav.nav.config import FuseConfig
from geonav.records import FixTable, FusionResult, ImuBlock

KITTI_GPS_SIGMA_M = math.sqrt(0.07)
"""GTSAM's KITTI example gives GPS a precision of 1/0.07 per axis."""


@dataclass
class Kitti:
    """GTSAM's KITTI log: raw columns, the IMU block and the fuser settings it needs."""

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

    Args:
        max_s: Only the first this many seconds of the log.

    Raises:
        FileNotFoundError: The gtsam wheel has no KITTI example data.
    """
    try:
        imu_path = gtsam.findExampleDataFile("KittiEquivBiasedImu.txt")
        gps_path = gtsam.findExampleDataFile("KittiGps_converted.txt")
        meta_path = gtsam.findExampleDataFile("KittiEquivBiasedImu_metadata.txt")
    except (RuntimeError, IndexError):
        raise FileNotFoundError("the KITTI example data is not in this gtsam wheel") from None
    if not all(Path(p).is_file() for p in (imu_path, gps_path, meta_path)):
        raise FileNotFoundError("the KITTI example data is not in this gtsam wheel")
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
    """The IMU noise of GTSAM's example, as continuous-time densities.

    The metadata's sigmas; its bias sigmas are per 100 Hz sample (x10 per sqrt(Hz)),
    times `bias_rw_scale` (1: the metadata as a random walk).
    """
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
    kitti: Kitti,
    every: int = 1,
    gaps: list[tuple[float, float]] | None = None,
    std_m: float | np.ndarray = KITTI_GPS_SIGMA_M,
) -> tuple[FixTable, np.ndarray]:
    """GPS from the second fix on as fixes (every `every`th), withheld inside `gaps` [s, abs].

    `std_m`: the fixes' sigma on x, y and z [m], one for all or one per GPS row.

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
    std = np.broadcast_to(np.asarray(std_m, dtype=np.float64), (n,))[idx]
    fixes = FixTable.from_xy(
        np.round(kitti.gps_t_s[idx] * 1e9).astype(np.int64),
        kitti.gps_xyz[idx, :2],
        std[:, None],
        z_m=kitti.gps_xyz[idx, 2],
        std_z_m=std,
    )
    return fixes, ~use


def errors_at_gps(kitti: Kitti, res: FusionResult) -> dict[str, np.ndarray]:
    """Estimate minus GPS at every GPS time inside the run, and the estimate's covariance.

    The estimate at a GPS time is the nearest keyframe's, moved to that time with its own
    velocity; the covariance is its horizontal one (2, 2) [m^2].
    """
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
