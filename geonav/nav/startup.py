"""Start-up: the initial attitude, velocity and heading from the first fixes and the IMU.

1. Roll and pitch from gravity: the mean specific force over the first
   `AlignmentConfig.gravity_window_s` after the first fix (each sample turned by the gyro
   into the body frame at the fix), assuming near-static or unaccelerated flight. The same
   window says whether the vehicle is static (then the initial velocity is zero and the
   mean gyro reading is the initial gyro bias; otherwise the gyro bias prior is wide,
   `AlignmentConfig.gyro_bias_sigma_radps`).
2. Yaw (`align`): a fix's own yaw if the first fix has one. Otherwise fixes are buffered
   until they spread over `AlignmentConfig.min_spread_m`; then yaw is solved by least
   squares that align the IMU-predicted displacements (integrated with roll and pitch
   only, in a yaw-free frame) with the fixes: ``fix_k = p0 + v0 t_k + 1/2 q t_k^2 + Rz(yaw)
   a_k``, linear in (p0, v0, q, cos yaw, sin yaw); v0 = q = 0 for a static start (q
   absorbs a tilt error and accelerometer bias). When that is not observable (straight,
   unaccelerated motion) or not good enough by `AlignmentConfig.max_wait_s`, yaw is the
   direction of travel of the fixes, the assumption cars and path-following multirotors
   satisfy (as GTSAM's KITTI example waits for GPS before trusting heading).
3. The buffered keyframes are solved together (`geonav.nav.startup_search`): again and
   again as the buffer grows, each from the last solution, so that the gyro bias and the
   attitude are tracked from the first seconds on; from the aligned heading, the
   solution's own and headings 30 deg apart while the cost is not chi-square consistent.
   A solution is taken only when it is consistent (else buffering goes on), and given to
   the online back end in one update (`feed`, `try_start`).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import B, E, V, W, X

from factors.alignment import imu_informative, solve_heading, track_heading
from factors.recovery import key_name
from geonav.errors import GeonavError
from geonav.nav.config import AlignmentConfig
from geonav.nav.keyframe_factors import Keyframe
from geonav.nav.solver_restart import SOLVER_ERRORS, failure, restarted
from geonav.nav.startup_search import FREE_YAW_SIGMA, Solution, yaw_of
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


def given_alignment(
    t_ns: int,
    world_xyz_m: npt.ArrayLike,
    sigma_m: float,
    yaw_rad: float,
    yaw_sigma_rad: float,
    rp: gtsam.Rot3,
    static: bool,
    gyro_bias_radps: FloatArray,
    acfg: AlignmentConfig,
) -> Alignment:
    """A start the user gives at `t_ns`: its position and heading, at rest.

    Roll and pitch are `rp`, from gravity; the velocity is zero, loose when the start does
    not look `static`.
    """
    return Alignment(
        t_ns=int(t_ns),
        aligned_t_ns=int(t_ns),
        world_R_body=gtsam.Rot3.Ypr(yaw_rad, rp.pitch(), rp.roll()).matrix(),
        world_t_body=np.asarray(world_xyz_m, dtype=np.float64).copy(),
        velocity_world_mps=np.zeros(3),
        yaw_sigma=float(yaw_sigma_rad),
        velocity_sigma_mps=(
            acfg.static_velocity_sigma_mps if static else acfg.moving_velocity_sigma_mps
        ),
        method="given",
        static=static,
        gyro_bias_radps=gyro_bias_radps,
        position_sigma_m=float(sigma_m),
    )


def provisional(
    kf0_t_ns: int,
    world_xy_m: FloatArray,
    z_m: float,
    yaw_rad: float,
    rp: gtsam.Rot3,
    static: bool,
    gyro_bias_radps: FloatArray,
    acfg: AlignmentConfig,
) -> Alignment:
    """The start before the heading is known: at the first fix, roll and pitch from gravity.

    `yaw_rad` is a placeholder (the start-up search's solves put a gauge prior on it).
    """
    return Alignment(
        t_ns=int(kf0_t_ns),
        aligned_t_ns=int(kf0_t_ns),
        world_R_body=gtsam.Rot3.Ypr(yaw_rad, rp.pitch(), rp.roll()).matrix(),
        world_t_body=np.array([world_xy_m[0], world_xy_m[1], z_m]),
        velocity_world_mps=np.zeros(3),
        yaw_sigma=math.pi,
        velocity_sigma_mps=(
            acfg.static_velocity_sigma_mps if static else acfg.moving_velocity_sigma_mps
        ),
        method="provisional",
        static=static,
        gyro_bias_radps=gyro_bias_radps,
    )


def feed(fuser: Any, kfs: list[Keyframe], al: Alignment, sol: Solution) -> Alignment:
    """Take start-up solution `sol` of the buffered keyframes; feed them to the online back end.

    `fuser` is the `geonav.nav.fuser.Fuser` (typed loosely: the fuser calls this, and a
    module imports the other one way only). The keyframes are reported as solved together
    (all of their fixes known), then given to the online back end in one update, at the
    solution. Should GTSAM fail there, the online back end starts from the last keyframe
    alone, under priors at its start-up state and inflated marginals
    (`geonav.nav.solver_restart`).

    Returns:
        The alignment with the solution's initial attitude and velocity, and whether it
        was consistent.
    """
    solved, lm = sol.values, sol.lm
    search = fuser.startup
    for k, kf in enumerate(kfs):
        kf.state = gtsam.NavState(solved.atPose3(X(k)), solved.atVector(V(k)))
        kf.bias = solved.atConstantBias(B(k))
        kf.cov_pose = lm.marginal_covariance(X(k))
        kf.cov_vel = lm.marginal_covariance(V(k))
        kf.cov_bias = lm.marginal_covariance(B(k))
        kf.accepted = kf.fix >= 0
    t_start = time.perf_counter()
    graph, values, stamps = gtsam.NonlinearFactorGraph(search.priors(al)), gtsam.Values(), {}
    for k, kf in enumerate(kfs):
        graph.push_back(search.factors[k][0])
        graph.push_back(search.factors[k][1])
        fk = gtsam.NonlinearFactorGraph(search.factors[k][0])
        if k == 0:
            fk.push_back(search.priors(al))
        fuser.keep(k, kf, fk, search.factors[k][1])
        values.insert(X(k), solved.atPose3(X(k)))
        values.insert(V(k), solved.atVector(V(k)))
        values.insert(B(k), solved.atConstantBias(B(k)))
        for key in (E(k), W(k)):
            if solved.exists(key):
                values.insert(key, solved.atVector(key))
        stamps.update(fuser.factors.stamps(k, kf.t_ns))
    # All at once: the online back end starts at the solution (fed one keyframe at a time,
    # its Gauss-Newton steps on the partial buffers wander off in their flat directions).
    hold = getattr(fuser.backend, "hold", None)
    if hold is not None:
        hold((kfs[-1].t_ns - fuser.t0_ns) * 1e-9 + fuser.cfg.startup_hold_s)
    try:
        fuser.backend.add(graph, values, stamps)
        fuser.backend.update()
    except SOLVER_ERRORS as exc:  # start from the last keyframe alone
        n = len(kfs) - 1
        action = f"restarted from {key_name(X(n))} of the start-up"
        fuser.recoveries.append(failure(exc, n, kfs[n].t_ns, action))
        kfs[n].recovery = action
        t_s = (kfs[n].t_ns - fuser.t0_ns) * 1e-9
        infl = fuser.cfg.restart_inflation
        fuser.backend = restarted(fuser.new_backend(), n, kfs[n], fuser.noise, infl, t_s)
        fuser.factors.restart_chains()
    step_ms = (time.perf_counter() - t_start) * 1e3 / len(kfs)
    for kf in kfs:
        kf.step_ms = step_ms
    if not sol.consistent:
        logger.warning(
            "start-up: taken inconsistent after %d tries (cost %.1f, consistent below %.1f)",
            search.tries,
            sol.cost,
            sol.bound,
        )
    return replace(
        al,
        world_R_body=solved.atPose3(X(0)).rotation().matrix(),
        velocity_world_mps=np.asarray(solved.atVector(V(0)), dtype=np.float64),
        consistent=sol.consistent,
        tries=search.tries,
    )


def try_start(fuser: Any, force: bool) -> Alignment | None:
    """One start-up try on the fuser's buffer, if due: the alignment if its solution is taken.

    The fuser's buffer is solved under the gauge prior until `align` gives a heading, then
    under the aligned prior; the solution is taken when consistent, when `force` (the end of
    the log) or after `AlignmentConfig.max_startup_s` of buffering.
    """
    kfs, search, acfg = fuser.pending, fuser.startup, fuser.cfg.alignment
    if not search.due(kfs, force, aligned=True):
        return None
    kf0 = kfs[0]
    z = fuser.initial_z(kf0.t_ns, kf0.fix)
    rp, static, gyro_bias = fuser.rp, fuser.static, fuser.gyro_bias
    al = align(kfs, fuser.cum, static, rp, gyro_bias, force, acfg, fuser.fixes, fuser.t0_ns, z)
    if al is None:
        f = fuser.fixes
        rows = [kf.fix for kf in kfs if kf.fix >= 0]
        spread = float(np.max(np.hypot(f.x_m[rows] - f.x_m[rows[0]], f.y_m[rows] - f.y_m[rows[0]])))
        # in motion, every second: the heading may be known any time now
        if not search.due(kfs, force, aligned=spread >= acfg.min_spread_m):
            return None
        xy = np.array([f.x_m[kf0.fix], f.y_m[kf0.fix]], dtype=np.float64)
        yaw = yaw_of(search.last.values) if search.last is not None else 0.0
        prov = provisional(kf0.t_ns, xy, z, yaw, rp, static, gyro_bias, acfg)
        sol = search.solve(kfs, prov, aligned=False)
        yaw_sigma = search.yaw_sigma(sol)
        logger.debug("start-up: heading +- %.1f deg before alignment", math.degrees(yaw_sigma))
        if not (sol.consistent and yaw_sigma <= acfg.max_yaw_sigma):
            return None
        # The motion told the heading before the fixes alone could (the IMU-motion fit
        # assumes the gyro bias it has; the solves estimate it).
        logger.info(
            "initial heading %.1f deg +- %.1f (imu_motion, the start-up solve) from %d fixes",
            math.degrees(yaw_of(sol.values)),
            math.degrees(yaw_sigma),
            len(rows),
        )
        al = replace(prov, aligned_t_ns=kfs[-1].t_ns, method="imu_motion", yaw_sigma=FREE_YAW_SIGMA)
        return feed(fuser, kfs, al, sol)
    sol = search.solve(kfs, al, aligned=True)
    span_s = (kfs[-1].t_ns - kf0.t_ns) * 1e-9
    if sol.consistent or force or span_s >= acfg.max_startup_s:
        return feed(fuser, kfs, al, sol)
    logger.info("start-up: not consistent after %.1f s of data; buffering for more", span_s)
    return None
