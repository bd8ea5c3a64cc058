"""Settings of the navigator and a start pose to search around.

Every setting has a default and a unit; `geonav nav --config FILE.toml` reads them (tables
named as the fields: ``[fuse]``, ``[localizer]``, ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from geonav.localize.calibration_views import DEROTATE_SIGMA_DEG
from geonav.localize.config import LocalizerConfig
from geonav.nav.config import FuseConfig
from geonav.nav.integrity import IntegrityConfig


@dataclass(frozen=True, slots=True)
class StartPose:
    """A given initial position (and its uncertainty) to search for the first fix around."""

    world_xy: tuple[float, float]
    """Position in the world frame [m]."""
    sigma_m: float = 10.0
    """Standard deviation of each coordinate [m]."""
    yaw_rad: float | None = None
    """Initial heading (world, counter-clockwise from east) [rad]; None: unknown. With a
    heading the navigator starts at the first frame on the IMU from this pose (at rest
    or hovering: zero initial velocity), and takes fixes only once a consensus of them
    agrees with the IMU's prediction; without one it waits for a start-up consensus."""
    yaw_sigma_rad: float = math.radians(10.0)
    """Standard deviation of `yaw_rad` [rad]."""

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in self.world_xy):
            raise ValueError(f"start position must be finite, got {self.world_xy}")
        if not (math.isfinite(self.sigma_m) and self.sigma_m > 0):
            raise ValueError(f"start sigma must be > 0, got {self.sigma_m}")
        if self.yaw_rad is not None and not math.isfinite(self.yaw_rad):
            raise ValueError(f"start heading must be finite, got {self.yaw_rad}")
        if not (math.isfinite(self.yaw_sigma_rad) and self.yaw_sigma_rad > 0):
            raise ValueError(f"start heading sigma must be > 0, got {self.yaw_sigma_rad}")


@dataclass(frozen=True, slots=True)
class NavigatorConfig:
    """Settings of the navigator."""

    fuse: FuseConfig = field(default_factory=FuseConfig)
    """The graph: back end, gate, robust loss, altitude, start-up."""
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    """The kernel localizer (its window_half_m is the fine window)."""
    integrity: IntegrityConfig = field(default_factory=IntegrityConfig)
    """Which fixes are believed (consensus, agreement) and the frames' status."""
    cov_scale: float | None = None
    """Scale of the fixes' position covariance; None: the map's calibration (1 without)."""
    yaw_var_scale: float | None = None
    """Scale of the fixes' heading variance; None: the map's calibration (1 without)."""
    min_std_m: float = 0.05
    """Floor on a fix's position sigma after scaling [m]."""
    min_std_yaw_rad: float = math.radians(0.2)
    """Floor on a fix's heading sigma after scaling [rad]."""
    search_sigmas: float = 3.0
    """Search the reference window out to this many predicted along-track sigmas [-]."""
    max_search_half_m: float = 150.0
    """Longest half length of the coarse search [m], for the paper's map (times the map's
    `geonav.localize.config.map_scale` when `localizer.scale_to_map`)."""
    widen_after_frames: int = 20
    """After this many frames in a row whose image gave no used fix (the localizer found
    none, or the integrity checks or the gate refused it; frames without an image do not
    count) the searched stretch doubles, and again after as many more, whatever the
    predicted sigma says [-]."""
    max_speed_mps: float = 25.0
    """Fastest the vehicle moves: start-up consistency and search growth [m/s]."""
    fix_decorrelation_per_m: tuple[float, float] | None = None
    """(a, c): the correlated part of consecutive fixes' errors correlates as exp(-x),
    x = a |da| + c |dc|, da and dc the motion along and across the path between them
    [1/m]; None: the map's calibration (`geonav.localize.calibration`, measured on rendered
    sequences), else 1 / `FIX_CORRELATION_M` both. Flying straight at a constant offset
    from the path, or hovering, x is small (the same grid phase, a similar error)."""
    fix_coloured_fraction: float | None = None
    """The correlated part of a fix's error variance (the rest is white) [-]; None: the
    map's calibration, else `FIX_COLOURED_FRACTION`."""
    fix_rho_max: float = 0.9
    """Largest correlation of a fix's error state with the previous one [-]."""
    fix_view_fraction: float | None = None
    """The part of a fix's error variance that views from nearly the same pose share
    beyond the correlated part (part of what is otherwise taken as white); carried as a
    second error state that decorrelates over `fix_view_length_m` of motion: at rest,
    repeated views repeat their error. None: the map's calibration
    (`FixCalibration.view_fraction`, measured on pairs of views), else 0 (no view
    state) [-]."""
    fix_view_length_m: float | None = None
    """Motion over which the view part decorrelates: rho = exp(-moved / this) [m]. None:
    the map's calibration, else `FIX_VIEW_LENGTH_M`."""
    fix_view_rho_max: float = 0.999
    """Largest correlation of a fix's view state with the previous one [-]."""
    fix_inflation_max: float = 50.0
    """Largest factor on a fix's heading variance for its correlation with its predecessors
    (`geonav.localize.error_model.fix_kappa`) [-]."""
    scale_to_map_altitude: bool = True
    """Magnify each live image by the predicted altitude over the map's before localizing
    it (`Localizer.localize`'s `altitude_m`): a view from 0.5 m higher at 40 m is 1.25%
    smaller, which biases the fix."""
    heading_altitude_coupling: bool = True
    """Take a fix's heading as erring by k (z_ref - z) with the body's altitude z, z_ref
    the one its image was magnified to (`factors.kernel_pose.heading_with_altitude`), k
    from the map's calibration (`FixCalibration.yaw_per_altitude_rad_per_m`; without it,
    independent headings). The heading search reads a scale error as a turn (on turku,
    0.7 deg per metre at 40 m), and a flight's altitude errs slowly, so its headings err
    together."""
    fix_z_sigma_m: float = 3.0
    """Without an altitude stream, each fix also says z = the map's altitude with this sigma
    [m] (the references were rendered from there): otherwise z is unobserved, and its
    growing variance leaks into the horizontal covariance through roll and pitch."""
    derotate: bool = True
    """Turn the live image by the predicted heading's offset from the references' heading
    before localizing: the path tangent (in turns the two differ), or the map's constant
    heading (`GridConfig.heading_deg`: an area map's tracks)."""
    heading_dither_deg: float = DEROTATE_SIGMA_DEG
    """Add N(0, this) to each de-rotation (a fresh draw per frame, seeded: runs repeat)
    [deg]; 0: none. The heading search resolves about half a degree (the paper's
    estimator moves in half steps of its 1 deg rotations), and a flight's predicted
    heading errs slowly, by about 0.1 deg: de-rotated by it, consecutive views fall on
    the same step and their headings err together. A dither larger than that error makes
    them err independently (subtractive dither: the fix's heading includes the turn it
    was given), as the calibration's views are taken (`DEROTATE_SIGMA_DEG`)."""
    derotate_max_sigma_rad: float = math.radians(3.0)
    """... only while the predicted heading's sigma is below this [rad] ..."""
    derotate_max_rad: float = math.radians(45.0)
    """... and the offset is at most this [rad]."""
    start_search_frames: int = 20
    """With a start pose: frames without a fix before the whole map is searched [-]."""
    tilt_from_image: bool = True
    """A camera fixed to the body also measures the body's tilt: its image, levelled under
    the prediction, aligned to the orthophoto rendered at its fix
    (`geonav.imaging.tilt.TiltMeter`), enters as an attitude factor on the fix's keyframe.
    Without it a fixed camera's fix moves with every error of the predicted tilt (0.7 m
    per degree at 40 m), which the IMU alone separates from an accelerometer bias only
    in turns."""
    tilt_every_s: float = 0.5
    """At most one tilt measurement per this long [s]."""
    vo: bool = True
    """Measure each keyframe's horizontal motion from the previous frame's image
    (`geonav.nav.visual_odometry`): the ground against itself, whatever the map's date.
    A camera fixed to the body has its previous frame levelled again under its keyframe's
    solved attitude (`OdometryTrack`'s `warp`)."""
    vo_sigma_px: float = 0.05
    """Standard deviation of a frame-to-frame shift, per axis [px] (beside a 1% scale
    error, `geonav.nav.visual_odometry.VO_SCALE_SIGMA`)."""
    map_bias_sigma_m: float = 0.0
    """The map's registration error against the world, per horizontal axis [m]: one
    offset for the whole flight (an orthophoto's georeferencing, the shift between two
    dates' imagery). The graph estimates the body in the map's frame, where the fixes
    are unbiased; nothing else it holds observes that offset, so its variance is added
    to the reported position covariance (`NavFrame.cov_enu_m2`). 0 for a map flown on its
    own date; a cross-date model sets it (`CrossDateModel.bias_sigma_m`)."""

    def __post_init__(self) -> None:
        for name in (
            "search_sigmas",
            "max_search_half_m",
            "max_speed_mps",
            "tilt_every_s",
            "vo_sigma_px",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not (math.isfinite(self.map_bias_sigma_m) and self.map_bias_sigma_m >= 0):
            raise ValueError(f"map_bias_sigma_m must be >= 0, got {self.map_bias_sigma_m}")
        if self.widen_after_frames < 1:
            raise ValueError(f"widen_after_frames must be >= 1, got {self.widen_after_frames}")
        for name in ("cov_scale", "yaw_var_scale"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0 or None, got {v}")
        if not (math.isfinite(self.heading_dither_deg) and self.heading_dither_deg >= 0):
            raise ValueError(f"heading_dither_deg must be >= 0, got {self.heading_dither_deg}")
        if self.fix_view_length_m is not None and not (
            math.isfinite(self.fix_view_length_m) and self.fix_view_length_m > 0
        ):
            raise ValueError(f"fix_view_length_m must be > 0 or None, got {self.fix_view_length_m}")
        for name in ("fix_view_fraction", "fix_view_rho_max"):
            v = getattr(self, name)
            if v is not None and not 0.0 <= v < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {v}")
