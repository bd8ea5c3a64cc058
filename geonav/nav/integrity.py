"""Fix integrity: which localizer fixes the navigator may believe, and what it knows.

A fix is only as good as the agreement behind it. A wrong fix, or a run of biased ones,
that the graph takes captures the prediction; the next window is centred on it and the
gate then compares fixes with a prediction that already believes them. So the navigator
takes a fix only when other fixes agree with it, in two ways:

- **Kinematic consensus** (start-up, no prediction yet; `kinematic_consensus`): at least
  `IntegrityConfig.consensus_fixes` fixes within `consensus_window_s`, spread over at
  least `consensus_span_s`, lie on one path of bounded speed (a quadratic in time per
  axis, within the fixes' covariance and `kinematic_sigma_m`). The start-up batch then
  checks them against the IMU's motion (`startup_consistent`).
- **Innovation agreement** (once running; `Innovations`): the innovation of a fix (fix
  minus the IMU prediction) must agree with that of another recent fix, within their
  covariances and the prediction's growth between them. The prediction's error is common
  to both, so two fixes agree whatever it is; scattered wrong fixes do not. While
  tracking one neighbour within `agree_window_s` suffices; after `coast_after_s`
  without a used fix, once the prediction's 3-sigma reach exceeds the fine window (the
  gate no longer tells a wrong fix from a right one), it takes a consensus as at
  start-up (re-localisation).

The chi-square gate against the prediction (`geonav.nav.fuser`) still applies on top.

Each frame's status (`geonav.nav.nav_frame.STATUSES`) says what the navigator knew at its
time: ``searching`` before a consistent start-up, ``tracking`` with a fix used within
`coast_after_s`, ``coasting`` on the IMU alone while the search still covers the
prediction's 3-sigma reach, ``lost`` beyond it.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from factors.kernel_pose import chi2_quantile

FloatArray = npt.NDArray[np.float64]

MAX_CANDIDATES = 24
"""Most recent fixes a consensus is searched among (the search is cubic in it)."""


@dataclass(frozen=True, slots=True)
class IntegrityConfig:
    """Settings of the fix integrity checks and of the frame status."""

    consensus_fixes: int = 5
    """Start-up and re-localisation: this many fixes must agree [-]."""
    consensus_span_s: float = 1.0
    """... spread over at least this long [s] ..."""
    consensus_window_s: float = 4.0
    """... among the fixes of the last this long [s]."""
    consensus_probability: float = 0.999
    """Chi-square probability of an agreeing fix's residual (2 dof) [-]."""
    kinematic_sigma_m: float = 0.5
    """Start-up: how far the true path may stray from a quadratic in time over the
    consensus window, per axis [m] (added to the fixes' covariance)."""
    max_accel_mps2: float = 8.0
    """Start-up: the consensus path's horizontal acceleration stays below this [m/s^2]."""
    agree_window_s: float = 3.0
    """While tracking: a fix must agree with another fix of the last this long [s]."""
    coast_after_s: float = 2.0
    """No fix used for this long: the status is coasting (or lost), and a fix needs a
    consensus again (re-localisation) [s]."""
    startup_probability: float = 0.9999
    """Start-up: each fix of the solution must be within this chi-square probability of
    its solved position, or the start-up is refused and the search goes on [-]."""

    def __post_init__(self) -> None:
        if self.consensus_fixes < 2:
            raise ValueError(f"consensus_fixes must be >= 2, got {self.consensus_fixes}")
        for name in (
            "consensus_window_s",
            "agree_window_s",
            "coast_after_s",
            "kinematic_sigma_m",
            "max_accel_mps2",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if not (math.isfinite(self.consensus_span_s) and self.consensus_span_s >= 0):
            raise ValueError(f"consensus_span_s must be >= 0, got {self.consensus_span_s!r}")
        for name in ("consensus_probability", "startup_probability"):
            v = getattr(self, name)
            if not 0 < v < 1:
                raise ValueError(f"{name} must be in (0, 1), got {v!r}")


def _d2(r: FloatArray, cov: FloatArray) -> FloatArray:
    """Squared Mahalanobis distances of residuals (N, 2) under covariances (N, 2, 2)."""
    return np.einsum("ni,ni->n", r, np.linalg.solve(cov, r[..., None])[..., 0])


def kinematic_consensus(
    t_s: npt.ArrayLike,
    world_xy: npt.ArrayLike,
    cov_xy_m2: npt.ArrayLike,
    cfg: IntegrityConfig,
    max_speed_mps: float,
) -> npt.NDArray[np.intp] | None:
    """The largest set of fixes, the newest among them, that lie on one smooth path.

    Every triple with the newest fix defines a quadratic in time per axis; a fix agrees
    with it when its residual is within the chi-square bound of its covariance plus
    `kinematic_sigma_m`. The triple with the most agreeing fixes wins; the quadratic is
    then refitted to them (weighted) and the agreement checked again.

    Args:
        t_s: Fix times, increasing [s].
        world_xy: Fix positions (N, 2) [m].
        cov_xy_m2: Their covariances (N, 2, 2) [m^2].
        cfg: `consensus_fixes`, `consensus_span_s`, `consensus_probability` and
            `kinematic_sigma_m` are used.
        max_speed_mps: The path's speed must stay below this [m/s].

    Returns:
        Indices of the agreeing fixes (increasing), or None: no consensus.
    """
    t = np.asarray(t_s, dtype=np.float64)
    xy = np.asarray(world_xy, dtype=np.float64).reshape(-1, 2)
    n = len(t)
    if n < cfg.consensus_fixes or t[-1] - t[0] < cfg.consensus_span_s:
        return None
    cov = np.asarray(cov_xy_m2, dtype=np.float64).reshape(-1, 2, 2) + (
        cfg.kinematic_sigma_m**2 * np.eye(2)
    )
    bound = chi2_quantile(cfg.consensus_probability, 2)
    tc = t - t[-1]
    design = np.column_stack([np.ones(n), tc, 0.5 * tc * tc])
    best: npt.NDArray[np.intp] | None = None
    for i, j in itertools.combinations(range(n - 1), 2):
        rows = [i, j, n - 1]
        a = design[rows]
        if abs(np.linalg.det(a)) < 1e-9:
            continue
        # (3, 2): position, velocity, acceleration at the newest fix
        coef = np.asarray(np.linalg.solve(a, xy[rows]), dtype=np.float64)
        if not _plausible(coef, max_speed_mps, cfg.max_accel_mps2):
            continue
        inl = np.flatnonzero(_d2(xy - design @ coef, cov) <= bound)
        if best is None or len(inl) > len(best):
            best = inl
    if best is None or len(best) < cfg.consensus_fixes:
        return None
    # refit on the agreeing fixes (each axis weighted by its variance) and check again
    w = 1.0 / np.maximum(np.einsum("nii->n", cov[best]) * 0.5, 1e-12)
    fit, *_ = np.linalg.lstsq(design[best] * np.sqrt(w)[:, None], xy[best] * np.sqrt(w)[:, None])
    coef = np.asarray(fit, dtype=np.float64)
    inl = np.flatnonzero(_d2(xy - design @ coef, cov) <= bound)
    if (
        len(inl) < cfg.consensus_fixes
        or n - 1 not in inl
        or t[inl[-1]] - t[inl[0]] < cfg.consensus_span_s
        or not _plausible(coef, max_speed_mps, cfg.max_accel_mps2)
    ):
        return None
    return inl


def _plausible(coef: FloatArray, max_speed_mps: float, max_accel_mps2: float) -> bool:
    """A quadratic path (position, velocity, acceleration at the newest fix) a vehicle flies."""
    return float(np.hypot(*coef[1])) <= max_speed_mps and float(np.hypot(*coef[2])) <= (
        max_accel_mps2
    )


@dataclass(slots=True)
class Innovation:
    """One fix's innovation: the fix minus the IMU prediction at its time."""

    t_ns: int
    """Fix time [ns]."""
    r_xy_m: FloatArray
    """Innovation (2,) [m], shifted by the corrections since (`Innovations.shift`)."""
    cov_fix_m2: FloatArray
    """The fix's covariance (2, 2) as the graph takes it [m^2]."""
    cov_pred_m2: FloatArray
    """The prediction's covariance (2, 2) at its time [m^2]."""


class Innovations:
    """The recent fixes' innovations, kept in the frame of the newest prediction.

    A correction of the state by d (the estimate minus its prediction) moves every later
    prediction by about d, so every kept innovation is shifted by -d (`shift`): an
    innovation then compares its fix with the current estimate of the path.
    """

    def __init__(self, cfg: IntegrityConfig) -> None:
        self.cfg = cfg
        self._items: deque[Innovation] = deque()

    def __len__(self) -> int:
        return len(self._items)

    def add(self, item: Innovation) -> None:
        """Keep a fix's innovation (times increasing)."""
        self._items.append(item)

    def shift(self, correction_xy_m: npt.ArrayLike) -> None:
        """The state was corrected by this (estimate minus prediction) [m]."""
        d = np.asarray(correction_xy_m, dtype=np.float64)[:2]
        if not np.all(np.isfinite(d)):
            return
        for it in self._items:
            it.r_xy_m = it.r_xy_m - d

    def drop_before(self, t_ns: int) -> None:
        """Forget the innovations older than `t_ns`."""
        while self._items and self._items[0].t_ns < t_ns:
            self._items.popleft()

    def clear(self) -> None:
        """Forget every innovation."""
        self._items.clear()

    def agreeing(self, new: Innovation, window_s: float) -> list[Innovation]:
        """The kept innovations of the last `window_s` before `new` that agree with it.

        Two innovations agree when their difference is within the chi-square bound
        (`consensus_probability`, 2 dof) of the two fixes' covariances plus the growth of
        the prediction's covariance between them.
        """
        lo = new.t_ns - round(window_s * 1e9)
        items = [it for it in self._items if lo <= it.t_ns < new.t_ns]
        if not items:
            return []
        bound = chi2_quantile(self.cfg.consensus_probability, 2)
        r = new.r_xy_m - np.array([it.r_xy_m for it in items])
        cov_fix = np.array([it.cov_fix_m2 for it in items])
        cov_pred = np.array([it.cov_pred_m2 for it in items])
        cov = new.cov_fix_m2 + cov_fix + _psd_part(new.cov_pred_m2 - cov_pred)
        ok = _d2(r, cov) <= bound
        return [it for it, k in zip(items, ok, strict=True) if k]

    def consensus(self, new: Innovation) -> bool:
        """Re-localisation: do enough recent fixes agree with `new` (and span long enough)?"""
        cfg = self.cfg
        agree = self.agreeing(new, cfg.consensus_window_s)
        if len(agree) + 1 < cfg.consensus_fixes:
            return False
        return (new.t_ns - agree[0].t_ns) * 1e-9 >= cfg.consensus_span_s


def _psd_part(m: FloatArray) -> FloatArray:
    """The positive semi-definite part of a symmetric matrix, or of each of a stack (..., n, n)."""
    w, v = np.linalg.eigh(0.5 * (m + np.swapaxes(m, -1, -2)))
    return (v * np.maximum(w, 0.0)[..., None, :]) @ np.swapaxes(v, -1, -2)


def startup_consistent(
    fix_xy_m: npt.ArrayLike,
    fix_cov_m2: npt.ArrayLike,
    solved_xy_m: npt.ArrayLike,
    probability: float,
) -> bool:
    """Does every start-up fix lie within the chi-square bound of its solved position?

    The start-up batch's robust loss can hide a fix it does not believe; this checks the
    solution against each fix's covariance without it.
    """
    f = np.asarray(fix_xy_m, dtype=np.float64).reshape(-1, 2)
    if not len(f):
        return False
    c = np.asarray(fix_cov_m2, dtype=np.float64).reshape(-1, 2, 2)
    x = np.asarray(solved_xy_m, dtype=np.float64).reshape(-1, 2)
    return bool(np.all(_d2(f - x, c) <= chi2_quantile(probability, 2)))


def reach_m(cov_xy_m2: npt.ArrayLike) -> float:
    """3-sigma reach of a horizontal covariance: 3 times the sqrt of its largest eigenvalue."""
    c = np.asarray(cov_xy_m2, dtype=np.float64)[:2, :2]
    return 3.0 * math.sqrt(max(0.0, float(np.linalg.eigvalsh(0.5 * (c + c.T))[-1])))
