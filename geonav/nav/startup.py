"""Start-up: the initial attitude, velocity and heading from the first fixes and the IMU.

1. Roll and pitch from gravity: the mean accelerometer reading over the first
   `AlignmentConfig.gravity_window_s` after the first fix, assuming near-static or
   unaccelerated flight. The same window says whether the vehicle is static (then the
   initial velocity is zero and the mean gyro reading is the initial gyro bias).
2. Yaw (`align`): a fix's own yaw if the first fix has one. Otherwise fixes are buffered
   until they spread over `AlignmentConfig.min_spread_m`; then yaw is solved by least
   squares that align the IMU-predicted displacements (integrated with roll and pitch
   only, in a yaw-free frame) with the fixes: ``fix_k = p0 + v0 t_k + 1/2 q t_k^2 + Rz(yaw)
   a_k``, linear in (p0, v0, q, cos yaw, sin yaw); v0 = q = 0 for a static start (q
   absorbs a tilt error and accelerometer bias). When that is not observable (straight,
   unaccelerated motion) or not good enough by `AlignmentConfig.max_wait_s`, yaw is the
   direction of travel of the fixes, the assumption cars and path-following multirotors
   satisfy (as GTSAM's KITTI example waits for GPS before trusting heading).
3. The buffered keyframes are then solved together (`geonav.nav.fuser.Fuser`'s start-up
   batch, restarted from headings 30 deg apart while its cost is not chi-square
   consistent) and fed to the online back end.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

from factors.alignment import imu_informative, solve_heading, track_heading
from geonav.errors import GeonavError
from geonav.nav.config import AlignmentConfig
from geonav.nav.keyframe_factors import Keyframe
from geonav.records import Alignment

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


class AlignmentError(GeonavError):
    """The fixes never allowed the initial heading to be found (too few, or no motion)."""


def align(
    kfs: list[Keyframe],
    cum: list[gtsam.NavState],
    static: bool,
    rp: gtsam.Rot3,
    gyro_bias: FloatArray,
    force: bool,
    acfg: AlignmentConfig,
    fixes: Any,
    t0_ns: int,
    initial_z_m: float,
) -> Alignment | None:
    """The initial state from the buffered keyframes' fixes, or None to wait for more.

    Args:
        kfs: The buffered keyframes, the first with a fix.
        cum: The IMU prediction at each of them from the first, with roll and pitch from
            gravity and yaw zero (a yaw-free frame).
        static: The start is at rest (then the initial velocity is zero).
        rp: Roll and pitch from gravity.
        gyro_bias: The initial gyro bias estimate (3,) [rad/s].
        force: Align now with what there is (the end of the flight).
        acfg: Settings.
        fixes: The fix table, by row.
        t0_ns: Time of the first keyframe [ns].
        initial_z_m: The initial world z [m].

    Raises:
        AlignmentError: `force` and the fixes do not give a heading.
    """
    f = fixes
    rows = [i for i, kf in enumerate(kfs) if kf.fix >= 0]
    idx = np.array([kfs[i].fix for i in rows])
    t_s = np.array([(kfs[i].t_ns - t0_ns) * 1e-9 for i in rows])
    xy = np.column_stack([f.x_m[idx], f.y_m[idx]])
    first = int(idx[0])
    p0, v0 = xy[0], np.zeros(2)
    if math.isfinite(float(f.yaw_rad[first])):
        yaw, yaw_sigma, method = float(f.yaw_rad[first]), float(f.std_yaw_rad[first]), "fix_yaw"
        if not static:  # the initial velocity: from the first few fixes
            if (len(rows) < 3 or t_s[-1] < acfg.velocity_fit_s) and not force:
                return None
            if len(rows) >= 2:
                _, p0, v0 = track_heading(t_s, xy)
    else:
        spread = float(np.max(np.hypot(*(xy - xy[0]).T)))
        if spread < acfg.min_spread_m:
            if not force:
                return None
            raise AlignmentError(
                f"the fixes never spread over {acfg.min_spread_m:g} m (at most {spread:.1f} m):"
                " the initial heading cannot be found from motion; give fixes with yaw_rad"
            )
        imu_xy = np.array([cum[i].position()[:2] for i in rows])
        std = np.column_stack([f.std_x_m[idx], f.std_y_m[idx]])
        sol = solve_heading(t_s, xy, std, imu_xy, static)
        waited = force or t_s[-1] >= acfg.max_wait_s
        if sol is not None and sol[1] <= acfg.max_yaw_sigma:
            yaw, yaw_sigma, p0, v0 = sol
            method = "imu_motion"
        elif waited or (not static and not imu_informative(t_s, imu_xy)):
            yaw, p_fit, v_fit = track_heading(t_s, xy)
            if not static:
                p0, v0 = p_fit, v_fit
            yaw_sigma, method = acfg.track_yaw_sigma, "track"
        else:
            return None  # the IMU will tell the heading with a few more fixes
    logger.info(
        "initial heading %.1f deg +- %.1f (%s) from %d fixes",
        math.degrees(yaw),
        math.degrees(yaw_sigma),
        method,
        len(rows),
    )
    rot = gtsam.Rot3.Ypr(yaw, rp.pitch(), rp.roll())
    v_sigma = acfg.static_velocity_sigma_mps if static else acfg.moving_velocity_sigma_mps
    # The prior on yaw: the track assumption (forward motion) is information the graph
    # lacks; a fix's yaw and the IMU-motion fit come from factors already in the graph,
    # so their prior is loose (no double counting).
    yaw_sigma = yaw_sigma if method == "track" else max(yaw_sigma, acfg.loose_yaw_sigma)
    return Alignment(
        t_ns=kfs[0].t_ns,
        aligned_t_ns=kfs[rows[-1]].t_ns,
        world_R_body=rot.matrix(),
        world_t_body=np.array([p0[0], p0[1], initial_z_m]),
        velocity_world_mps=np.array([v0[0], v0[1], 0.0]),
        yaw_sigma=yaw_sigma,
        velocity_sigma_mps=v_sigma,
        method=method,
        static=static,
        gyro_bias_radps=gyro_bias,
    )
