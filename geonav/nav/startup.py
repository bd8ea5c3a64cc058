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
import time
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import B, E, V, W, X

from factors.alignment import imu_informative, solve_heading, track_heading
from factors.backend import BatchBackend
from factors.imu import bias_prior_factor
from factors.kernel_pose import chi2_quantile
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


def _guess(
    fuser: Any,
    kfs: list[Keyframe],
    rot: gtsam.Rot3,
    al: Alignment,
    bias0: gtsam.imuBias.ConstantBias,
) -> tuple[gtsam.Values, list[gtsam.NavState]]:
    """Initial values of the buffered keyframes: the IMU prediction from (rot, al)."""
    state = gtsam.NavState(gtsam.Pose3(rot, al.world_t_body), al.velocity_world_mps)
    guess, states = gtsam.Values(), []
    for k, kf in enumerate(kfs):
        if kf.pim is not None:
            state = kf.pim.predict(state, bias0)
        guess.insert(fuser.factors.values(k, state, bias0))
        states.append(state)
    return guess, states


def start_up(fuser: Any, kfs: list[Keyframe], al: Alignment) -> Alignment:
    """Solve the fuser's buffered keyframes with LM, then feed them to its online back end.

    `fuser` is the `geonav.nav.fuser.Fuser` (typed loosely: the fuser calls this, and a
    module imports the other one way only). LM starts from the aligned heading; unless the
    heading came with the first fix and
    while the solution's cost is not consistent (above the 99.99% chi-square bound of
    its residual dimensions), it starts again from headings 30 deg apart (the prior
    stays at the aligned one) and the lowest cost wins: a heading from two fixes, or from
    motion with a turn between them, can be far off, and LM finds the nearest minimum.

    Returns:
        The alignment with the start-up solution's initial attitude and velocity.
    """
    acfg = fuser.cfg.alignment
    rot = gtsam.Rot3(al.world_R_body)
    priors = gtsam.NonlinearFactorGraph()
    rp = acfg.roll_pitch_sigma if al.static else acfg.moving_roll_pitch_sigma
    pos_sigma = al.position_sigma_m if math.isfinite(al.position_sigma_m) else acfg.position_sigma_m
    sigmas = [rp, rp, al.yaw_sigma] + [pos_sigma] * 2 + [acfg.z_sigma_m]
    priors.add(
        gtsam.PriorFactorPose3(
            X(0),
            gtsam.Pose3(rot, al.world_t_body),
            gtsam.noiseModel.Diagonal.Sigmas(np.array(sigmas)),
        )
    )
    priors.add(
        gtsam.PriorFactorVector(
            V(0),
            al.velocity_world_mps,
            gtsam.noiseModel.Isotropic.Sigma(3, al.velocity_sigma_mps),
        )
    )
    bias0 = gtsam.imuBias.ConstantBias(np.zeros(3), al.gyro_bias_radps)
    priors.add(bias_prior_factor(B(0), fuser.noise, bias0))
    _, states = _guess(fuser, kfs, rot, al, bias0)
    graph = gtsam.NonlinearFactorGraph(priors)
    factors: list[tuple[gtsam.NonlinearFactorGraph, gtsam.NonlinearFactorGraph]] = []
    for k, kf in enumerate(kfs):
        fk = fuser.factors.keyframe(k, kf, states[k].attitude(), with_fix=True)
        alt = fuser.factors.stream_altitude(k, kf)
        kf.accepted = kf.fix >= 0
        if kf.accepted:
            fuser.last_accepted_ns = kf.t_ns
        factors.append((fk, alt))
        graph.push_back(fk)
        graph.push_back(alt)
    # The cost a consistent solution stays under: chi-square of the residual dimensions.
    dof = sum(graph.at(i).dim() for i in range(graph.size())) - 15 * len(kfs)
    consistent = 0.5 * chi2_quantile(0.9999, max(1, dof))
    best: tuple[float, float, BatchBackend] | None = None
    fixed = al.method in ("fix_yaw", "given")
    offsets = [0.0] if fixed else [math.radians(d) for d in range(0, 360, 30)]
    for offset in offsets:
        guess, _ = _guess(fuser, kfs, gtsam.Rot3.Rz(offset).compose(rot), al, bias0)
        lm = BatchBackend(fuser.cfg.batch)
        lm.add(graph, guess)
        lm.update()
        cost = graph.error(lm.estimate())
        if best is None or cost < best[0] - 1e-9:
            best = (cost, offset, lm)
        if best[0] <= consistent:
            break
    assert best is not None  # noqa: S101
    cost, offset, lm = best
    solved = lm.estimate()
    logger.info(
        "start-up: %d keyframes solved from a heading offset of %.0f deg (cost %.1f, "
        "consistent below %.1f)",
        len(kfs),
        math.degrees(offset),
        cost,
        consistent,
    )
    # The buffered keyframes are reported as solved together at start-up (all of their
    # fixes known), then fed to the online back end in order.
    for k, kf in enumerate(kfs):
        kf.state = gtsam.NavState(solved.atPose3(X(k)), solved.atVector(V(k)))
        kf.bias = solved.atConstantBias(B(k))
        kf.cov_pose = lm.marginal_covariance(X(k))
        kf.cov_vel = lm.marginal_covariance(V(k))
    kfs[-1].cov_bias = lm.marginal_covariance(B(len(kfs) - 1))  # for a restart from it
    for k, kf in enumerate(kfs):
        t_start = time.perf_counter()
        values = gtsam.Values()
        values.insert(X(k), solved.atPose3(X(k)))
        values.insert(V(k), solved.atVector(V(k)))
        values.insert(B(k), solved.atConstantBias(B(k)))
        if k in fuser.factors.e_keys:
            values.insert(E(k), solved.atVector(E(k)))
        if k in fuser.factors.w_keys:
            values.insert(W(k), solved.atVector(W(k)))
        fk = gtsam.NonlinearFactorGraph(factors[k][0])
        if k == 0:
            fk.push_back(priors)
        fuser.keep(k, kf, fk, factors[k][1])
        fk.push_back(factors[k][1])
        fuser.backend.add(fk, values, fuser.factors.stamps(k, kf.t_ns))
        fuser.backend.update()
        kf.step_ms = (time.perf_counter() - t_start) * 1e3
    return replace(
        al,
        world_R_body=solved.atPose3(X(0)).rotation().matrix(),
        velocity_world_mps=np.asarray(solved.atVector(V(0)), dtype=np.float64),
    )
