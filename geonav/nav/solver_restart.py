"""Keeping the online smoother alive through GTSAM failures.

GTSAM can fail in the middle of a flight: an indeterminate linear system that the back
end's own recovery (a loose prior on the variable it names, then QR: `factors.recovery`)
does not cure, a key that does not exist (RuntimeError), a Bayes-tree error (IndexError),
the fixed-lag smoother's bookkeeping (ValueError). A failed update leaves the solver's
state corrupt, so it is not retried: `restarted` builds a new back end that holds only
the last solved keyframe, its pose, velocity and bias under priors at their estimates with
their marginal covariances inflated (`FuseConfig.restart_inflation`; the cross terms are
lost), and the fuser solves the failed keyframe again on it (without its fix if that
fails too). The error states of the fixes restart with it. Each failure
and what was done is a `geonav.records.SolverRecovery`.
"""

from __future__ import annotations

import logging
import re

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import B, V, X

from factors.backend import FixedLagBackend, Isam2Backend
from factors.errors import FactorsError
from factors.imu import ImuNoise, bias_prior_factor
from factors.recovery import key_name, named_key
from geonav.nav.keyframe_factors import Keyframe
from geonav.records import SolverRecovery

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

SOLVER_ERRORS: tuple[type[Exception], ...] = (RuntimeError, IndexError, ValueError, FactorsError)
"""What GTSAM (and the back ends around it) raise when a solve fails."""

_LOGGED_KEY = re.compile(r"(?:prior on|near) (\S+?)\)?$")


def restarted(
    backend: FixedLagBackend | Isam2Backend,
    k: int,
    kf: Keyframe,
    noise: ImuNoise,
    inflation: float,
    t_s: float,
) -> FixedLagBackend | Isam2Backend:
    """`backend` (new, empty) holding keyframe k alone, from its solved state.

    Args:
        backend: A new back end of the kind that failed.
        k: The last solved keyframe's index.
        kf: That keyframe (state, bias and marginals set).
        noise: The IMU's noise (its turn-on bias sigmas are the bias prior's where the
            keyframe has no bias marginal).
        inflation: Factor on the pose's, velocity's and bias's marginal covariances [-].
        t_s: The keyframe's time on the smoother's clock [s].
    """
    assert kf.state is not None and kf.bias is not None  # noqa: S101
    assert kf.cov_pose is not None and kf.cov_vel is not None  # noqa: S101

    def inflated(cov: FloatArray) -> gtsam.noiseModel.Gaussian:
        return gtsam.noiseModel.Gaussian.Covariance(inflation * 0.5 * (cov + cov.T))

    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(X(k), kf.state.pose(), inflated(kf.cov_pose)))
    vel = np.asarray(kf.state.velocity(), dtype=np.float64)
    g.add(gtsam.PriorFactorVector(V(k), vel, inflated(kf.cov_vel)))
    if kf.cov_bias is None:  # the IMU's turn-on prior
        g.add(bias_prior_factor(B(k), noise, kf.bias))
    else:
        g.add(gtsam.PriorFactorConstantBias(B(k), kf.bias, inflated(kf.cov_bias)))
    values = gtsam.Values()
    values.insert(X(k), kf.state.pose())
    values.insert(V(k), vel)
    values.insert(B(k), kf.bias)
    backend.add(g, values, {X(k): t_s, V(k): t_s, B(k): t_s})
    backend.update()
    return backend


def failure(exc: BaseException, k: int, t_ns: int, action: str) -> SolverRecovery:
    """The record of `exc` raised while solving keyframe k at `t_ns`, and what was done."""
    message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    key = getattr(exc, "key_name", "") or named_key(str(exc))
    logger.warning("keyframe %d: the solver failed (%s); %s", k, message, action)
    return SolverRecovery(int(t_ns), k, key, message[:300], action)


def backend_recoveries(log: list[str], k: int, t_ns: int) -> list[SolverRecovery]:
    """Records of the back end's own recoveries (`factors.recovery`) at keyframe k."""
    out = []
    for entry in log:
        m = _LOGGED_KEY.search(entry)
        key = m.group(1) if m else ""
        out.append(SolverRecovery(int(t_ns), k, key, "indeterminate linear system", entry))
    return out


def restart_action(k: int, drops_fix: bool) -> str:
    """What a restart from keyframe k - 1 does, in words."""
    return f"restarted from {key_name(X(k - 1))}" + (" without its fix" if drops_fix else "")
