"""The start-up solution: the buffered keyframes solved together, tried until consistent.

A log may start however its operator started it: shaken by hand, the IMU mounted any way
up, with a gyro bias of 0.1 rad/s (3 rad of attitude in 30 s) that nobody measured. Solved
once from zero bias, such a buffer lands LM in a wrong minimum. So the buffer is solved
again as it grows (`StartupSearch.due`: its span up by a fraction, at least
`AlignmentConfig.retry_min_s`), each time from the previous solution extended by the IMU's
prediction with the bias it found. Roll, pitch and the gyro bias become known from gravity
and the fixes within seconds, long before the heading; each solve starts near them and
stays in their basin.

Until `geonav.nav.startup.align` gives a heading, the solves carry a yaw prior that only
fixes the gauge. Then each try solves from the solution's own heading and from the aligned
one under the aligned prior and, while the cost is above the chi-square bound of its
residual dimensions, from headings 30 deg apart (the heading and the gyro bias searched
jointly: each start re-solves the bias); the lowest cost wins. A solution is taken only
when it is consistent; otherwise buffering goes on and it is tried again with more data.
At the end of the log, or after `AlignmentConfig.max_startup_s`, the best solution is taken
and reported as inconsistent (`geonav.records.Alignment.consistent`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, E, V, W, X

from factors.backend import BatchBackend
from factors.imu import ImuNoise, bias_prior_noise
from factors.kernel_pose import chi2_quantile
from geonav.nav.config import AlignmentConfig
from geonav.nav.keyframe_factors import Keyframe
from geonav.records import Alignment

logger = logging.getLogger(__name__)

FREE_YAW_SIGMA = 10.0
"""Sigma of the yaw prior before a heading is known: the gauge only [rad]."""
HEADING_STEP_DEG = 30
"""Spacing of the headings tried while the cost is inconsistent [deg]."""
CONSISTENT_P = 0.9999
"""A solution is consistent while its cost is below this chi-square quantile [-]."""


@dataclass(slots=True)
class Solution:
    """One start-up solve of the buffered keyframes."""

    values: gtsam.Values
    lm: BatchBackend
    cost: float
    """The graph's cost at the solution (half the sum of squared whitened residuals)."""
    bound: float
    """The cost a consistent solution stays under."""
    n: int
    """Keyframes solved."""

    @property
    def consistent(self) -> bool:
        """Is the cost below the chi-square bound?"""
        return self.cost <= self.bound


def start_bias_noise(noise: ImuNoise, acfg: AlignmentConfig, static: bool) -> Any:
    """The initial bias prior's noise: the IMU's turn-on sigmas; the gyro's wide unless static.

    A static start measured the gyro bias (the mean rate at rest); a moving one did not, and
    an unmeasured turn-on gyro bias ten times the prior turns the attitude away for good.
    The accelerometer's stays the IMU's (wider, measured: worse dead reckoning on the demo
    flight's blackout, no better on the hand-held starts; `docs/results.md` 11).
    """
    base = bias_prior_noise(noise).sigmas()
    floor = [0.0] * 3 + [0.0 if static else acfg.gyro_bias_sigma_radps] * 3
    return gtsam.noiseModel.Diagonal.Sigmas(np.maximum(base, np.asarray(floor)))


def rotated(values: gtsam.Values, n: int, yaw_rad: float) -> gtsam.Values:
    """`values` of n keyframes turned by `yaw_rad` about the world z through the first's position.

    Attitudes, velocities and positions turn; biases (IMU frame) and error states stay.
    """
    rz = gtsam.Rot3.Rz(yaw_rad)
    p0 = values.atPose3(X(0)).translation()
    out = gtsam.Values(values)
    for k in range(n):
        pose = values.atPose3(X(k))
        t = p0 + rz.rotate(pose.translation() - p0)
        out.update(X(k), gtsam.Pose3(rz.compose(pose.rotation()), t))
        out.update(V(k), rz.rotate(values.atVector(V(k))))
    return out


def yaw_of(values: gtsam.Values) -> float:
    """The first keyframe's yaw in `values` [rad]."""
    return float(values.atPose3(X(0)).rotation().yaw())


class StartupSearch:
    """The start-up solves of one fuser's buffer (`geonav.nav.fuser.Fuser`, typed loosely)."""

    def __init__(self, fuser: Any) -> None:
        self.fuser = fuser
        self.factors: list[tuple[gtsam.NonlinearFactorGraph, gtsam.NonlinearFactorGraph]] = []
        """Each buffered keyframe's factors and stream altitude, built once."""
        self.last: Solution | None = None
        self.tried_s: float | None = None  # the buffer's span at the last try [s]
        self.tries = 0

    def due(self, kfs: list[Keyframe], force: bool, aligned: bool) -> bool:
        """Is the buffer worth solving again?

        With a heading: `AlignmentConfig.retry_min_s` after the last try; before it, once
        the span has grown by `AlignmentConfig.retry_fraction` too.
        """
        span = (kfs[-1].t_ns - kfs[0].t_ns) * 1e-9
        if force or self.tried_s is None:
            return True
        acfg = self.fuser.cfg.alignment
        grown = 0.0 if aligned else acfg.retry_fraction * self.tried_s
        return span >= self.tried_s + max(acfg.retry_min_s, grown) - 1e-6

    def priors(self, al: Alignment) -> gtsam.NonlinearFactorGraph:
        """The first keyframe's pose, velocity and bias priors from `al`."""
        fuser, acfg = self.fuser, self.fuser.cfg.alignment
        rp = acfg.roll_pitch_sigma if al.static else acfg.moving_roll_pitch_sigma
        pos_sigma = (
            al.position_sigma_m if math.isfinite(al.position_sigma_m) else acfg.position_sigma_m
        )
        sigmas = [rp, rp, al.yaw_sigma] + [pos_sigma] * 2 + [acfg.z_sigma_m]
        g = gtsam.NonlinearFactorGraph()
        g.add(
            gtsam.PriorFactorPose3(
                X(0),
                gtsam.Pose3(gtsam.Rot3(al.world_R_body), al.world_t_body),
                gtsam.noiseModel.Diagonal.Sigmas(np.array(sigmas)),
            )
        )
        g.add(
            gtsam.PriorFactorVector(
                V(0),
                al.velocity_world_mps,
                gtsam.noiseModel.Isotropic.Sigma(3, al.velocity_sigma_mps),
            )
        )
        bias0 = gtsam.imuBias.ConstantBias(np.zeros(3), al.gyro_bias_radps)
        noise = start_bias_noise(fuser.noise, acfg, al.static)
        g.add(gtsam.PriorFactorConstantBias(B(0), bias0, noise))
        return g

    def guess(self, kfs: list[Keyframe], al: Alignment) -> gtsam.Values:
        """The last solution, extended to every buffered keyframe by the IMU's prediction.

        Without one: the prediction from `al` with its gyro bias.
        """
        if self.last is None:
            start = 0
            bias = gtsam.imuBias.ConstantBias(np.zeros(3), al.gyro_bias_radps)
            state = gtsam.NavState(
                gtsam.Pose3(gtsam.Rot3(al.world_R_body), al.world_t_body), al.velocity_world_mps
            )
            values = gtsam.Values()
        else:
            start, values = self.last.n, gtsam.Values(self.last.values)
            bias = values.atConstantBias(B(start - 1))
            state = gtsam.NavState(values.atPose3(X(start - 1)), values.atVector(V(start - 1)))
        for k in range(start, len(kfs)):
            kf = kfs[k]
            if kf.pim is not None:
                state = kf.pim.predict(state, bias)
            values.insert(X(k), state.pose())
            values.insert(V(k), state.velocity())
            values.insert(B(k), bias)
        return values

    def yaw_sigma(self, sol: Solution) -> float:
        """The world yaw's standard deviation at the last keyframe of `sol` [rad]."""
        k = sol.n - 1
        rot = sol.values.atPose3(X(k)).rotation().matrix()
        cov = rot @ sol.lm.marginal_covariance(X(k))[0:3, 0:3] @ rot.T
        return math.sqrt(max(0.0, float(cov[2, 2])))

    def _graph(self, kfs: list[Keyframe], guess: gtsam.Values) -> gtsam.NonlinearFactorGraph:
        """Every buffered keyframe's factors (built once each), without the priors.

        Adds the new keyframes' error states to `guess`.
        """
        fuser = self.fuser
        for k in range(len(self.factors), len(kfs)):
            kf = kfs[k]
            ref = guess.atPose3(X(k)).rotation()
            fk = fuser.factors.keyframe(k, kf, ref, with_fix=True)
            self.factors.append((fk, fuser.factors.stream_altitude(k, kf)))
        for k in range(len(kfs)):  # the new keyframes' error states, at zero
            for symbol, keys in ((E, fuser.factors.e_keys), (W, fuser.factors.w_keys)):
                if k in keys and not guess.exists(symbol(k)):
                    guess.insert(symbol(k), np.zeros(2))
        g = gtsam.NonlinearFactorGraph()
        for fk, alt in self.factors[: len(kfs)]:
            g.push_back(fk)
            g.push_back(alt)
        return g

    def solve(self, kfs: list[Keyframe], al: Alignment, aligned: bool) -> Solution:
        """Solve the buffer under `al`'s priors (the gauge's alone unless `aligned`).

        Aligned: from the last solution's heading and the aligned one, then, while the cost
        is inconsistent, from headings `HEADING_STEP_DEG` apart; the lowest cost is kept.
        """
        self.tries += 1
        self.tried_s = (kfs[-1].t_ns - kfs[0].t_ns) * 1e-9
        if not aligned:
            al = replace(al, yaw_sigma=FREE_YAW_SIGMA)
        guess = self.guess(kfs, al)
        graph = self._graph(kfs, guess)
        graph.push_back(self.priors(al))
        # The cost a consistent solution stays under: chi-square of the residual dimensions.
        dof = sum(graph.at(i).dim() for i in range(graph.size())) - 15 * len(kfs)
        dof -= 2 * sum(1 for k in range(len(kfs)) if k in self.fuser.factors.e_keys)
        dof -= 2 * sum(1 for k in range(len(kfs)) if k in self.fuser.factors.w_keys)
        bound = 0.5 * chi2_quantile(CONSISTENT_P, max(1, dof))
        own = yaw_of(guess)
        starts = [0.0]
        if aligned:
            aligned_yaw = math.atan2(al.world_R_body[1, 0], al.world_R_body[0, 0])
            turn = math.remainder(aligned_yaw - own, math.tau)
            if abs(turn) > math.radians(1.0):
                starts.append(turn)
        best: Solution | None = None
        tried: list[float] = []
        queue = list(starts)
        while queue:
            turn = queue.pop(0)
            tried.append(turn)
            lm = BatchBackend(self.fuser.cfg.batch)
            lm.add(graph, rotated(guess, len(kfs), turn) if turn else guess)
            lm.update()
            est = lm.estimate()
            cost = graph.error(est)
            if best is None or cost < best.cost - 1e-9:
                best = Solution(est, lm, cost, bound, len(kfs))
            if best.consistent:
                break
            if aligned and not queue and len(tried) == len(starts):
                base = own + starts[-1]
                queue = [
                    math.remainder(base - own + math.radians(d), math.tau)
                    for d in range(HEADING_STEP_DEG, 360, HEADING_STEP_DEG)
                ]
        assert best is not None  # noqa: S101
        self.last = best
        logger.log(
            logging.INFO if aligned else logging.DEBUG,
            "start-up try %d: %d keyframes over %.1f s, cost %.1f (consistent below %.1f), "
            "%d iterations%s",
            self.tries,
            len(kfs),
            self.tried_s,
            best.cost,
            best.bound,
            best.lm.iterations,
            f", {len(tried)} headings tried" if aligned else " before the heading",
        )
        return best
