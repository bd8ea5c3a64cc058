"""Back ends behind one small interface: iSAM2, batch Levenberg-Marquardt, fixed-lag smoother.

Every back end takes new factors, initial values for new variables and their timestamps
(`Backend.add`), solves on `Backend.update`, and answers `estimate`,
`marginal_covariance` and `joint_marginal_covariance` (read from the eliminated iSAM2
each keeps). Which one:

- `FixedLagBackend` (online default): ``gtsam.IncrementalFixedLagSmoother`` keeps the
  variables of the last `FixedLagConfig.lag_s` seconds and marginalizes older ones, so
  the cost per update stays flat over an arbitrarily long flight. Timestamps are handed
  to the smoother rounded down to `FixedLagConfig.marginalize_every_s`, so old variables
  leave in batches: marginalizing every update re-eliminates the whole window each time
  (measured: 1-8 ms, growing with the lag), batching keeps an update at ~0.3 ms. A key
  stays in the window between lag_s and lag_s + marginalize_every_s. With the navigator's
  factors a batch costs tens of milliseconds whatever its size, so the batches are 5 s
  apart: one slow step in 50 frames at 10 Hz.
- `Isam2Backend`: full-history iSAM2 (online, every past state stays adjustable).
- `BatchBackend`: offline smoothing; `add` accumulates, `update` runs Levenberg-Marquardt
  over everything.

Recovery. GTSAM throws a RuntimeError, "Indeterminate linear system detected while
working near variable <key> (Symbol: x12)", when the system is rank deficient (a
variable nothing constrains) or too poorly conditioned for Cholesky. The back ends catch
it, name the key (`parse_indeterminate_key`, rendered with GTSAM's default key
formatter), and recover (factors.recovery): first by a loose prior on that key at its
current value (`RecoveryConfig`), then, if it throws again, by switching CHOLESKY to QR. An
incremental solver is left half-updated by the exception (its Bayes tree loses the
cliques it was re-eliminating; seen in gtsam 4.3), so it is rebuilt from its own factors,
linearization point and timestamps. Each recovery is logged as a warning and listed in
`recoveries`; the run goes on. Only when nothing helps is `IndeterminateSystemError`
raised.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, cast

import gtsam
import numpy as np
import numpy.typing as npt

from factors.backend_config import (  # noqa: F401  (the settings live beside, read here)
    FACTORIZATIONS,
    RELINEARIZED_SYMBOLS,
    BatchConfig,
    FixedLagConfig,
    IsamConfig,
)
from factors.recovery import Recovery, is_indeterminate, key_name, value_type

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


# -- the interface ---------------------------------------------------------------------------


class Backend(Protocol):
    """What a navigator needs from a factor-graph solver."""

    def add(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        timestamps: Mapping[int, float],
    ) -> None:
        """Queue new factors, initial values of new variables and their times [s]."""
        ...

    def update(self) -> None:
        """Solve with everything queued."""
        ...

    def estimate(self, keys: Sequence[int] | None = None) -> gtsam.Values:
        """The current estimate: of every variable, or at least of `keys`.

        A fixed-lag smoother has only the variables in its window.
        """
        ...

    def marginal_covariance(self, key: int) -> FloatArray:
        """Marginal covariance of one variable in its tangent space.

        For a Pose3: body frame, [rotation, translation].
        """
        ...

    def joint_marginal_covariance(self, keys: Sequence[int]) -> FloatArray:
        """Joint marginal covariance of `keys`, their tangent blocks in that order."""
        ...


def _isam_params(config: IsamConfig, factorization: str) -> gtsam.ISAM2Params:
    p = gtsam.ISAM2Params()
    p.setFactorization(factorization)
    th = config.relinearize_threshold
    if config.rotation_relinearize_threshold is None:
        p.setRelinearizeThreshold(th)
    else:  # per variable type (every symbol the graphs use must be there)
        m = gtsam.ISAM2ThresholdMap()
        m.insert(("x", np.array([config.rotation_relinearize_threshold] * 3 + [th] * 3)))
        for symbol, dim in RELINEARIZED_SYMBOLS.items():
            m.insert((symbol, np.full(dim, th)))
        p.setRelinearizeThreshold(m)
    p.relinearizeSkip = config.relinearize_skip
    p.findUnusedFactorSlots = True
    return p


def _check_symbols(config: IsamConfig, values: gtsam.Values) -> None:
    """Per-type relinearization thresholds cover only the known symbols: check new keys."""
    if config.rotation_relinearize_threshold is None:
        return
    for key in values.keys():
        c = chr(gtsam.Symbol(key).chr())
        kind = value_type(values, key)
        if c == "x":
            known = kind == "Pose3"
        elif c == "b":
            known = kind == "ConstantBias"
        elif c == "a":
            known = kind == "Double"
        else:
            known = (
                c in RELINEARIZED_SYMBOLS
                and kind == "Vector"
                and len(values.atVector(key)) == RELINEARIZED_SYMBOLS[c]
            )
        if not known:
            vectors = ", ".join(f"{k} ({n})" for k, n in RELINEARIZED_SYMBOLS.items() if k in "vew")
            raise ValueError(
                f"variable {key_name(key)} ({kind}): per-type relinearization thresholds know "
                f"x (Pose3), b (ConstantBias), a (Double) and the vectors {vectors}; set "
                "IsamConfig.rotation_relinearize_threshold=None for others"
            )


def _non_null(graph: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
    out = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if f is not None:
            out.push_back(f)
    return out


def _merged(new_values: gtsam.Values, current: gtsam.Values) -> gtsam.Values:
    """`current`, plus the keys of `new_values` it lacks."""
    out = gtsam.Values(new_values)
    out.insert_or_assign(current)
    return out


# -- iSAM2 -----------------------------------------------------------------------------------


class _Recovering:
    """What the back ends share: the recovery state and what it did."""

    _recovery: Recovery

    @property
    def recoveries(self) -> list[str]:
        """What was done to recover from indeterminate systems, in order."""
        return list(self._recovery.log)

    @property
    def factorization(self) -> str:
        """The factorization in use now (CHOLESKY may have been switched to QR)."""
        return self._recovery.factorization

    def _eliminated(self) -> gtsam.ISAM2:
        """The eliminated system the marginals are read from."""
        raise NotImplementedError

    def marginal_covariance(self, key: int) -> FloatArray:
        """Marginal covariance of `key` in its tangent space."""
        out: FloatArray = np.asarray(self._eliminated().marginalCovariance(key))
        return out

    def joint_marginal_covariance(self, keys: Sequence[int]) -> FloatArray:
        """Joint marginal covariance of `keys`, their tangent blocks in that order."""
        joint = self._eliminated().jointMarginalCovariance(list(keys))
        out: FloatArray = np.asarray(joint.fullMatrix())
        return out


class Isam2Backend(_Recovering):
    """Full-history iSAM2."""

    def __init__(self, config: IsamConfig | None = None) -> None:
        self.config = config or IsamConfig()
        self._recovery = Recovery(self.config.factorization, self.config.recovery)
        self._isam = gtsam.ISAM2(_isam_params(self.config, self._recovery.factorization))
        self._factors = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()

    @property
    def isam(self) -> gtsam.ISAM2:
        """The underlying solver."""
        return self._isam

    def add(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        timestamps: Mapping[int, float] | None = None,
    ) -> None:
        """Queue factors and new values (timestamps are not needed by iSAM2)."""
        _check_symbols(self.config, values)
        self._factors.push_back(factors)
        self._values.insert(values)

    def update(self) -> None:
        """One iSAM2 update with everything queued; recovers from indeterminate systems."""
        factors, values = self._factors, self._values
        self._factors, self._values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        try:
            self._isam.update(factors, values)
            return
        except RuntimeError as exc:
            if not is_indeterminate(exc):
                raise
            error = exc
        for _ in range(self.config.recovery.max_attempts):
            # The failed update already holds the new factors and values.
            graph = _non_null(self._isam.getFactorsUnsafe())
            theta = _merged(values, self._isam.getLinearizationPoint())
            prior = self._recovery.next_step(error, theta, "iSAM2")
            if prior is not None:
                graph.push_back(prior)
            self._isam = gtsam.ISAM2(_isam_params(self.config, self._recovery.factorization))
            try:
                self._isam.update(graph, theta)
                return
            except RuntimeError as exc:
                if not is_indeterminate(exc):
                    raise
                error = exc
        raise self._recovery.give_up(error, "iSAM2")

    def estimate(self, keys: Sequence[int] | None = None) -> gtsam.Values:
        """The estimate of every variable, or of `keys` only (cheaper)."""
        if keys is None:
            return self._isam.calculateEstimate()
        return self._isam.calculateEstimate(list(keys))

    def _eliminated(self) -> gtsam.ISAM2:
        return self._isam


# -- fixed lag -------------------------------------------------------------------------------


class FixedLagBackend(_Recovering):
    """gtsam.IncrementalFixedLagSmoother over the last `FixedLagConfig.lag_s` seconds."""

    def __init__(self, config: FixedLagConfig | None = None) -> None:
        self.config = config or FixedLagConfig()
        self._recovery = Recovery(self.config.isam.factorization, self.config.isam.recovery)
        self._smoother = self._new_smoother()
        self._factors = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps: dict[int, float] = {}
        self._types: dict[int, str | None] = {}
        self._updates = 0
        self._hold_until_s = -math.inf

    def hold(self, until_s: float) -> None:
        """Marginalize nothing until the newest timestamp reaches `until_s` [s]; then the lag.

        For a start whose estimate will still move by more than the linearization holds
        (biases and attitude just found): variables marginalized too early keep their
        linearization point for good. While held, the variables about to leave the window
        are stamped again with the newest time.
        """
        self._hold_until_s = float(until_s)

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        params = _isam_params(self.config.isam, self._recovery.factorization)
        return gtsam.IncrementalFixedLagSmoother(self.config.lag_s, params)

    @property
    def smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        """The underlying smoother."""
        return self._smoother

    def _quantize(self, t_s: float) -> float:
        q = self.config.marginalize_every_s
        return math.floor(t_s / q) * q if q > 0 else t_s

    def add(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        timestamps: Mapping[int, float],
    ) -> None:
        """Queue factors, new values and the time [s] of each new variable.

        Raises:
            ValueError: A new variable without a timestamp.
        """
        missing = [key_name(k) for k in values.keys() if k not in timestamps]
        if missing:
            raise ValueError(f"fixed-lag smoother needs a timestamp for {', '.join(missing)}")
        _check_symbols(self.config.isam, values)
        self._factors.push_back(factors)
        self._values.insert(values)
        self._stamps.update({int(k): self._quantize(float(t)) for k, t in timestamps.items()})
        self._types.update({int(k): value_type(values, k) for k in values.keys()})

    def update(self) -> None:
        """One smoother update; recovers from indeterminate systems."""
        factors, values, stamps = self._factors, self._values, self._stamps
        self._factors, self._values, self._stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        self._updates += 1
        if stamps and self._hold_until_s > -math.inf:
            newest = max(stamps.values())
            if newest < self._hold_until_s:
                margin = 2.0 * max(self.config.marginalize_every_s, 1.0)
                leaving = newest - self.config.lag_s + margin
                for k, t in self._smoother.timestamps().items():
                    if t < leaving and int(k) not in stamps:
                        stamps[int(k)] = newest
                for k, t in list(stamps.items()):
                    if t < leaving:
                        stamps[k] = newest
            else:
                self._hold_until_s = -math.inf
        if self._updates % 1000 == 0:  # forget the types of marginalized keys
            live = set(self._smoother.timestamps().keys()) | set(stamps)
            self._types = {k: v for k, v in self._types.items() if k in live}
        try:
            self._smoother.update(factors, values, cast(Any, stamps))
            return
        except RuntimeError as exc:
            if not is_indeterminate(exc):
                raise
            error = exc
        for _ in range(self.config.isam.recovery.max_attempts):
            # The failed update already holds the new factors, values and timestamps.
            graph = _non_null(self._smoother.getFactors())
            theta = _merged(values, self._smoother.getLinearizationPoint())
            all_stamps = {int(k): float(t) for k, t in self._smoother.timestamps().items()}
            all_stamps.update(stamps)
            prior = self._recovery.next_step(error, theta, "fixed-lag smoother")
            if prior is not None:
                graph.push_back(prior)
            self._smoother = self._new_smoother()
            try:
                self._smoother.update(graph, theta, cast(Any, all_stamps))
                return
            except RuntimeError as exc:
                if not is_indeterminate(exc):
                    raise
                error = exc
        raise self._recovery.give_up(error, "fixed-lag smoother")

    def estimate(self, keys: Sequence[int] | None = None) -> gtsam.Values:
        """The estimate of the variables in the window, or of `keys` only (cheaper)."""
        if keys is None:
            return self._smoother.calculateEstimate()
        out = gtsam.Values()
        for key in keys:
            kind = self._types.get(key)
            if kind is None:
                return self._smoother.calculateEstimate()
            value = getattr(self._smoother, "calculateEstimate" + kind)(key)
            if kind == "Vector":
                out.insert(key, np.asarray(value, dtype=np.float64))
            else:
                out.insert(key, value)
        return out

    def _eliminated(self) -> gtsam.ISAM2:
        # the smoother's own marginalCovariance reads this one; keys must be in the window
        return self._smoother.getISAM2()


# -- batch -----------------------------------------------------------------------------------


class BatchBackend(_Recovering):
    """Offline smoothing: Levenberg-Marquardt over every factor added so far."""

    def __init__(self, config: BatchConfig | None = None) -> None:
        self.config = config or BatchConfig()
        self._recovery = Recovery(self.config.factorization, self.config.recovery)
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._result = gtsam.Values()
        self._marginals: gtsam.ISAM2 | None = None
        self.iterations = 0
        """LM iterations of the last update."""

    @property
    def graph(self) -> gtsam.NonlinearFactorGraph:
        """Every factor added (and recovery priors)."""
        return self._graph

    def add(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        timestamps: Mapping[int, float] | None = None,
    ) -> None:
        """Accumulate factors and initial values (timestamps are not needed)."""
        self._graph.push_back(factors)
        self._values.insert(values)

    def _params(self) -> gtsam.LevenbergMarquardtParams:
        p = gtsam.LevenbergMarquardtParams()
        p.setMaxIterations(self.config.max_iterations)
        p.setRelativeErrorTol(self.config.relative_error_tol)
        p.setAbsoluteErrorTol(self.config.absolute_error_tol)
        p.setDiagonalDamping(self.config.diagonal_damping)
        p.setLinearSolverType(
            "MULTIFRONTAL_QR" if self._recovery.factorization == "QR" else "MULTIFRONTAL_CHOLESKY"
        )
        return p

    def update(self) -> None:
        """Optimize everything from the current values (the last result where there is one)."""
        initial = _merged(self._values, self._result)
        self._marginals = None
        error: RuntimeError | None = None
        for _ in range(self.config.recovery.max_attempts + 1):
            try:
                opt = gtsam.LevenbergMarquardtOptimizer(self._graph, initial, self._params())
                self._result = opt.optimize()
                self.iterations = opt.iterations()
                self._values = gtsam.Values()
                return
            except RuntimeError as exc:
                if not is_indeterminate(exc):
                    raise
                error = exc
                prior = self._recovery.next_step(exc, initial, "batch LM")
                if prior is not None:
                    self._graph.push_back(prior)
        raise self._recovery.give_up(error, "batch LM")

    def estimate(self, keys: Sequence[int] | None = None) -> gtsam.Values:
        """The last optimized values (all of them, whatever `keys` says)."""
        return self._result

    def _eliminated(self) -> gtsam.ISAM2:
        # Marginals at the last result: the graph is eliminated once per update, by a batch
        # iSAM2 step at the result with the configured factorization (gtsam.Marginals in
        # Python offers Cholesky only, which was seen to throw where QR does not).
        if self._marginals is None:
            self._marginals = self._eliminate()
        return self._marginals

    def _eliminate(self) -> gtsam.ISAM2:
        # LM damps every variable, so a rank-deficient graph optimizes without complaint and
        # only elimination for the marginals notices; recover here the same way. A loose
        # prior at the optimum does not move the optimum.
        error: RuntimeError | None = None
        for _ in range(self.config.recovery.max_attempts + 1):
            params = _isam_params(IsamConfig(), self._recovery.factorization)
            params.enableRelinearization = False
            isam = gtsam.ISAM2(params)
            try:
                isam.update(self._graph, self._result)
                return isam
            except RuntimeError as exc:
                if not is_indeterminate(exc):
                    raise
                error = exc
                prior = self._recovery.next_step(exc, self._result, "batch marginals")
                if prior is not None:
                    self._graph.push_back(prior)
        raise self._recovery.give_up(error, "batch marginals")
