"""Settings of the fuser and its start-up (`geonav.nav.navigator_config` adds the navigator's).

Every setting has a default and a unit; `geonav nav --config FILE.toml` reads them (tables
named as the fields: ``[fuse]``, ``[fuse.alignment]``, ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from factors.backend import BatchConfig, FixedLagConfig, IsamConfig
from factors.noise_models import ROBUST_LOSSES

MODES = ("online", "offline")
"""What the navigator and `geonav.nav.fix_stream.fuse_fixes` can do."""
ONLINE_BACKENDS = ("fixed_lag", "isam2")
"""Online back ends."""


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
    gyro_bias_sigma_radps: float = 0.1
    """Prior sigma on the initial gyro bias of a start that is not static, per axis, at least
    (the IMU's turn-on sigma where larger; a static start measures it) [rad/s]."""
    retry_min_s: float = 1.0
    """The start-up is solved again after at least this much more data [s] ..."""
    retry_fraction: float = 0.25
    """... and, before the heading is known, once the buffer has grown by this fraction [-]."""
    max_startup_s: float = 120.0
    """A start-up not consistent after buffering this long is taken as it is, reported
    inconsistent [s]."""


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
    """Chi-square gate of each fix against the prediction (online); None: no gate. A fix
    outside it is never used, however long the rejections last or however well the
    rejected fixes agree with each other: a prediction whose covariance is honest grows
    until a right fix falls inside, and a consistent alias (another place's views, a
    wrong map) agrees with itself too."""
    startup_hold_s: float = 30.0
    """The fixed-lag smoother marginalizes nothing until this long after the start-up [s]:
    the biases and attitude the start-up found still move, and a variable marginalized
    keeps its linearization point."""
    restart_inflation: float = 2.0
    """When GTSAM fails in the online smoother, it restarts from the last solved keyframe
    under priors with its marginal covariance times this (variance) [-]
    (`geonav.nav.solver_restart`)."""
    unobserved_z_sigma_m: float = 100.0
    """Without an altitude stream, a keyframe whose fix gives no z gets a loose altitude
    factor at the start's z with this sigma [m]: the IMU's vertical channel alone runs
    away, and the horizontal estimate with it once the solver's numbers go (2-D fixes over
    a simulated hour: z at 12 km, its sigma 135 km, the position hundreds of metres off)."""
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
    covers the drift over the lag (0.06 m in 10 s at 0.02 m/sqrt(s)); docs/results.md
    has why the state stays offline."""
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
        if not (math.isfinite(self.startup_hold_s) and self.startup_hold_s >= 0):
            raise ValueError(f"startup_hold_s must be >= 0, got {self.startup_hold_s!r}")
        if not (math.isfinite(self.restart_inflation) and self.restart_inflation >= 1):
            raise ValueError(f"restart_inflation must be >= 1, got {self.restart_inflation!r}")
        for name in (
            "altitude_sigma_m",
            "altitude_noise_m",
            "altitude_offset_sigma_m",
            "unobserved_z_sigma_m",
        ):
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
