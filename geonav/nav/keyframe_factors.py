"""The factors of one keyframe: IMU, fix (with its error states), heading and altitude.

`KeyframeFactors` builds what `geonav.nav.fuser.Fuser` adds to the graph for keyframe k:
the CombinedImuFactor from k - 1; the fix as a `factors.KernelPoseFactor` (built-in
factors) or, for fixes whose error correlates with the previous one's, as
z = t_xy + e_k (+ w_k) + white with the error states e (and the view state w) chained by
`factors.fix_error`; the heading, coupled to the altitude where the fix table says so;
a fix's z; and the altitude stream's factor (white online; offline with the source's
offset state A(k) when it declares a drift). `AltitudeBuffer` holds the altitude samples
as they arrive.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import A, B, E, V, W, X

from factors.altitude import (
    altitude_factor,
    altitude_offset_factor,
    offset_prior,
    offset_walk_factor,
)
from factors.fix_error import error_chain, error_prior, fix_with_error
from factors.imu import combined_imu_factor
from factors.kernel_pose import KernelPoseFactor, heading_with_altitude
from factors.noise_models import robust as robust_noise
from factors.odometry import planar_odometry_factor
from factors.tilted_fix import up_factor
from geonav.nav.config import FuseConfig

if TYPE_CHECKING:  # cv2: not on the fuser's path
    from geonav.nav.visual_odometry import Odometry

FloatArray = npt.NDArray[np.float64]

LOOSE_ODOMETRY_YAW_RAD = 1.0
"""Sigma of the change of heading in a visual odometry factor (not measured) [rad]."""
FIX_WHITE_MIN = 0.02
"""Least white part of a fix's covariance beside its error states (keeps the fix factor
regular when the states carry nearly all of it) [-]."""


@dataclass
class Keyframe:
    """One keyframe's inputs and, once solved, its state."""

    t_ns: int
    """Keyframe time [ns]."""
    fix: int
    """Its fix's row in the fix table, or -1."""
    pim: gtsam.PreintegratedCombinedMeasurements | None
    """The IMU from the previous keyframe (None for the first)."""
    state: gtsam.NavState | None = None
    """Pose and velocity (world), once solved."""
    bias: gtsam.imuBias.ConstantBias | None = None
    """IMU bias, once solved."""
    cov_pose: FloatArray | None = None
    """Marginal covariance of the pose (6, 6), GTSAM's tangent space (rotation first)."""
    cov_vel: FloatArray | None = None
    """Marginal covariance of the velocity (3, 3) [m^2/s^2]."""
    cov_bias: FloatArray | None = None
    """Marginal covariance of the bias (6, 6): accelerometer [m^2/s^4], gyro [rad^2/s^2]."""
    accepted: bool = False
    """The fix became a factor (passed the gate, or was taken at start-up)."""
    gate_d2: float = math.nan
    """Squared Mahalanobis distance of the fix to the prediction (NaN: not gated)."""
    step_ms: float = math.nan
    """Wall time of the update that solved it [ms]."""
    recovery: str = ""
    """What was done about a GTSAM failure while solving it (`SolverRecovery.action`)."""
    odometry: Odometry | None = None
    """Its motion from keyframe k - 1 (visual odometry), or None."""


class AltitudeBuffer:
    """Altitude samples (world z of the body) as they arrive, in time order."""

    def __init__(self) -> None:
        self._t: list[int] = []
        self._z: list[float] = []

    def append(self, t_ns: int, altitude_m: float) -> None:
        """Add a sample, later than the newest one.

        Raises:
            ValueError: The time does not increase.
        """
        if self._t and t_ns <= self._t[-1]:
            raise ValueError(f"altitude t_ns must increase: {t_ns} after {self._t[-1]}")
        self._t.append(int(t_ns))
        self._z.append(float(altitude_m))

    def __len__(self) -> int:
        return len(self._t)

    @property
    def t1_ns(self) -> int | None:
        """Time of the newest sample [ns]; None before the first."""
        return self._t[-1] if self._t else None

    def mean(self, lo_ns: int, hi_ns: int, closed_left: bool = False) -> tuple[float | None, int]:
        """The mean and count of the samples in (lo_ns, hi_ns] ([lo_ns, hi_ns])."""
        lo = (bisect.bisect_left if closed_left else bisect.bisect_right)(self._t, lo_ns)
        hi = bisect.bisect_right(self._t, hi_ns)
        if hi <= lo:
            return None, 0
        return float(np.mean(self._z[lo:hi])), hi - lo

    def drop_before(self, t_ns: int) -> None:
        """Forget the samples before `t_ns`."""
        k = bisect.bisect_left(self._t, t_ns)
        if k > 0:
            del self._t[:k], self._z[:k]


class KeyframeFactors:
    """Builds each keyframe's factors; holds the fix error states' bookkeeping.

    Args:
        cfg: The fuser's settings.
        fixes: The fix table (`geonav.nav.fix_table.GrowingFixes`), by row.
        altitude: The altitude stream, or None.
        offset: Carry the altitude source's offset as a state (offline, declared drift).
    """

    def __init__(
        self, cfg: FuseConfig, fixes: Any, altitude: AltitudeBuffer | None, offset: bool
    ) -> None:
        self.cfg = cfg
        self.fixes = fixes
        self.altitude = altitude
        self.offset = offset
        self.t0_ns = 0
        """Time of the first keyframe, the smoother's time origin [ns]."""
        self.z_ref_m: float | None = None
        """The start's world z [m], where an unobserved z is loosely held."""
        # fix error states (`factors.fix_error`): the newest (keyframe, t_ns), all keys
        self._e_prev: tuple[int, int] | None = None
        self.e_keys: set[int] = set()
        self._w_prev: tuple[int, int] | None = None  # the view error states, the same
        self.w_keys: set[int] = set()

    def _mean(self, lo_ns: int, hi_ns: int, closed_left: bool = False) -> tuple[float | None, int]:
        if self.altitude is None:
            return None, 0
        return self.altitude.mean(lo_ns, hi_ns, closed_left)

    def forget_before(self, k: int) -> None:
        """Online: forget the error states of keyframes before k (out of the window)."""
        self.e_keys = {j for j in self.e_keys if j >= k}
        self.w_keys = {j for j in self.w_keys if j >= k}

    def restart_chains(self) -> None:
        """The online smoother restarted: the next fix's error states start afresh."""
        self._e_prev = None
        self._w_prev = None

    def fix_factor(self, i: int) -> KernelPoseFactor:
        """Fix row i as a kernel pose factor, under the fixes' robust loss."""
        f = self.fixes
        loss = self.cfg.fix_loss
        yaw = float(f.yaw_rad[i])
        if math.isfinite(yaw):
            cov = np.zeros((3, 3))
            cov[0:2, 0:2] = f.cov_xy(i)
            cov[2, 2] = float(f.std_yaw_rad[i]) ** 2
            return KernelPoseFactor(
                float(f.x_m[i]), float(f.y_m[i]), yaw, cov, loss, self.cfg.fix_loss_k
            )
        return KernelPoseFactor(
            float(f.x_m[i]), float(f.y_m[i]), None, f.cov_xy(i), loss, self.cfg.fix_loss_k
        )

    def altitude_at(self, t_ns: int) -> float | None:
        """The mean altitude sample within +-half `altitude_window_s` of `t_ns`, or None."""
        half = round(self.cfg.altitude_window_s * 0.5e9)
        mean, _ = self._mean(t_ns - half, t_ns + half, closed_left=True)
        return mean

    def offset_factors(self, k: int, kf: Keyframe) -> gtsam.NonlinearFactorGraph:
        """Offline: keyframe k's altitude as z + A(k), and A(k)'s prior or random walk."""
        cfg, g = self.cfg, gtsam.NonlinearFactorGraph()
        if kf.pim is None:  # the first keyframe: the samples up to it
            g.add(offset_prior(A(k), cfg.altitude_offset_sigma_m))
            lo_ns = kf.t_ns - round(cfg.altitude_window_s * 0.5e9)
            mean, n = self._mean(lo_ns, kf.t_ns, closed_left=True)
        else:  # each sample once: those since the previous keyframe
            dt_s = float(kf.pim.deltaTij())
            g.add(offset_walk_factor(A(k - 1), A(k), dt_s, cfg.altitude_drift_m_per_sqrt_s))
            mean, n = self._mean(kf.t_ns - round(dt_s * 1e9), kf.t_ns)
        if mean is not None:
            sigma = cfg.altitude_noise_m / math.sqrt(n)
            g.add(altitude_offset_factor(X(k), A(k), mean, sigma))
        return g

    def keyframe(
        self, k: int, kf: Keyframe, ref: gtsam.Rot3, with_fix: bool
    ) -> gtsam.NonlinearFactorGraph:
        """Keyframe k's IMU factor and odometry from k - 1; with `with_fix`, its fix's factors."""
        g = gtsam.NonlinearFactorGraph()
        if kf.pim is not None:
            g.add(combined_imu_factor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), kf.pim))
        odometry = self.odometry_factor(k, kf)
        if odometry is not None:
            g.add(odometry)
        if kf.fix >= 0 and with_fix:
            fix = self.fix_factor(kf.fix)
            parts = fix.built_in(X(k), ref)
            rho = self._rho_prev(kf.fix)
            levelled = self.world_R_levelled(
                kf.fix
            )  # a camera fixed to the body: moves with the tilt
            if rho is None:
                g.add(parts[0] if levelled is None else fix.tilted(X(k), levelled))
            else:
                rho_view = self._rho_prev(kf.fix, "rho_view_prev")
                self._error_state(g, k, kf.t_ns, fix, rho, rho_view, levelled)
            heading = self._heading_with_altitude(X(k), kf.fix)
            for factor in parts[1:]:  # heading
                g.add(factor if heading is None else heading)
            z, sz = float(self.fixes.z_m[kf.fix]), float(self.fixes.std_z_m[kf.fix])
            if math.isfinite(z):
                g.add(altitude_factor(X(k), z, sz))
            tilt = self.tilt_factor(X(k), kf.fix)
            if tilt is not None:
                g.add(tilt)
        return g

    def odometry_factor(self, k: int, kf: Keyframe) -> gtsam.NonlinearFactor | None:
        """Keyframe k's visual odometry from k - 1 as a relative-pose factor; None: none.

        Only the horizontal motion is measured: roll, pitch, heading and height get loose
        sigmas (the IMU's and the altitude source's to fix), under the fix's robust loss.
        """
        m = kf.odometry
        if m is None or k < 1:
            return None
        s2 = m.sigma_m**2
        cov = np.diag([s2, s2, LOOSE_ODOMETRY_YAW_RAD**2])
        loss, loss_k = self.cfg.fix_loss, self.cfg.fix_loss_k
        d = (m.forward_m, m.left_m, m.dyaw_rad)
        return planar_odometry_factor(X(k - 1), X(k), *d, cov, loss=loss, loss_k=loss_k)

    def tilt_factor(self, key: int, i: int) -> gtsam.NonlinearFactor | None:
        """Fix row i's measured tilt as an attitude factor on `key`; None: not measured."""
        f = self.fixes
        names = ("tilt_up_x", "tilt_up_y", "tilt_up_z", "std_tilt_rad")
        cols = [getattr(f, c, None) for c in names]
        if any(c is None for c in cols):
            return None
        ux, uy, uz, sigma = (float(c[i]) for c in cols)  # type: ignore[index]
        if not all(math.isfinite(v) for v in (ux, uy, uz, sigma)):
            return None
        loss, k = self.cfg.fix_loss, self.cfg.fix_loss_k
        wrap = None if loss is None else (lambda n: robust_noise(n, loss, k))
        return up_factor(key, (ux, uy, uz), sigma, wrap)

    def stream_altitude(self, k: int, kf: Keyframe) -> gtsam.NonlinearFactorGraph:
        """Keyframe k's altitude factor from the stream, white (online), or none.

        Without a stream and without a z from its fix: the loose one at `z_ref_m`
        (`FuseConfig.unobserved_z_sigma_m`), so that the vertical channel stays bounded.
        """
        g = gtsam.NonlinearFactorGraph()
        alt = self.altitude_at(kf.t_ns)
        if alt is not None:
            g.add(altitude_factor(X(k), alt, self.cfg.altitude_sigma_m))
        elif self.altitude is None and self.z_ref_m is not None:
            fix_z = float(self.fixes.z_m[kf.fix]) if kf.fix >= 0 else math.nan
            if not math.isfinite(fix_z):
                g.add(altitude_factor(X(k), self.z_ref_m, self.cfg.unobserved_z_sigma_m))
        return g

    def _heading_with_altitude(self, key: int, i: int) -> gtsam.CustomFactor | None:
        """Fix i's heading coupled to z when the table says it errs with the altitude."""
        f = self.fixes
        k_col, z_col = getattr(f, "yaw_per_z_rad_per_m", None), getattr(f, "yaw_z_ref_m", None)
        if k_col is None or z_col is None:
            return None
        k, z_ref, yaw = float(k_col[i]), float(z_col[i]), float(f.yaw_rad[i])
        if not (math.isfinite(k) and math.isfinite(z_ref) and math.isfinite(yaw)) or k == 0.0:
            return None
        sigma = float(f.std_yaw_rad[i])
        return heading_with_altitude(
            key, yaw, sigma, k, z_ref, self.cfg.fix_loss, self.cfg.fix_loss_k
        )

    def _rho_prev(self, i: int, column: str = "rho_prev") -> float | None:
        """Fix i's error correlation with the previous used fix, or None (independent)."""
        col = getattr(self.fixes, column, None)
        if col is None:
            return None
        rho = float(col[i])
        return min(1.0, max(0.0, rho)) if math.isfinite(rho) else None

    def world_R_levelled(self, i: int) -> npt.NDArray[np.float64] | None:
        """world_R_body that fix row i's fixed camera was levelled under; None: a gimbal's."""
        names = ("ref_yaw_rad", "ref_pitch_rad", "ref_roll_rad")
        cols = [getattr(self.fixes, c, None) for c in names]
        if any(c is None for c in cols):
            return None
        yaw, pitch, roll = (float(c[i]) for c in cols)  # type: ignore[index]
        if not all(math.isfinite(v) for v in (yaw, pitch, roll)):
            return None
        return np.asarray(gtsam.Rot3.Ypr(yaw, pitch, roll).matrix())

    def chained_error(self, i: int, t_ns: int) -> tuple[int, float] | None:
        """The error state fix row i at `t_ns` would chain to, and rho; None: it would not."""
        rho = self._rho_prev(i)
        prev = self._e_prev
        if rho is None or rho <= 0.0 or prev is None or not self._chained(t_ns, prev):
            return None
        return int(E(prev[0])), rho

    def _chained(self, t_ns: int, prev: tuple[int, int] | None) -> bool:
        """Is there a previous error state a fix at `t_ns` chains to (inside half the lag)?"""
        return prev is not None and (t_ns - prev[1]) * 1e-9 < 0.5 * self.cfg.fixed_lag.lag_s

    def _error_state(
        self,
        g: gtsam.NonlinearFactorGraph,
        k: int,
        t_ns: int,
        fix: KernelPoseFactor,
        rho: float,
        rho_view: float | None = None,
        levelled: FloatArray | None = None,
    ) -> None:
        """The fix as z = t_xy + e_k (+ w_k) + white, each state chained to its previous one.

        With `levelled`, t_xy is where a fixed camera levelled under it sees (`tilted_fix`).
        """
        cov = np.asarray(fix.cov, dtype=np.float64)[0:2, 0:2]
        beta = self.cfg.fix_coloured_fraction
        keys = [self._chain(g, E, k, t_ns, rho, beta * cov, "_e_prev", self.e_keys)]
        white = 1.0 - beta
        if rho_view is not None:
            view = min(self.cfg.fix_view_fraction, max(0.0, white - FIX_WHITE_MIN))
            if view > 0.0:
                w_key = self._chain(g, W, k, t_ns, rho_view, view * cov, "_w_prev", self.w_keys)
                keys.append(w_key)
                white -= view
        g.add(fix_with_error(X(k), keys, fix.x_m, fix.y_m, white * cov, fix.loss, fix.loss_k,
                             levelled))  # fmt: skip

    def _chain(
        self,
        g: gtsam.NonlinearFactorGraph,
        symbol: Callable[[int], int],
        k: int,
        t_ns: int,
        rho: float,
        cov: FloatArray,
        prev_attr: str,
        keys: set[int],
    ) -> int:
        """Add the error state symbol(k), chained to the previous one (or a prior)."""
        prev = getattr(self, prev_attr)
        # The previous error must still be in the smoother's window (half the lag: safe).
        if prev is None or not self._chained(t_ns, prev) or rho <= 0.0:
            g.add(error_prior(symbol(k), cov))
        else:
            g.add(error_chain(symbol(k), symbol(prev[0]), rho, cov))
        setattr(self, prev_attr, (k, int(t_ns)))
        keys.add(k)
        return int(symbol(k))

    def stamps(self, k: int, t_ns: int) -> dict[int, float]:
        """The smoother's timestamps of keyframe k's variables [s from the first keyframe]."""
        t = (t_ns - self.t0_ns) * 1e-9
        out = {X(k): t, V(k): t, B(k): t}
        if k in self.e_keys:
            out[E(k)] = t
        if k in self.w_keys:
            out[W(k)] = t
        return out

    def values(
        self, k: int, state: gtsam.NavState, bias: gtsam.imuBias.ConstantBias
    ) -> gtsam.Values:
        """Initial values of keyframe k's variables (its error states at zero)."""
        v = gtsam.Values()
        v.insert(X(k), state.pose())
        v.insert(V(k), state.velocity())
        v.insert(B(k), bias)
        if k in self.e_keys:
            v.insert(E(k), np.zeros(2))
        if k in self.w_keys:
            v.insert(W(k), np.zeros(2))
        return v
