"""Errors of an estimate against ground truth: the keys of ``metrics.json``.

Along and cross track are the axes of the true direction of travel at each time (the
ground-truth velocity, or the true body yaw when hovering); positive along = ahead, positive
cross = to the left. Yaw errors are wrapped to (-180, 180] deg. NEES is of the horizontal
position (2 degrees of freedom, expected value 2) with the estimate's own covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.records import GroundTruth

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
HOVER_SPEED_MPS = 0.5
"""Below this true speed, along/cross track follow the true body yaw instead [m/s]."""


@dataclass(frozen=True)
class TruthAt:
    """Ground truth interpolated at a set of times.

    Shape: t_ns (N,), world_xy (N, 2), yaw (N,), track_yaw (N,), valid (N,).
    """

    t_ns: I64
    world_xy: F64
    """True horizontal position [m]."""
    yaw: F64
    """True body yaw, counter-clockwise from east [rad]."""
    track_yaw: F64
    """Direction of travel (the along-track axis) [rad]."""
    valid: npt.NDArray[np.bool_]
    """Inside the ground truth's time span."""


def _quat_yaw(q_wxyz: F64) -> F64:
    w, x, y, z = q_wxyz.T
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def truth_at(gt: GroundTruth, t_ns: npt.ArrayLike) -> TruthAt:
    """Interpolate ground truth (linear in position, in unwrapped yaw) at `t_ns`."""
    t = np.asarray(t_ns, dtype=np.int64)
    tg = gt.t_ns.astype(np.float64)
    tf = t.astype(np.float64)
    xy = np.column_stack([np.interp(tf, tg, gt.world_t_body[:, i]) for i in (0, 1)])
    yaw = np.interp(tf, tg, np.unwrap(_quat_yaw(gt.world_quat_wxyz_body)))
    v = np.column_stack([np.interp(tf, tg, gt.velocity_world_mps[:, i]) for i in (0, 1)])
    track = np.where(
        np.hypot(v[:, 0], v[:, 1]) >= HOVER_SPEED_MPS, np.arctan2(v[:, 1], v[:, 0]), yaw
    )
    valid = (t >= gt.t_ns[0]) & (t <= gt.t_ns[-1]) if len(gt) else np.zeros(len(t), bool)
    return TruthAt(t, xy, wrap(yaw), wrap(track), valid)


def wrap(angle: npt.ArrayLike) -> F64:
    """Angles wrapped to (-pi, pi] [rad]."""
    a = np.asarray(angle, dtype=np.float64)
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def _rms(x: F64) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan


def error_metrics(
    truth: TruthAt,
    world_xy: npt.ArrayLike,
    yaw: npt.ArrayLike | None = None,
    cov_xy_m2: npt.ArrayLike | None = None,
    mask: npt.ArrayLike | None = None,
    prefix: str = "",
) -> dict[str, Any]:
    """RMSE east/north/along/cross/horizontal/yaw, worst error, mean NEES, over `mask`.

    Args:
        truth: Ground truth at the estimate's times.
        world_xy: (N, 2) estimated positions [m].
        yaw: (N,) estimated yaw [rad]; NaN entries (no heading) are skipped.
        cov_xy_m2: (N, 2, 2) horizontal covariance of the estimate [m^2], for NEES.
        mask: (N,) which entries count (with `truth.valid`); default all.
        prefix: Prepended to every key (``localizer_``).

    Returns:
        ``rmse_east_m``, ``rmse_north_m``, ``rmse_along_m``, ``rmse_cross_m``,
        ``rmse_horizontal_m``, ``rmse_yaw_deg``, ``max_horizontal_error_m``, ``nees_mean``
        and ``count``, each prefixed. NaN where nothing counts.
    """
    xy = np.asarray(world_xy, dtype=np.float64).reshape(-1, 2)
    use = truth.valid & np.all(np.isfinite(xy), axis=1)
    if mask is not None:
        use &= np.asarray(mask, dtype=bool)
    d = xy[use] - truth.world_xy[use]
    c, s = np.cos(truth.track_yaw[use]), np.sin(truth.track_yaw[use])
    along, cross = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    horiz = np.hypot(d[:, 0], d[:, 1])
    out: dict[str, Any] = {
        "count": int(use.sum()),
        "rmse_east_m": _rms(d[:, 0]),
        "rmse_north_m": _rms(d[:, 1]),
        "rmse_along_m": _rms(along),
        "rmse_cross_m": _rms(cross),
        "rmse_horizontal_m": _rms(horiz),
        "max_horizontal_error_m": float(horiz.max()) if len(horiz) else math.nan,
        "rmse_yaw_deg": math.nan,
        "nees_mean": math.nan,
    }
    if yaw is not None:
        y = np.asarray(yaw, dtype=np.float64)[use]
        ok = np.isfinite(y)
        out["rmse_yaw_deg"] = math.degrees(_rms(wrap(y[ok] - truth.yaw[use][ok])))
    if cov_xy_m2 is not None:
        cov = np.asarray(cov_xy_m2, dtype=np.float64).reshape(-1, 2, 2)[use]
        out["nees_mean"] = _nees_mean(d, cov)
    return {prefix + k: v for k, v in out.items()}


def _nees_mean(d: F64, cov: F64) -> float:
    z = nees_values(d, cov)
    z = z[np.isfinite(z)]
    return float(np.mean(z)) if len(z) else math.nan


def nees_values(d: F64, cov: F64) -> F64:
    """d_k^T P_k^-1 d_k of each error `d` (N, n) with its covariance `cov` (N, n, n).

    NaN where the covariance is not finite and positive definite.
    """
    d = np.asarray(d, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    out = np.full(len(cov), math.nan)
    if len(cov) == 0:
        return out
    ok = np.all(np.isfinite(cov.reshape(len(cov), -1)), axis=1)
    ok[ok] = np.linalg.det(cov[ok]) > 0
    if ok.any():
        sol = np.linalg.solve(cov[ok], d[ok][:, :, None])[:, :, 0]
        out[ok] = np.sum(d[ok] * sol, axis=1)
    return out


def effective_sample_size(x: npt.ArrayLike) -> float:
    """How many independent samples the mean of a correlated series is worth.

    N / (1 + 2 sum_k rho_k), the autocorrelations summed by Geyer's initial positive
    sequence (pairs rho_2m + rho_2m+1 while they stay positive), as for Markov chain
    Monte Carlo output; clipped to [1, N]. The NEES of a filter's estimate along one
    flight is such a series: the error at one frame is mostly the error at the last, so
    its time average varies far more from flight to flight than N independent
    chi-square values would. NaN entries are dropped.
    """
    v = np.asarray(x, dtype=np.float64)
    v = v[np.isfinite(v)]
    n = len(v)
    if n < 4:
        return float(n)
    c = v - v.mean()
    var = float(np.mean(c * c))
    if var <= 0:
        return float(n)
    spectrum = np.fft.rfft(c, 2 * n)
    acov = np.fft.irfft(spectrum * np.conj(spectrum))[:n] / n
    rho = acov / var
    total = -1.0  # rho_0 counted once: 1 + 2 sum_{k>=1} = -1 + 2 sum_{k>=0}
    for m in range(0, n // 2):
        pair = rho[2 * m] + rho[2 * m + 1]
        if pair <= 0:
            break
        total += 2.0 * pair
    return float(min(n, max(1.0, n / max(total, 1e-12))))


def chi2_band_95(dof: int, n: float) -> tuple[float, float]:
    """The 95% band of the mean of `n` independent chi-square(dof) NEES values.

    The 2.5% and 97.5% quantiles of chi-square(n * dof) / n, by the Wilson-Hilferty cube
    root approximation (within 1% of the exact quantiles from n * dof = 10 up, 8% at 4;
    at large n the normal band dof +- 1.96 sqrt(2 dof / n)). `n` may be fractional (an effective
    sample size, `effective_sample_size`).
    """
    if not n >= 1:
        return math.nan, math.nan
    k = dof * float(n)
    q = []
    for z in (-1.959964, 1.959964):
        q.append(k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3 / n)
    return max(0.0, q[0]), q[1]


def timing_metrics(per_frame_ms: npt.ArrayLike) -> dict[str, float]:
    """``per_frame_ms_median`` and ``per_frame_ms_p95``."""
    ms = np.asarray(per_frame_ms, dtype=np.float64)
    ms = ms[np.isfinite(ms)]
    if not len(ms):
        return {"per_frame_ms_median": math.nan, "per_frame_ms_p95": math.nan}
    return {
        "per_frame_ms_median": float(np.median(ms)),
        "per_frame_ms_p95": float(np.percentile(ms, 95)),
    }


def json_safe(obj: Any) -> Any:
    """NaN and infinities -> None, numpy scalars -> Python, recursively (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    return obj
