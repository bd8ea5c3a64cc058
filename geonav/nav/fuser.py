"""Fusing position fixes from any source with the IMU (and altitude) in a GTSAM factor graph.

`fuse_fixes` navigates a flight from its IMU, a table of fixes (x, y, optionally yaw
and z, with sigmas; from the kernel localizer, GNSS or anything else) and an optional
altitude stream. Keyframes are the fix times, plus keyframes every `keyframe_dt_s`
where fixes are missing, so a gap is bridged by the IMU alone and the estimate (and its
growing covariance) is reported through it. Between keyframes the IMU is preintegrated
into a CombinedImuFactor (bias random walk included); a fix becomes a
`factors.KernelPoseFactor` (built-in factors, Huber loss by default), an altitude
sample or a fix's z an altitude factor.

Start-up needs no initial heading:

1. Roll and pitch from gravity: the mean accelerometer reading over the first
   `AlignmentConfig.gravity_window_s` after the first fix, assuming near-static or
   unaccelerated flight. The same window says whether the vehicle is static (then the
   initial velocity is zero and the mean gyro reading is the initial gyro bias).
2. Yaw: a fix's own yaw if the first fix has one. Otherwise fixes are buffered until they
   spread over `AlignmentConfig.min_spread_m`; then yaw is solved by least squares that
   align the IMU-predicted displacements (integrated with roll and pitch only, in a
   yaw-free frame) with the fixes: ``fix_k = p0 + v0 t_k + 1/2 q t_k^2 + Rz(yaw) a_k``,
   linear in (p0, v0, q, cos yaw, sin yaw); v0 = q = 0 for a static start (q absorbs a
   tilt error and accelerometer bias). When that is not observable (straight,
   unaccelerated motion) or not good enough by `AlignmentConfig.max_wait_s`, yaw is the
   direction of travel of the fixes, the assumption cars and path-following multirotors
   satisfy (as GTSAM's KITTI example waits for GPS before trusting heading).
3. The buffered keyframes are solved together by Levenberg-Marquardt (restarted from
   headings 30 deg apart while the solution's cost is not chi-square consistent: LM only
   finds the nearest minimum, and a heading from two fixes can be far off); they are
   reported with that solution and its marginals (what is known at start-up), and fed
   to the online back end in order with it as their initial estimates. Roll and pitch get
   a loose prior when the start was moving (gravity and acceleration mix in the window).

Online (`mode="online"`) every keyframe is added to the online back end (the fixed-lag
smoother by default, or full-history iSAM2) as it comes, after a chi-square gate of the
fix against the IMU prediction; the result holds what was known at each keyframe's own
time (causal). Offline (`mode="offline"`) runs the online pass for its initial values
and gate decisions, then smooths all factors at once with batch Levenberg-Marquardt and
reports the smoothed states and their marginals.

Covariances are reported in the world frame: ENU position (3x3, via
`factors.noise_models.position_cov_enu`) and the yaw sigma.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
import numpy.typing as npt
from gtsam.symbol_shorthand import A, B, E, V, W, X
from tqdm import tqdm

from factors.alignment import imu_informative, solve_heading, track_heading
from factors.altitude import (
    altitude_factor,
    altitude_offset_factor,
    offset_prior,
    offset_walk_factor,
)
from factors.backend import (
    BatchBackend,
    BatchConfig,
    FixedLagBackend,
    FixedLagConfig,
    Isam2Backend,
    IsamConfig,
)
from factors.fix_error import error_chain, error_prior, fix_with_error
from factors.imu import (
    ImuNoise,
    ImuStream,
    attitude_from_gravity,
    bias_prior_factor,
    combined_imu_factor,
    preintegration_params,
)
from factors.kernel_pose import KernelPoseFactor, chi2_quantile, gate, heading_with_altitude
from factors.noise_models import (
    ROBUST_LOSSES,
    position_cov_enu,
    xyyaw_cov_enu,
    yaw_gradient,
    yaw_of,
)
from factors.odometry import planar_odometry_factor
from geonav.errors import GeonavError
from geonav.records import (
    Alignment,
    AltitudeBlock,
    FixTable,
    FusionResult,
    ImuBlock,
)

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
I64Array = npt.NDArray[np.int64]

MODES = ("online", "offline")
"""What `fuse_fixes` can do."""
FIX_WHITE_MIN = 0.02
"""Least white part of a fix's covariance beside its error states (keeps the fix factor
regular when the states carry nearly all of it) [-]."""
ONLINE_BACKENDS = ("fixed_lag", "isam2")
"""Online back ends."""


class AlignmentError(GeonavError):
    """The fixes never allowed the initial heading to be found (too few, or no motion)."""


# -- configuration ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AlignmentConfig:
    """How the initial attitude, velocity and heading are found."""

    gravity_window_s: float = 0.5
    """Roll and pitch from the mean accelerometer reading over this long [s]."""
    min_spread_m: float = 5.0
    """Wait for fixes spread over this distance before solving for yaw [m]."""
    max_wait_s: float = 30.0
    """After this long, fall back to the direction of travel [s]."""
    max_yaw_sigma: float = 0.1
    """Accept the IMU-aligned yaw once its standard deviation is below this [rad]."""
    track_yaw_sigma: float = 0.3
    """Prior sigma on a yaw taken from the direction of travel [rad]."""
    loose_yaw_sigma: float = 1.0
    """Sigma of the initial yaw prior when the heading came from the fixes' own factors (a
    fix's yaw, or the IMU-motion fit of the buffered fixes) [rad]."""
    roll_pitch_sigma: float = 0.05
    """Prior sigma on the initial roll and pitch of a static start [rad]."""
    moving_roll_pitch_sigma: float = 0.2
    """... and of a moving one, where gravity and acceleration mix in the window [rad]."""
    static_accel_std_mps2: float = 0.2
    """Static if the accelerometer's spread over the window is below this [m/s^2]..."""
    static_gyro_radps: float = 0.02
    """... and the mean gyro rate is below this [rad/s]."""
    static_velocity_sigma_mps: float = 0.1
    """Prior sigma on the zero initial velocity of a static start [m/s]."""
    moving_velocity_sigma_mps: float = 3.0
    """Prior sigma on the fitted initial velocity of a moving start [m/s] (loose: the
    buffered fixes and the IMU pin it in the start-up batch)."""
    velocity_fit_s: float = 1.0
    """A moving start with fix yaw waits this long for fixes to fit the velocity to [s]."""
    position_sigma_m: float = 10.0
    """Prior sigma on the initial x, y (the fixes pin them) [m]."""
    z_sigma_m: float = 10.0
    """Prior sigma on the initial z without an altitude source or a fix z [m]."""


@dataclass(frozen=True, slots=True)
class FuseConfig:
    """Settings of `fuse_fixes`."""

    keyframe_dt_s: float = 0.2
    """Longest time between keyframes; gaps without fixes get keyframes this often [s]."""
    online_backend: str = "fixed_lag"
    """"fixed_lag" (bounded cost, the default) or "isam2" (full history)."""
    fixed_lag: FixedLagConfig = field(default_factory=FixedLagConfig)
    """Fixed-lag smoother settings (lag 10 s)."""
    isam: IsamConfig = field(default_factory=IsamConfig)
    """Full-history iSAM2 settings."""
    batch: BatchConfig = field(default_factory=BatchConfig)
    """Offline smoothing and start-up settings."""
    gravity_mps2: float = 9.81
    """Gravity magnitude [m/s^2]."""
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    """Start-up."""
    fix_loss: str | None = "huber"
    """Robust loss on fixes: "huber", "cauchy" or None."""
    fix_loss_k: float = 3.0
    """Robust loss scale on the whitened fix error [sigmas]."""
    gate_probability: float | None = 0.9999
    """Chi-square gate of each fix against the prediction (online); None: no gate."""
    gate_reacquire_s: float = 3.0
    """When fixes keep coming but none passed the gate for this long, the estimate has
    drifted off: the next fix is accepted without the robust loss, to re-acquire [s]."""
    altitude_sigma_m: float = 0.5
    """Sigma of one white altitude factor (noise and drift of the source) [m]: online, and
    offline without an offset state."""
    altitude_window_s: float = 0.2
    """Altitude samples within +-half this of a keyframe are averaged into its white
    factor [s]."""
    altitude_drift_m_per_sqrt_s: float = 0.0
    """The altitude source's drift, a random walk [m/sqrt(s)] (a barometer's: weather,
    temperature; `geonav nav` takes it from the flight's baro0/sensor.yaml). > 0, with
    `altitude_offset_state`: offline, the source's offset is a state A(k) per keyframe,
    chained by the random walk, and each keyframe's factor says z + A(k) = the mean of
    the samples since the previous keyframe, with sigma `altitude_noise_m` /
    sqrt(samples), so that a slow error is not averaged away over the whole flight.
    Online (and without a drift) each factor is white with `altitude_sigma_m`, which
    covers the drift over the lag: 0.06 m in 10 s at 0.02 m/sqrt(s). Online, the state
    made the turku yaw more consistent (NEES 1.67 -> 0.97 over 18 flights) but on some
    flights the smoother's marginalization then re-eliminated its window once a second
    (update p99 4-6 -> 43-50 ms; one state per second instead: p95 33 ms)."""
    altitude_offset_state: bool = True
    """Offline, model the offset of a source that declares a drift (see above)."""
    altitude_noise_m: float = 0.3
    """White noise of one altitude sample [m], with an offset state."""
    altitude_offset_sigma_m: float = 0.1
    """Prior sigma of the offset at the first keyframe [m], with an offset state."""
    fix_coloured_fraction: float = 0.9
    """For fixes with a correlation to their predecessor (the fix table's ``rho_prev``):
    the part of the fix covariance carried by the error state (`factors.fix_error`); the
    rest is white [-]."""
    fix_view_fraction: float = 0.0
    """For fixes that also have a view correlation (the fix table's ``rho_view_prev``):
    the part of the fix covariance carried by a second error state, the one two views
    share when taken from nearly the same pose (it decorrelates within centimetres of
    motion; at rest, repeated views repeat it); the rest (at least `FIX_WHITE_MIN` of
    it) is white, the sensor noise [-]."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.keyframe_dt_s) and self.keyframe_dt_s > 0):
            raise ValueError(f"keyframe_dt_s must be > 0, got {self.keyframe_dt_s!r}")
        if self.online_backend not in ONLINE_BACKENDS:
            raise ValueError(
                f"online_backend must be one of {ONLINE_BACKENDS}, got {self.online_backend!r}"
            )
        if self.fix_loss is not None and self.fix_loss not in ROBUST_LOSSES:
            raise ValueError(f"fix_loss must be one of {ROBUST_LOSSES} or None")
        if self.gate_probability is not None and not 0 < self.gate_probability < 1:
            raise ValueError(f"gate_probability must be in (0, 1), got {self.gate_probability}")
        for name in ("altitude_sigma_m", "altitude_noise_m", "altitude_offset_sigma_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        drift = self.altitude_drift_m_per_sqrt_s
        if not (math.isfinite(drift) and drift >= 0):
            raise ValueError(f"altitude_drift_m_per_sqrt_s must be >= 0, got {drift!r}")
        if not 0.0 <= self.fix_view_fraction < 1.0:
            raise ValueError(f"fix_view_fraction must be in [0, 1), got {self.fix_view_fraction!r}")
        if not 0.0 < self.fix_coloured_fraction < 1.0:
            raise ValueError(
                f"fix_coloured_fraction must be in (0, 1), got {self.fix_coloured_fraction!r}"
            )


# -- keyframes -------------------------------------------------------------------------------


def keyframe_schedule(
    fix_t_ns: I64Array, t_start_ns: int, t_end_ns: int, keyframe_dt_s: float
) -> tuple[I64Array, I64Array]:
    """Keyframe times and their fix rows (-1: none), from the first fix to `t_end_ns`.

    Fixes outside [t_start_ns, t_end_ns] are left out. Where two keyframes would be more
    than `keyframe_dt_s` apart, evenly spaced IMU-only keyframes are put between them;
    after the last fix they continue every `keyframe_dt_s` to `t_end_ns`.
    """
    rows = np.flatnonzero((fix_t_ns >= t_start_ns) & (fix_t_ns <= t_end_ns))
    if not len(rows):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    step = round(keyframe_dt_s * 1e9)
    times: list[int] = []
    index: list[int] = []
    anchors = [(int(fix_t_ns[r]), int(r)) for r in rows]
    if t_end_ns > anchors[-1][0]:
        anchors.append((t_end_ns, -1))
    for (ta, ra), (tb, _) in itertools.pairwise(anchors):
        times.append(ta)
        index.append(ra)
        n = math.ceil((tb - ta) / step) - 1
        for i in range(1, n + 1):
            times.append(ta + round(i * (tb - ta) / (n + 1)))
            index.append(-1)
    if anchors[-1][1] == -1:
        times.append(anchors[-1][0])
        index.append(-1)
    else:
        times.append(anchors[-1][0])
        index.append(anchors[-1][1])
    return np.asarray(times, np.int64), np.asarray(index, np.int64)


NOISE_FLOOR = ImuNoise(
    gyro_noise_density_radps_rthz=1e-5,
    gyro_random_walk_radps2_rthz=1e-6,
    accel_noise_density_mps2_rthz=1e-4,
    accel_random_walk_mps3_rthz=1e-5,
)
"""Smallest noise the fuser uses: a perfect (simulated) IMU has zero densities, which
would make the IMU factors' covariance singular."""


def _floored(noise: ImuNoise) -> ImuNoise:
    names = (
        "gyro_noise_density_radps_rthz",
        "gyro_random_walk_radps2_rthz",
        "accel_noise_density_mps2_rthz",
        "accel_random_walk_mps3_rthz",
    )
    low = {n: getattr(NOISE_FLOOR, n) for n in names if getattr(noise, n) < getattr(NOISE_FLOOR, n)}
    if low:
        logger.warning("IMU noise below the floor, raised to it: %s", low)
    return replace(noise, **low)


# -- the fuser -------------------------------------------------------------------------------


@dataclass
class _Keyframe:
    """One keyframe's inputs and, once solved, its state."""

    t_ns: int
    fix: int
    pim: gtsam.PreintegratedCombinedMeasurements | None  # from the previous keyframe
    state: gtsam.NavState | None = None
    bias: gtsam.imuBias.ConstantBias | None = None
    cov_pose: FloatArray | None = None
    cov_vel: FloatArray | None = None
    accepted: bool = False
    gate_d2: float = math.nan
    step_ms: float = math.nan
    odometry: tuple[float, float, float, FloatArray] | None = None  # from the previous keyframe


class GrowingFixes:
    """A fix table that grows one row at a time (amortised O(1)), for online use.

    It has the columns of `geonav.records.FixTable` as arrays over the rows so far.
    """

    _COLUMNS = (
        "x_m",
        "y_m",
        "std_x_m",
        "std_y_m",
        "yaw_rad",
        "std_yaw_rad",
        "z_m",
        "std_z_m",
        "cov_xy_m2",
        "rho_prev",
        "rho_view_prev",
        "yaw_per_z_rad_per_m",
        "yaw_z_ref_m",
    )

    def __init__(self, capacity: int = 1024) -> None:
        self._n = 0
        self._t = np.zeros(capacity, np.int64)
        self._cols = {c: np.full(capacity, np.nan) for c in self._COLUMNS}

    def __len__(self) -> int:
        return self._n

    def __getattr__(self, name: str) -> npt.NDArray[np.generic]:
        cols = self.__dict__.get("_cols")
        if cols is not None and name in cols:
            out: npt.NDArray[np.generic] = cols[name][: self._n]
            return out
        raise AttributeError(name)

    @property
    def t_ns(self) -> I64Array:
        """Fix times [ns]."""
        return self._t[: self._n]

    def append(
        self,
        t_ns: int,
        world_xy: npt.ArrayLike,
        cov_xy_m2: npt.ArrayLike,
        yaw_rad: float = math.nan,
        std_yaw_rad: float = math.nan,
        z_m: float = math.nan,
        std_z_m: float = math.nan,
        rho_prev: float = math.nan,
        yaw_per_z_rad_per_m: float = math.nan,
        yaw_z_ref_m: float = math.nan,
        rho_view_prev: float = math.nan,
    ) -> int:
        """Add a fix; returns its row.

        `rho_prev`: the correlation of its error with the previous used fix's, which the
        fuser then carries as a state (`factors.fix_error`); NaN: an independent fix.
        `rho_view_prev`: the same for the part of the error views from nearly the same
        pose share (`FuseConfig.fix_view_fraction`); NaN: none.
        `yaw_per_z_rad_per_m`, `yaw_z_ref_m`: the heading errs by k (z_ref - z) with the
        body's z (`factors.kernel_pose.heading_with_altitude`); NaN: it does not.
        """
        if self._n == len(self._t):
            cap = 2 * len(self._t)
            self._t = np.resize(self._t, cap)
            for c in self._COLUMNS:
                grown = np.full(cap, np.nan)
                grown[: self._n] = self._cols[c][: self._n]
                self._cols[c] = grown
        i = self._n
        xy = np.asarray(world_xy, dtype=np.float64).reshape(2)
        cov = np.asarray(cov_xy_m2, dtype=np.float64).reshape(2, 2)
        self._t[i] = int(t_ns)
        row = {
            "x_m": xy[0],
            "y_m": xy[1],
            "std_x_m": math.sqrt(cov[0, 0]),
            "std_y_m": math.sqrt(cov[1, 1]),
            "yaw_rad": yaw_rad,
            "std_yaw_rad": std_yaw_rad,
            "cov_xy_m2": 0.5 * (cov[0, 1] + cov[1, 0]),
            "z_m": z_m,
            "std_z_m": std_z_m,
            "rho_prev": rho_prev,
            "rho_view_prev": rho_view_prev,
            "yaw_per_z_rad_per_m": yaw_per_z_rad_per_m,
            "yaw_z_ref_m": yaw_z_ref_m,
        }
        for c, v in row.items():
            self._cols[c][i] = v
        self._n += 1
        return i

    def cov_xy(self, i: int) -> FloatArray:
        """Covariance of fix i's x, y (2, 2) [m^2]."""
        c = float(self._cols["cov_xy_m2"][i])
        sx, sy = float(self._cols["std_x_m"][i]), float(self._cols["std_y_m"][i])
        return np.array([[sx * sx, c], [c, sy * sy]])


class _Fuser:
    def __init__(
        self,
        imu: ImuBlock,
        fixes: FixTable | GrowingFixes,
        altitude: AltitudeBlock | None,
        imu_noise: ImuNoise,
        cfg: FuseConfig,
        body_T_imu: gtsam.Pose3 | None,
        keep_graph: bool = True,
    ) -> None:
        self.cfg = cfg
        self.fixes = fixes
        if altitude is not None and not len(altitude.t_ns):
            altitude = None
        self.altitude = altitude
        # offline: the altitude source's offset A(k), a state per keyframe (`_offset_factors`)
        self.offset = (
            altitude is not None
            and cfg.altitude_offset_state
            and cfg.altitude_drift_m_per_sqrt_s > 0
        )
        self.noise = _floored(imu_noise)
        self.stream = ImuStream(imu.t_ns, imu.gyro_radps, imu.accel_mps2)
        self.body_R_imu = np.eye(3) if body_T_imu is None else body_T_imu.rotation().matrix()
        self.params = preintegration_params(self.noise, body_T_imu, cfg.gravity_mps2)
        self.keep_graph = keep_graph
        self.graph = gtsam.NonlinearFactorGraph()  # every factor, for offline smoothing
        self.backend: FixedLagBackend | Isam2Backend = (
            FixedLagBackend(cfg.fixed_lag)
            if cfg.online_backend == "fixed_lag"
            else Isam2Backend(cfg.isam)
        )
        self.t0_ns = 0
        self.rejections = 0
        self.last_accepted_ns = 0
        self.batch_recoveries: list[str] = []
        # incremental state (`begin`, `push`)
        self.alignment: Alignment | None = None
        self.pending: list[_Keyframe] = []  # buffered until the start-up solution
        self.last: _Keyframe | None = None  # the newest solved keyframe
        self.n_keyframes = 0
        # fix error states (`factors.fix_error`): the newest (keyframe, t_ns), all keys
        self._e_prev: tuple[int, int] | None = None
        self._e_keys: set[int] = set()
        self._w_prev: tuple[int, int] | None = None  # the view error states, the same
        self._w_keys: set[int] = set()

    # -- factors ---------------------------------------------------------------------------

    def _fix_factor(self, i: int, robust: bool = True) -> KernelPoseFactor:
        f = self.fixes
        loss = self.cfg.fix_loss if robust else None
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

    def _altitude(self, t_ns: int) -> float | None:
        """The mean altitude sample within +-half `altitude_window_s` of `t_ns`, or None."""
        half = round(self.cfg.altitude_window_s * 0.5e9)
        mean, _ = self._samples(t_ns - half, t_ns + half, closed_left=True)
        return mean

    def _samples(
        self, lo_ns: int, hi_ns: int, closed_left: bool = False
    ) -> tuple[float | None, int]:
        """The mean and count of the altitude samples in (lo_ns, hi_ns] ([lo_ns, hi_ns])."""
        alt = self.altitude
        if alt is None:
            return None, 0
        lo = int(np.searchsorted(alt.t_ns, lo_ns, side="left" if closed_left else "right"))
        hi = int(np.searchsorted(alt.t_ns, hi_ns, side="right"))
        if hi <= lo:
            return None, 0
        return float(np.mean(alt.altitude_m[lo:hi])), hi - lo

    def _offset_factors(self, k: int, kf: _Keyframe) -> gtsam.NonlinearFactorGraph:
        """Offline: keyframe k's altitude as z + A(k), and A(k)'s prior or random walk."""
        cfg, g = self.cfg, gtsam.NonlinearFactorGraph()
        if kf.pim is None:  # the first keyframe: the samples up to it
            g.add(offset_prior(A(k), cfg.altitude_offset_sigma_m))
            lo_ns = kf.t_ns - round(cfg.altitude_window_s * 0.5e9)
            mean, n = self._samples(lo_ns, kf.t_ns, closed_left=True)
        else:  # each sample once: those since the previous keyframe
            dt_s = float(kf.pim.deltaTij())
            g.add(offset_walk_factor(A(k - 1), A(k), dt_s, cfg.altitude_drift_m_per_sqrt_s))
            mean, n = self._samples(kf.t_ns - round(dt_s * 1e9), kf.t_ns)
        if mean is not None:
            sigma = cfg.altitude_noise_m / math.sqrt(n)
            g.add(altitude_offset_factor(X(k), A(k), mean, sigma))
        return g

    def _factors(
        self, k: int, kf: _Keyframe, ref: gtsam.Rot3, with_fix: bool, robust: bool = True
    ) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        if kf.pim is not None:
            g.add(combined_imu_factor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), kf.pim))
        if kf.odometry is not None and k > 0:
            dx, dy, dyaw, cov3 = kf.odometry
            g.add(
                planar_odometry_factor(
                    X(k - 1), X(k), dx, dy, dyaw, cov3, loss="huber", loss_k=self.cfg.fix_loss_k
                )
            )
        if kf.fix >= 0 and with_fix:
            fix = self._fix_factor(kf.fix, robust)
            parts = fix.built_in(X(k), ref)
            rho = self._rho_prev(kf.fix)
            if rho is None:
                g.add(parts[0])
            else:
                self._error_state(g, k, kf.t_ns, fix, rho, self._rho_prev(kf.fix, "rho_view_prev"))
            heading = self._heading_with_altitude(X(k), kf.fix, robust)
            for factor in parts[1:]:  # heading
                g.add(factor if heading is None else heading)
            z, sz = float(self.fixes.z_m[kf.fix]), float(self.fixes.std_z_m[kf.fix])
            if math.isfinite(z):
                g.add(altitude_factor(X(k), z, sz))
        return g

    def _stream_altitude(self, k: int, kf: _Keyframe) -> gtsam.NonlinearFactorGraph:
        """Keyframe k's altitude factor from the stream, white (online), or none."""
        g = gtsam.NonlinearFactorGraph()
        alt = self._altitude(kf.t_ns)
        if alt is not None:
            g.add(altitude_factor(X(k), alt, self.cfg.altitude_sigma_m))
        return g

    def _keep(
        self, k: int, kf: _Keyframe, g: gtsam.NonlinearFactorGraph, alt: gtsam.NonlinearFactorGraph
    ) -> None:
        """Keep keyframe k's factors for `smooth`: with the offset state, if any, for `alt`."""
        if not self.keep_graph:
            return
        self.graph.push_back(g)
        if self.offset:
            self.graph.push_back(self._offset_factors(k, kf))
        else:
            self.graph.push_back(alt)

    def _heading_with_altitude(self, key: int, i: int, robust: bool) -> gtsam.CustomFactor | None:
        """Fix i's heading coupled to z when the table says it errs with the altitude."""
        f = self.fixes
        k_col, z_col = getattr(f, "yaw_per_z_rad_per_m", None), getattr(f, "yaw_z_ref_m", None)
        if k_col is None or z_col is None:
            return None
        k, z_ref, yaw = float(k_col[i]), float(z_col[i]), float(f.yaw_rad[i])
        if not (math.isfinite(k) and math.isfinite(z_ref) and math.isfinite(yaw)) or k == 0.0:
            return None
        loss = self.cfg.fix_loss if robust else None
        sigma = float(f.std_yaw_rad[i])
        return heading_with_altitude(key, yaw, sigma, k, z_ref, loss, self.cfg.fix_loss_k)

    def _rho_prev(self, i: int, column: str = "rho_prev") -> float | None:
        """Fix i's error correlation with the previous used fix, or None (independent)."""
        col = getattr(self.fixes, column, None)
        if col is None:
            return None
        rho = float(col[i])
        return min(1.0, max(0.0, rho)) if math.isfinite(rho) else None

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
    ) -> None:
        """The fix as z = t_xy + e_k (+ w_k) + white, each state chained to its previous one."""
        cov = np.asarray(fix.cov, dtype=np.float64)[0:2, 0:2]
        beta = self.cfg.fix_coloured_fraction
        keys = [self._chain(g, E, k, t_ns, rho, beta * cov, "_e_prev", self._e_keys)]
        white = 1.0 - beta
        if rho_view is not None:
            view = min(self.cfg.fix_view_fraction, max(0.0, white - FIX_WHITE_MIN))
            if view > 0.0:
                w_key = self._chain(g, W, k, t_ns, rho_view, view * cov, "_w_prev", self._w_keys)
                keys.append(w_key)
                white -= view
        g.add(fix_with_error(X(k), keys, fix.x_m, fix.y_m, white * cov, fix.loss, fix.loss_k))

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

    def _stamps(self, k: int, t_ns: int) -> dict[int, float]:
        t = (t_ns - self.t0_ns) * 1e-9
        out = {X(k): t, V(k): t, B(k): t}
        if k in self._e_keys:
            out[E(k)] = t
        if k in self._w_keys:
            out[W(k)] = t
        return out

    def _values(
        self, k: int, state: gtsam.NavState, bias: gtsam.imuBias.ConstantBias
    ) -> gtsam.Values:
        v = gtsam.Values()
        v.insert(X(k), state.pose())
        v.insert(V(k), state.velocity())
        v.insert(B(k), bias)
        if k in self._e_keys:
            v.insert(E(k), np.zeros(2))
        if k in self._w_keys:
            v.insert(W(k), np.zeros(2))
        return v

    def _new_pim(self, bias: gtsam.imuBias.ConstantBias) -> gtsam.PreintegratedCombinedMeasurements:
        return gtsam.PreintegratedCombinedMeasurements(self.params, bias)

    # -- start-up --------------------------------------------------------------------------

    def _align(
        self,
        kfs: list[_Keyframe],
        cum: list[gtsam.NavState],
        static: bool,
        rp: gtsam.Rot3,
        gyro_bias: FloatArray,
        force: bool,
    ) -> Alignment | None:
        """The initial state from the buffered fixes, or None to wait for more."""
        acfg = self.cfg.alignment
        f = self.fixes
        rows = [i for i, kf in enumerate(kfs) if kf.fix >= 0]
        idx = np.array([kfs[i].fix for i in rows])
        t_s = np.array([(kfs[i].t_ns - self.t0_ns) * 1e-9 for i in rows])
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
            world_t_body=np.array([p0[0], p0[1], self._initial_z(kfs[0].t_ns, first)]),
            velocity_world_mps=np.array([v0[0], v0[1], 0.0]),
            yaw_sigma=yaw_sigma,
            velocity_sigma_mps=v_sigma,
            method=method,
            static=static,
            gyro_bias_radps=gyro_bias,
        )

    def _initial_z(self, t_ns: int, fix: int) -> float:
        alt = self._altitude(t_ns)
        if alt is not None:
            return alt
        z = float(self.fixes.z_m[fix])
        return z if math.isfinite(z) else 0.0

    def _guess(
        self,
        kfs: list[_Keyframe],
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
            guess.insert(self._values(k, state, bias0))
            states.append(state)
        return guess, states

    def _start(self, kfs: list[_Keyframe], al: Alignment) -> Alignment:
        """Solve the buffered keyframes with LM, then feed them to the online back end.

        LM starts from the aligned heading; unless the heading came with the first fix and
        while the solution's cost is not consistent (above the 99.99% chi-square bound of
        its residual dimensions), it starts again from headings 30 deg apart (the prior
        stays at the aligned one) and the lowest cost wins: a heading from two fixes, or from
        motion with a turn between them, can be far off, and LM finds the nearest minimum.

        Returns:
            The alignment with the start-up solution's initial attitude and velocity.
        """
        acfg = self.cfg.alignment
        rot = gtsam.Rot3(al.world_R_body)
        priors = gtsam.NonlinearFactorGraph()
        rp = acfg.roll_pitch_sigma if al.static else acfg.moving_roll_pitch_sigma
        sigmas = [rp, rp, al.yaw_sigma] + [acfg.position_sigma_m] * 2 + [acfg.z_sigma_m]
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
        priors.add(bias_prior_factor(B(0), self.noise, bias0))
        _, states = self._guess(kfs, rot, al, bias0)
        graph = gtsam.NonlinearFactorGraph(priors)
        factors: list[tuple[gtsam.NonlinearFactorGraph, gtsam.NonlinearFactorGraph]] = []
        for k, kf in enumerate(kfs):
            fk = self._factors(k, kf, states[k].attitude(), with_fix=True)
            alt = self._stream_altitude(k, kf)
            kf.accepted = kf.fix >= 0
            if kf.accepted:
                self.last_accepted_ns = kf.t_ns
            factors.append((fk, alt))
            graph.push_back(fk)
            graph.push_back(alt)
        # The cost a consistent solution stays under: chi-square of the residual dimensions.
        dof = sum(graph.at(i).dim() for i in range(graph.size())) - 15 * len(kfs)
        consistent = 0.5 * chi2_quantile(0.9999, max(1, dof))
        best: tuple[float, float, BatchBackend] | None = None
        offsets = [0.0] if al.method == "fix_yaw" else [math.radians(d) for d in range(0, 360, 30)]
        for offset in offsets:
            guess, _ = self._guess(kfs, gtsam.Rot3.Rz(offset).compose(rot), al, bias0)
            lm = BatchBackend(self.cfg.batch)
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
        for k, kf in enumerate(kfs):
            t_start = time.perf_counter()
            values = gtsam.Values()
            values.insert(X(k), solved.atPose3(X(k)))
            values.insert(V(k), solved.atVector(V(k)))
            values.insert(B(k), solved.atConstantBias(B(k)))
            if k in self._e_keys:
                values.insert(E(k), solved.atVector(E(k)))
            if k in self._w_keys:
                values.insert(W(k), solved.atVector(W(k)))
            fk = gtsam.NonlinearFactorGraph(factors[k][0])
            if k == 0:
                fk.push_back(priors)
            self._keep(k, kf, fk, factors[k][1])
            fk.push_back(factors[k][1])
            self.backend.add(fk, values, self._stamps(k, kf.t_ns))
            self.backend.update()
            kf.step_ms = (time.perf_counter() - t_start) * 1e3
        return replace(
            al,
            world_R_body=solved.atPose3(X(0)).rotation().matrix(),
            velocity_world_mps=np.asarray(solved.atVector(V(0)), dtype=np.float64),
        )

    def _record(self, k: int, kf: _Keyframe) -> None:
        est = self.backend.estimate([X(k), V(k), B(k)])  # not the whole window or history
        kf.state = gtsam.NavState(est.atPose3(X(k)), est.atVector(V(k)))
        kf.bias = est.atConstantBias(B(k))
        kf.cov_pose = self.backend.marginal_covariance(X(k))
        kf.cov_vel = self.backend.marginal_covariance(V(k))

    # -- steady state ----------------------------------------------------------------------

    def _predicted_cov(self, prev: _Keyframe, kf: _Keyframe, n: int) -> FloatArray:
        assert prev.state is not None and prev.cov_pose is not None  # noqa: S101
        assert prev.cov_vel is not None and kf.pim is not None  # noqa: S101
        pose = prev.state.pose()
        cov = xyyaw_cov_enu(pose, prev.cov_pose)
        dt = (kf.t_ns - prev.t_ns) * 1e-9
        cov[0:2, 0:2] += dt * dt * prev.cov_vel[0:2, 0:2]
        pre = kf.pim.preintMeasCov()
        r = pose.rotation().matrix()
        cov[0:2, 0:2] += (r @ pre[3:6, 3:6] @ r.T)[0:2, 0:2]
        g = yaw_gradient(pose.rotation())
        cov[2, 2] += float(g @ pre[0:3, 0:3] @ g)
        cov = 0.5 * (cov + cov.T)  # GTSAM's marginals are symmetric to rounding only
        return cov[:n, :n]

    def _step(self, k: int, prev: _Keyframe, kf: _Keyframe) -> None:
        assert prev.state is not None and prev.bias is not None  # noqa: S101
        assert kf.pim is not None  # noqa: S101
        pred = kf.pim.predict(prev.state, prev.bias)
        with_fix, robust = kf.fix >= 0, True
        if with_fix and self.cfg.gate_probability is not None:
            fix = self._fix_factor(kf.fix)
            pose = pred.pose()
            mean = np.array([pose.x(), pose.y(), yaw_of(pose.rotation())])[: fix.dim]
            cov = self._predicted_cov(prev, kf, fix.dim)
            res = gate(mean, cov, fix.mean, fix.cov, self.cfg.gate_probability)
            kf.gate_d2 = res.d2
            stale = (kf.t_ns - self.last_accepted_ns) * 1e-9 > self.cfg.gate_reacquire_s
            if res.accepted:
                self.rejections = 0
            elif stale and self.rejections >= 2:
                logger.warning(
                    "re-acquiring: the fix at %d ns is accepted without the robust loss after "
                    "%d rejected in a row (d2 %.1f)",
                    kf.t_ns,
                    self.rejections,
                    res.d2,
                )
                robust = False
                self.rejections = 0
            else:
                self.rejections += 1
                with_fix = False
                logger.debug(
                    "fix at %d ns rejected: d2 %.1f > %.1f", kf.t_ns, res.d2, res.threshold
                )
        kf.accepted = with_fix
        if with_fix:
            self.last_accepted_ns = kf.t_ns
        g = self._factors(k, kf, pred.attitude(), with_fix, robust)
        alt = self._stream_altitude(k, kf)
        self._keep(k, kf, g, alt)
        g.push_back(alt)
        self.backend.add(g, self._values(k, pred, prev.bias), self._stamps(k, kf.t_ns))
        self.backend.update()
        self._record(k, kf)

    # -- the run ---------------------------------------------------------------------------

    def begin(self, t0_ns: int) -> None:
        """Start at the first keyframe (the first fix): roll, pitch and statics from gravity."""
        stream, acfg = self.stream, self.cfg.alignment
        self.t0_ns = int(t0_ns)
        w_end = min(self.t0_ns + round(acfg.gravity_window_s * 1e9), stream.t1_ns)
        if w_end <= self.t0_ns:
            raise AlignmentError("the IMU ends at the first fix; nothing to integrate")
        acc, gyr, acc_std = stream.stats(self.t0_ns, w_end)
        f_body = self.body_R_imu @ acc
        self._rp = attitude_from_gravity(f_body)
        self._static = (
            acc_std < acfg.static_accel_std_mps2
            and float(np.linalg.norm(gyr)) < acfg.static_gyro_radps
        )
        self._gyro_bias = gyr.copy() if self._static else np.zeros(3)
        logger.info(
            "start at %d ns: roll %.2f deg, pitch %.2f deg from gravity, %s",
            self.t0_ns,
            math.degrees(self._rp.roll()),
            math.degrees(self._rp.pitch()),
            "static" if self._static else "moving",
        )
        self._bias0 = gtsam.imuBias.ConstantBias(np.zeros(3), self._gyro_bias)
        self._cum_pim = self._new_pim(self._bias0)
        self._nav0 = gtsam.NavState(gtsam.Pose3(self._rp, np.zeros(3)), np.zeros(3))
        self._cum = [self._nav0]

    @property
    def started(self) -> bool:
        """True once the start-up solution exists (every later keyframe is solved at once)."""
        return self.alignment is not None

    def preintegrate(self, t_ns: int) -> gtsam.PreintegratedCombinedMeasurements | None:
        """The IMU from the newest keyframe to `t_ns` (None before the first keyframe)."""
        prev = self.last if self.started else (self.pending[-1] if self.pending else None)
        if prev is None:
            return None
        bias = prev.bias if prev.bias is not None else self._bias0
        pim = self._new_pim(bias)
        self.stream.integrate(pim, prev.t_ns, t_ns)
        return pim

    def predict(
        self, t_ns: int
    ) -> tuple[gtsam.NavState, FloatArray, gtsam.PreintegratedCombinedMeasurements] | None:
        """The IMU prediction at `t_ns` from the newest solved keyframe.

        Returns:
            The state, its (x, y, yaw) covariance (world, 3x3) and the preintegration
            (give it to `push`); None before the start-up solution.
        """
        if not self.started:
            return None
        prev = self.last
        assert prev is not None and prev.state is not None and prev.bias is not None  # noqa: S101
        pim = self.preintegrate(t_ns)
        assert pim is not None  # noqa: S101
        pred = pim.predict(prev.state, prev.bias)
        cov = self._predicted_cov(prev, _Keyframe(t_ns, -1, pim), 3)
        return pred, cov, pim

    def push(
        self,
        t_ns: int,
        row: int,
        pim: gtsam.PreintegratedCombinedMeasurements | None = None,
        odometry: tuple[float, float, float, FloatArray] | None = None,
        force: bool = False,
    ) -> list[_Keyframe]:
        """Add the keyframe at `t_ns` with fix `row` (-1: none).

        Args:
            t_ns: Keyframe time, after the previous one's [ns].
            row: The fix's row in the fix table, or -1.
            pim: The IMU since the previous keyframe (from `predict`), or None to integrate.
            odometry: Planar motion (dx, dy, dyaw, 3x3 cov) from the previous keyframe, in
                its body frame, or None.
            force: Before start-up: align now with what there is (the last keyframe).

        Returns:
            The keyframes solved by this call, in time order: this one once running; the
            whole buffer when the start-up solution is found; none while buffering.
        """
        t_start = time.perf_counter()
        if self.n_keyframes == 0:
            if row < 0:
                raise ValueError("the first keyframe must have a fix")
            self.begin(t_ns)
        elif pim is None:
            pim = self.preintegrate(t_ns)
        kf = _Keyframe(int(t_ns), int(row), pim if self.n_keyframes else None)
        kf.odometry = odometry if self.n_keyframes else None
        k = self.n_keyframes
        self.n_keyframes += 1
        if not self.started:
            self.pending.append(kf)
            if k > 0:
                self.stream.integrate(self._cum_pim, self.pending[-2].t_ns, kf.t_ns)
                self._cum.append(self._cum_pim.predict(self._nav0, self._bias0))
            if row >= 0 or force:
                self.alignment = self._align(
                    self.pending, self._cum, self._static, self._rp, self._gyro_bias, force
                )
            if self.alignment is not None:
                self.alignment = self._start(self.pending, self.alignment)
                out, self.pending = self.pending, []
                self.last = out[-1]
                return out
            kf.step_ms = (time.perf_counter() - t_start) * 1e3
            return []
        assert self.last is not None  # noqa: S101
        self._step(k, self.last, kf)
        kf.step_ms = (time.perf_counter() - t_start) * 1e3
        self.last = kf
        return [kf]

    def force_start(self) -> list[_Keyframe]:
        """Before start-up: align with the buffered keyframes now (the end of a flight).

        Raises:
            AlignmentError: The buffered fixes do not give a heading.
        """
        if self.started or not self.pending:
            return []
        self.alignment = self._align(
            self.pending, self._cum, self._static, self._rp, self._gyro_bias, True
        )
        assert self.alignment is not None  # noqa: S101
        self.alignment = self._start(self.pending, self.alignment)
        out, self.pending = self.pending, []
        self.last = out[-1]
        return out

    def run(self, progress: bool) -> tuple[list[_Keyframe], Alignment, int]:
        stream, cfg = self.stream, self.cfg
        times, rows = keyframe_schedule(
            self.fixes.t_ns, stream.t0_ns, stream.t1_ns, cfg.keyframe_dt_s
        )
        dropped = len(self.fixes) - int(np.count_nonzero(rows >= 0))
        if dropped:
            logger.warning("%d fixes lie outside the IMU's time span and are not used", dropped)
        if not len(times):
            raise AlignmentError("no fix lies within the IMU's time span")
        kfs: list[_Keyframe] = []
        bar = tqdm(total=len(times), desc="fuse", unit="kf", disable=not progress, leave=False)
        for k in range(len(times)):
            done = self.push(int(times[k]), int(rows[k]), force=k == len(times) - 1)
            kfs.extend(done)
            bar.update(len(done))
        bar.close()
        if self.alignment is None:
            raise AlignmentError("could not find the initial heading")
        return kfs, self.alignment, dropped

    def smooth(self, kfs: list[_Keyframe]) -> float:
        """Offline: batch LM over every factor from the online states; replaces the states."""
        t_start = time.perf_counter()
        values = gtsam.Values()
        for k, kf in enumerate(kfs):
            assert kf.state is not None and kf.bias is not None  # noqa: S101
            values.insert(self._values(k, kf.state, kf.bias))
            if self.offset:
                values.insert(A(k), 0.0)  # linear in it
        batch = BatchBackend(self.cfg.batch)
        batch.add(self.graph, values)
        batch.update()
        est = batch.estimate()
        for k, kf in enumerate(kfs):
            kf.state = gtsam.NavState(est.atPose3(X(k)), est.atVector(V(k)))
            kf.bias = est.atConstantBias(B(k))
            kf.cov_pose = batch.marginal_covariance(X(k))
        self.batch_recoveries = batch.recoveries
        return time.perf_counter() - t_start


def fuse_fixes(
    imu: ImuBlock,
    fixes: FixTable,
    altitude: AltitudeBlock | None,
    imu_noise: ImuNoise,
    mode: str = "online",
    keyframe_dt_s: float | None = None,
    config: FuseConfig | None = None,
    body_T_imu: npt.ArrayLike | None = None,
    progress: bool = False,
) -> FusionResult:
    """Fuse fixes with the IMU (and altitude) into a trajectory with covariances.

    Args:
        imu: IMU samples (IMU frame; the body frame unless `body_T_imu` says otherwise).
        fixes: Position fixes in the flight's world frame (ENU).
        altitude: World z of the body from a barometer or altimeter, or None.
        imu_noise: The IMU's continuous-time noise model.
        mode: "online" (causal, the online back end) or "offline" (batch smoothing).
        keyframe_dt_s: Overrides `FuseConfig.keyframe_dt_s` [s].
        config: Everything else.
        body_T_imu: Pose of the IMU in the body frame, 4x4 (EuRoC T_BS); None: identity.
        progress: Show a progress bar.

    Returns:
        The states at every keyframe from the first fix to the end of the IMU.

    Raises:
        ValueError: A bad mode or setting.
        AlignmentError: No fix in the IMU's span, or the heading could not be found.
        factors.errors.IndeterminateSystemError: GTSAM could not solve even after recovery.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    cfg = config or FuseConfig()
    if keyframe_dt_s is not None:
        cfg = replace(cfg, keyframe_dt_s=keyframe_dt_s)
    extrinsic = None
    if body_T_imu is not None:
        m = np.asarray(body_T_imu, dtype=np.float64).reshape(4, 4)
        extrinsic = gtsam.Pose3(m)
    fuser = _Fuser(imu, fixes, altitude, imu_noise, cfg, extrinsic)
    kfs, alignment, dropped = fuser.run(progress)
    smoothing_s = 0.0
    recoveries = list(fuser.backend.recoveries)
    if mode == "offline":
        smoothing_s = fuser.smooth(kfs)
        recoveries += fuser.batch_recoveries
    return _result(kfs, mode, alignment, recoveries, dropped, smoothing_s)


def _result(
    kfs: list[_Keyframe],
    mode: str,
    alignment: Alignment,
    recoveries: list[str],
    dropped: int,
    smoothing_s: float,
) -> FusionResult:
    n = len(kfs)
    poses = np.zeros((n, 4, 4))
    vel, ba, bg = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    cov = np.zeros((n, 3, 3))
    yaw_sigma = np.zeros(n)
    for k, kf in enumerate(kfs):
        assert kf.state is not None and kf.bias is not None and kf.cov_pose is not None  # noqa: S101
        pose = kf.state.pose()
        poses[k] = pose.matrix()
        vel[k] = kf.state.velocity()
        ba[k] = kf.bias.accelerometer()
        bg[k] = kf.bias.gyroscope()
        cov[k] = position_cov_enu(pose, kf.cov_pose)
        yaw_sigma[k] = math.sqrt(max(0.0, float(xyyaw_cov_enu(pose, kf.cov_pose)[2, 2])))
    return FusionResult(
        t_ns=np.array([kf.t_ns for kf in kfs], np.int64),
        world_T_body=poses,
        velocity_world_mps=vel,
        bias_accel_mps2=ba,
        bias_gyro_radps=bg,
        cov_enu_m2=cov,
        yaw_sigma_rad=yaw_sigma,
        fix_index=np.array([kf.fix for kf in kfs], np.int64),
        fix_accepted=np.array([kf.accepted for kf in kfs], bool),
        gate_d2=np.array([kf.gate_d2 for kf in kfs]),
        step_ms=np.array([kf.step_ms for kf in kfs]),
        mode=mode,
        alignment=alignment,
        recoveries=tuple(recoveries),
        dropped_fixes=dropped,
        smoothing_s=smoothing_s,
    )
