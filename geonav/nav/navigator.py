"""The navigator: the graph's prediction drives the kernel localizer, frame by frame.

Per camera frame (`Navigator.step`):

1. preintegrate the IMU since the last keyframe and predict the state and its (x, y, yaw)
   covariance (`geonav.nav.fuser`'s fuser, the same factors as ``geonav nav --fixes``);
2. choose the reference window from the prediction: the paper's +-4 m along track around
   the predicted station while the prediction is good; when `search_sigmas` along-track
   sigmas reach past the window, a coarse search over +-(search_sigmas sigma + 4 m)
   first finds the best reference, and the +-4 m window is centred on it (after a
   blackout, a bad start, a run of rejected fixes);
3. localize (`geonav.localize.localizer.Localizer`): a fix with the paper's weight covariance times
   the map's calibrated scale (`geonav.localize.calibration`), or a status that says why not;
4. gate the fix against the prediction (chi-square) and add the kernel pose factor, the
   CombinedImuFactor, the visual odometry between this frame and the last and the
   altitude factor; update the online back end (fixed-lag smoother); read the estimate.

Every frame gets a pose once the start-up has found one: with no fix (rejected, no image,
blackout) the keyframe has its IMU factor and the estimate coasts on the prediction.

Start-up. Without a start pose the first frames are searched over the whole map; with one
(`StartPose`), over +-(3 sigma + 4 m) of its station, widening with the time since the start
at `max_speed_mps` and falling back to the whole map after `start_search_frames` frames
without a fix. A fix becomes a start-up fix only if the next one agrees with it (within
what `max_speed_mps` allows): one wrong fix cannot seed the graph. The graph then starts as
``geonav nav --fixes`` does (roll and pitch from gravity, yaw from the fixes' headings,
the buffered keyframes solved together), and those first frames are reported with the
start-up solution.

Offline (`Navigator(keep_graph=True)` + `smooth`), the online pass makes the windows and
the gate decisions, then every factor is smoothed at once by batch Levenberg-Marquardt.

Faults (`Faults`) are injected here, for testing recovery: a camera blackout (frames whose
image is dropped) and wrong fixes (the frame localized in a window far from the
prediction, so that the localizer returns a confident fix somewhere else).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

from factors.imu import ImuNoise
from factors.noise_models import position_cov_enu, xyyaw_cov_enu
from geonav.errors import GeonavError
from geonav.geo.path import PathPolyline
from geonav.localize.calibration import (
    DEROTATE_SIGMA_DEG,
    fix_kappa,
    stored_calibration,
    turn_factor,
)
from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.localize.localizer import Localizer, LocalizerConfig
from geonav.nav.fuser import FuseConfig, GrowingFixes, _Fuser, _Keyframe
from geonav.nav.visual_odometry import VoConfig, estimate_motion
from geonav.records import AltitudeBlock, ImuBlock
from geonav.refmap.store import ReferenceMap

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

NAV_RECORD_VERSION = 1
"""Version of `NavFrame.to_json`."""
FIX_COLOURED_FRACTION = 0.9
"""Correlated part of the fix error for maps calibrated without sequences [-]."""
Scaled = tuple[FloatArray, float, float, float, float]
"""A fix as the graph takes it: xy cov, yaw, yaw sigma, rho_prev, rho_view."""
DITHER_SEED = 2024
"""Seed of the de-rotation dither (`NavigatorConfig.heading_dither_deg`)."""
FIX_VIEW_LENGTH_M = 0.1
"""Motion over which the view part of a fix's error decorrelates, for maps calibrated
without view pairs [m]."""
FIX_CORRELATION_M = 0.3
"""Fix error correlation length for maps calibrated without sequences [m] (the lag-one
correlation of fix errors half a metre apart is 0.1-0.4 on the demo and turku flights)."""


@dataclass(frozen=True, slots=True)
class StartPose:
    """A given initial position (and its uncertainty) to search for the first fix around."""

    world_xy: tuple[float, float]
    """Position in the world frame [m]."""
    sigma_m: float = 10.0
    """Standard deviation of each coordinate [m]."""

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in self.world_xy):
            raise ValueError(f"start position must be finite, got {self.world_xy}")
        if not (math.isfinite(self.sigma_m) and self.sigma_m > 0):
            raise ValueError(f"start sigma must be > 0, got {self.sigma_m}")


@dataclass(frozen=True, slots=True)
class Faults:
    """Faults to inject (for testing recovery); the default injects none."""

    blackout_start_s: float | None = None
    """Camera blackout from this long after the first frame [s]; None: none."""
    blackout_s: float = 30.0
    """Length of the blackout [s]."""
    wrong_fix_fraction: float = 0.0
    """Fraction of the frames localized in a far-away window instead [-]."""
    wrong_fix_offset_m: float = 40.0
    """The far window is at least this far along the path from the prediction [m]."""
    seed: int = 0
    """Seed of the choice of wrong-fix frames."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.wrong_fix_fraction < 1.0:
            raise ValueError(f"wrong_fix_fraction must be in [0, 1), got {self.wrong_fix_fraction}")
        if self.blackout_start_s is not None and not (
            self.blackout_start_s >= 0 and self.blackout_s > 0
        ):
            raise ValueError("blackout start must be >= 0 s and its length > 0 s")
        if not self.wrong_fix_offset_m > 0:
            raise ValueError(f"wrong_fix_offset_m must be > 0, got {self.wrong_fix_offset_m}")

    @property
    def any(self) -> bool:
        """Whether anything is injected."""
        return self.blackout_start_s is not None or self.wrong_fix_fraction > 0


@dataclass(frozen=True, slots=True)
class NavigatorConfig:
    """Settings of the navigator."""

    fuse: FuseConfig = field(default_factory=FuseConfig)
    """The graph: back end, gate, robust loss, altitude, start-up."""
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    """The kernel localizer (its window_half_m is the fine window)."""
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
    """Longest half length of the coarse search [m]."""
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
    repeated views repeat their error, and taken as white they made hovers overconfident
    (demo: hover NEES 17 online). None: the map's calibration
    (`FixCalibration.view_fraction`, measured on pairs of views), else 0 (no view
    state) [-]."""
    fix_view_length_m: float | None = None
    """Motion over which the view part decorrelates: rho = exp(-moved / this) [m]. None:
    the map's calibration, else `FIX_VIEW_LENGTH_M`."""
    fix_view_rho_max: float = 0.999
    """Largest correlation of a fix's view state with the previous one [-]."""
    fix_inflation_max: float = 50.0
    """Largest factor on a fix's covariance for its correlation (`fix_error_state`) [-]."""
    fix_rest_distance_m: float = 0.0
    """Leave a fix out while the predicted motion since the last used fix is below this,
    unless `fix_rest_interval_s` has passed [m]; 0 (the default): use every fix. At rest
    the views repeat and so do much of their errors, which the error model, calibrated
    on moving sequences, cannot know: hovers are overconfident offline (NEES 2.7 in the
    hovers of 18 turku flights, 4.9 over their first 5 s). Leaving them out brought the
    hovers to 2.0 offline, but 0.05 m cost accuracy (online RMSE 0.088 -> 0.095 m over
    the same flights) and, on the 2 m/s fault flight, the IMU's bias estimate before a
    30 s blackout (worst error in the dark 19.9 -> 23.8 m): repeated views still tell
    the graph that the vehicle stood still. The view error state (`fix_view_fraction`)
    models the repeats instead, where the map's calibration finds them."""
    fix_rest_interval_s: float = 1.0
    """At rest, use a fix at least this often, to hold the IMU's drift [s]."""
    scale_to_map_altitude: bool = True
    """Magnify each live image by the predicted altitude over the map's before localizing
    it (`Localizer.localize`'s `altitude_m`): a view from 0.5 m higher at 40 m is 1.25%
    smaller, which biases the fix. Measured on the demo map, a flight whose altitude
    wanders by up to 3 m: fused online RMSE 0.41 m and NEES 31 without, 0.12 m and 3.7
    with it [-]."""
    heading_altitude_coupling: bool = True
    """Take a fix's heading as erring by k (z_ref - z) with the body's altitude z, z_ref
    the one its image was magnified to (`factors.kernel_pose.heading_with_altitude`), k
    from the map's calibration (`FixCalibration.yaw_per_altitude_rad_per_m`; without it,
    independent headings). The heading search reads a scale error as a turn: on turku,
    0.7 deg per metre at 40 m, and a flight's altitude errs slowly, so its headings err
    together. Measured over 18 turku flights (`bench/turku_nav.py --monte-carlo 18`),
    the fused yaw NEES went from 3.59 online and 7.77 offline to 2.49 and 5.32 with the
    coupling (1.67 and 3.68 with the dither as well)."""
    fix_error_state: bool = True
    """Carry the fixes' correlated error as a Gauss-Markov state in the graph
    (`factors.fix_error`, rho = exp(-x) to the previous used fix). Otherwise, and always
    for the heading, a fix's variance is multiplied by the sum of its correlations with
    all its predecessors (`geonav.localize.calibration.fix_kappa`), which is right only for an
    infinitely long average (the estimate averages a few fixes: too cautious)."""
    fix_z_sigma_m: float = 3.0
    """Without an altitude stream, each fix also says z = the map's altitude with this sigma
    [m] (the references were rendered from there): otherwise z is unobserved, and its
    growing variance leaks into the horizontal covariance through roll and pitch."""
    derotate: bool = True
    """Turn the live image by the predicted heading's offset from the path tangent before
    localizing (the references look along the tangent; in turns the two differ)."""
    heading_dither_deg: float = DEROTATE_SIGMA_DEG
    """Add N(0, this) to each de-rotation (a fresh draw per frame, seeded: runs repeat)
    [deg]; 0: none. The heading search resolves about half a degree (the paper's
    estimator moves in half steps of its 1 deg rotations), and a flight's predicted
    heading errs slowly, by about 0.1 deg: de-rotated by it, consecutive views fall on
    the same step and their headings err together. A dither larger than that error makes
    them err independently (subtractive dither: the fix's heading includes the turn it
    was given), as the calibration's views are taken (`DEROTATE_SIGMA_DEG`). Over 18
    turku flights, with the coupling to the altitude: the fused yaw NEES 2.49 -> 1.67
    online and 5.32 -> 3.68 offline, its RMSE 0.109 -> 0.095 deg online."""
    derotate_max_sigma_rad: float = math.radians(3.0)
    """... only while the predicted heading's sigma is below this [rad] ..."""
    derotate_max_rad: float = math.radians(45.0)
    """... and the offset is at most this [rad]."""
    start_search_frames: int = 20
    """With a start pose: frames without a fix before the whole map is searched [-]."""
    visual_odometry: bool = False
    """Add a visual-odometry factor between consecutive frames with images (off by
    default: its covariance is overconfident, see the README's measurements)."""
    vo: VoConfig = field(default_factory=VoConfig)
    """Visual odometry settings."""
    vo_cov_scale: float = 4.0
    """Scale of the visual odometry covariance [-] (consecutive estimates share pixels;
    the factor is under a Huber loss as well)."""

    def __post_init__(self) -> None:
        for name in ("search_sigmas", "max_search_half_m", "max_speed_mps", "vo_cov_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        for name in ("cov_scale", "yaw_var_scale"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0 or None, got {v}")
        for name in ("fix_rest_distance_m", "fix_rest_interval_s", "heading_dither_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        if self.fix_view_length_m is not None and not (
            math.isfinite(self.fix_view_length_m) and self.fix_view_length_m > 0
        ):
            raise ValueError(f"fix_view_length_m must be > 0 or None, got {self.fix_view_length_m}")
        for name in ("fix_view_fraction", "fix_view_rho_max"):
            v = getattr(self, name)
            if v is not None and not 0.0 <= v < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {v}")


@dataclass(slots=True)
class NavFrame:
    """One camera frame's navigation record."""

    frame_index: int
    """Index of the frame in the flight's camera stream."""
    t_ns: int
    """Frame time [ns]."""
    fix: LocalizerFix | None = None
    """The localizer's result (any status); None: not localized (no image)."""
    fix_used: bool = False
    """The fix became a factor (OK, and passed the gate or the start-up check)."""
    gate_d2: float = math.nan
    """Squared Mahalanobis distance of the fix to the prediction (NaN: not gated)."""
    fix_inflation: float = math.nan
    """Factor on the fix's covariance for its correlation with the previous used fix."""
    fix_at_rest: bool = False
    """An OK fix left out because the vehicle has hardly moved since the last used one
    (`NavigatorConfig.fix_rest_distance_m`): it would repeat that fix's error."""
    image: str = "ok"
    """``ok``, ``blackout`` (injected) or why the image was unreadable."""
    fault: str = ""
    """``wrong_fix`` where a wrong fix was injected."""
    search: str = ""
    """How the window was chosen: ``prediction``, ``coarse``, ``start``, ``map``."""
    predicted_xy: FloatArray | None = None
    """The IMU prediction the window came from (world) [m]; None before start-up."""
    predicted_sigma_along_m: float = math.nan
    """Its along-track sigma [m]."""
    search_half_m: float = math.nan
    """Half length of the searched stretch of path [m]."""
    vo_ok: bool | None = None
    """Visual odometry to the previous frame: True used, False failed, None not tried."""
    world_T_body: FloatArray | None = None
    """Fused pose (4, 4); None: no pose yet."""
    velocity_world_mps: FloatArray | None = None
    """Fused velocity (3,) [m/s]."""
    cov_enu_m2: FloatArray | None = None
    """Fused position covariance, world ENU (3, 3) [m^2]."""
    yaw_sigma_rad: float = math.nan
    """Fused yaw sigma [rad]."""
    bias_accel_mps2: FloatArray | None = None
    """Accelerometer bias estimate (3,) [m/s^2]."""
    bias_gyro_radps: FloatArray | None = None
    """Gyro bias estimate (3,) [rad/s]."""
    timings_ms: dict[str, float] = field(default_factory=dict)
    """Per-stage wall time of the online step: predict, localize, vo, update, total [ms]."""

    @property
    def has_pose(self) -> bool:
        """True when the frame has a fused pose."""
        return self.world_T_body is not None

    def set_state(self, kf: _Keyframe) -> None:
        """Copy a solved keyframe's state and covariance."""
        assert kf.state is not None and kf.bias is not None and kf.cov_pose is not None  # noqa: S101
        pose = kf.state.pose()
        self.world_T_body = pose.matrix()
        self.velocity_world_mps = np.asarray(kf.state.velocity(), dtype=np.float64)
        self.cov_enu_m2 = position_cov_enu(pose, kf.cov_pose)
        self.yaw_sigma_rad = math.sqrt(max(0.0, float(xyyaw_cov_enu(pose, kf.cov_pose)[2, 2])))
        self.bias_accel_mps2 = np.asarray(kf.bias.accelerometer(), dtype=np.float64)
        self.bias_gyro_radps = np.asarray(kf.bias.gyroscope(), dtype=np.float64)

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (non-finite numbers are left for `json_safe`)."""

        def arr(a: FloatArray | None) -> Any:
            return None if a is None else np.asarray(a).tolist()

        T = self.world_T_body
        return {
            "version": NAV_RECORD_VERSION,
            "frame_index": self.frame_index,
            "t_ns": self.t_ns,
            "has_pose": self.has_pose,
            "world_t_body": None if T is None else T[:3, 3].tolist(),
            "yaw_rad": None if T is None else math.atan2(T[1, 0], T[0, 0]),
            "world_T_body": arr(T),
            "velocity_world_mps": arr(self.velocity_world_mps),
            "cov_enu_m2": arr(self.cov_enu_m2),
            "yaw_sigma_rad": self.yaw_sigma_rad,
            "bias_accel_mps2": arr(self.bias_accel_mps2),
            "bias_gyro_radps": arr(self.bias_gyro_radps),
            "image": self.image,
            "fault": self.fault,
            "search": self.search,
            "predicted_xy_m": arr(self.predicted_xy),
            "predicted_sigma_along_m": self.predicted_sigma_along_m,
            "search_half_m": self.search_half_m,
            "fix_used": self.fix_used,
            "gate_d2": self.gate_d2,
            "fix_inflation": self.fix_inflation,
            "fix_at_rest": self.fix_at_rest,
            "vo_ok": self.vo_ok,
            "timings_ms": dict(self.timings_ms),
            "fix": None if self.fix is None else self.fix.to_json(),
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> NavFrame:
        """Inverse of `to_json` (after `json_safe`: None for NaN)."""

        def arr(v: Any) -> FloatArray | None:
            return None if v is None else np.asarray(v, dtype=np.float64)

        def num(v: Any) -> float:
            return math.nan if v is None else float(v)

        version = int(d.get("version", NAV_RECORD_VERSION))
        if version > NAV_RECORD_VERSION:
            raise ValueError(f"nav record version {version} is newer than {NAV_RECORD_VERSION}")
        try:
            return cls(
                frame_index=int(d["frame_index"]),
                t_ns=int(d["t_ns"]),
                fix=None if d.get("fix") is None else LocalizerFix.from_json(d["fix"]),
                fix_used=bool(d["fix_used"]),
                gate_d2=num(d.get("gate_d2")),
                fix_inflation=num(d.get("fix_inflation")),
                fix_at_rest=bool(d.get("fix_at_rest", False)),
                image=str(d.get("image", "ok")),
                fault=str(d.get("fault", "")),
                search=str(d.get("search", "")),
                predicted_xy=arr(d.get("predicted_xy_m")),
                predicted_sigma_along_m=num(d.get("predicted_sigma_along_m")),
                search_half_m=num(d.get("search_half_m")),
                vo_ok=d.get("vo_ok"),
                world_T_body=arr(d.get("world_T_body")),
                velocity_world_mps=arr(d.get("velocity_world_mps")),
                cov_enu_m2=arr(d.get("cov_enu_m2")),
                yaw_sigma_rad=num(d.get("yaw_sigma_rad")),
                bias_accel_mps2=arr(d.get("bias_accel_mps2")),
                bias_gyro_radps=arr(d.get("bias_gyro_radps")),
                timings_ms={k: num(v) for k, v in d.get("timings_ms", {}).items()},
            )
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"malformed nav record: {exc!r}") from None


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class Navigator:
    """Navigates a flight frame by frame against a reference map.

    Args:
        refmap: An opened map with codes (`geonav map train`).
        imu: The flight's IMU samples (IMU frame).
        imu_noise: The IMU's noise model.
        altitude: Altitude (world z) stream, or None.
        config: Settings.
        body_T_imu: IMU pose in the body frame (EuRoC T_BS), or None for identity.
        start: A given start position, or None to search the whole map.
        faults: Faults to inject.
        keep_graph: Keep every factor for `smooth` (offline); False keeps memory bounded.
        threads: onnxruntime threads of the map's encoder.
        localizer: Use this localizer instead of the map's own.
    """

    def __init__(
        self,
        refmap: ReferenceMap,
        imu: ImuBlock,
        imu_noise: ImuNoise,
        altitude: AltitudeBlock | None = None,
        config: NavigatorConfig | None = None,
        body_T_imu: npt.ArrayLike | None = None,
        start: StartPose | None = None,
        faults: Faults | None = None,
        keep_graph: bool = False,
        threads: int = 1,
        localizer: Localizer | None = None,
    ) -> None:
        cfg = config or NavigatorConfig()
        self.config = cfg
        self.refmap = refmap
        self.start = start
        self.faults = faults or Faults()
        self.localizer = localizer or Localizer(refmap, config=cfg.localizer, threads=threads)
        path_xy = refmap.manifest.get("path", {}).get("world_xy")
        if path_xy is None:
            raise GeonavError(f"{refmap.root}: the map has no path (manifest 'path.world_xy')")
        self.path = PathPolyline.from_world_xy(np.asarray(path_xy, dtype=np.float64))
        stations = refmap.grid.station_m
        self._s_lo, self._s_hi = float(stations[0]), float(stations[-1])
        cal = stored_calibration(refmap)
        self.cov_scale = cfg.cov_scale or (cal.cov_scale if cal is not None else 1.0)
        yaw_cal = cal.yaw_var_scale if cal is not None else math.nan
        angles = tuple(float(a) for a in self.localizer.config.heading_angles_deg)
        if cal is not None and cal.heading_angles_deg and cal.heading_angles_deg != angles:
            logger.warning(
                "%s: the heading variance scale was calibrated with the heading search %s "
                "deg, this run searches %s deg: its yaw covariance may be off",
                refmap.root,
                ",".join(f"{a:g}" for a in cal.heading_angles_deg),
                ",".join(f"{a:g}" for a in angles),
            )
        self.yaw_per_z_rad_per_m = math.nan
        if cfg.heading_altitude_coupling and cal is not None:
            k, given = cal.yaw_per_altitude_rad_per_m, cal.yaw_var_scale_given_altitude
            if math.isfinite(k) and math.isfinite(given):
                self.yaw_per_z_rad_per_m, yaw_cal = k, given
        self.yaw_var_scale = cfg.yaw_var_scale or (yaw_cal if math.isfinite(yaw_cal) else 1.0)
        model = (math.nan, math.nan, math.nan)
        if cal is not None:
            model = (
                cal.decorrelation_along_per_m,
                cal.decorrelation_cross_per_m,
                cal.coloured_fraction,
            )
        if not all(math.isfinite(r) for r in model):  # calibrated before sequences were
            model = (1.0 / FIX_CORRELATION_M, 1.0 / FIX_CORRELATION_M, FIX_COLOURED_FRACTION)
        self.fix_decorrelation_per_m = cfg.fix_decorrelation_per_m or model[:2]
        self.fix_coloured_fraction = cfg.fix_coloured_fraction or model[2]
        self.turn_scale_rad = cal.turn_scale_rad if cal is not None else math.nan
        view_cal = (cal.view_fraction, cal.view_length_m) if cal is not None else (0.0, math.nan)
        self.fix_view_fraction = (
            cfg.fix_view_fraction
            if cfg.fix_view_fraction is not None
            else (view_cal[0] if math.isfinite(view_cal[0]) else 0.0)
        )
        self.fix_view_length_m = cfg.fix_view_length_m or (
            view_cal[1] if math.isfinite(view_cal[1]) and view_cal[1] > 0 else FIX_VIEW_LENGTH_M
        )
        extrinsic = None
        if body_T_imu is not None:
            extrinsic = gtsam.Pose3(np.asarray(body_T_imu, dtype=np.float64).reshape(4, 4))
        if altitude is not None and not len(altitude.t_ns):
            altitude = None
        self._fix_z = (math.nan, math.nan)
        if altitude is None:
            self._fix_z = (float(refmap.altitude_m), cfg.fix_z_sigma_m)
        self.fixes = GrowingFixes()
        fuse_cfg = replace(
            cfg.fuse,
            fix_coloured_fraction=self.fix_coloured_fraction,
            fix_view_fraction=self.fix_view_fraction,
        )
        self.fuser = _Fuser(imu, self.fixes, altitude, imu_noise, fuse_cfg, extrinsic, keep_graph)
        self.keep_graph = keep_graph
        self._keyframes: list[_Keyframe] = []  # all solved keyframes (offline only)
        self._waiting: dict[int, NavFrame] = {}  # pushed, not solved yet (start-up)
        self._held: NavFrame | None = None  # the candidate first fix's frame
        self._prev_image: tuple[int, npt.NDArray[np.uint8]] | None = None
        self._first_t_ns: int | None = None
        self._misses = 0  # frames without a usable fix since start / last fix
        self._rng = np.random.default_rng(self.faults.seed)
        self._dither_rng = np.random.default_rng(DITHER_SEED)
        self._last_pushed_ns: int | None = None
        self._last_fix: LocalizerFix | None = None  # the newest fix given to the graph
        self._last_used_ns: int | None = None  # time of the newest fix the graph took

    # -- windows ----------------------------------------------------------------------------

    def _window(
        self, t_ns: int, pred: Any | None
    ) -> tuple[float, float, str, FloatArray | None, float, float]:
        """(station, search half length, how, predicted xy, along sigma, yaw offset)."""
        cfg = self.config
        half = cfg.localizer.window_half_m
        whole = 0.5 * (self._s_hi - self._s_lo) + half
        middle = 0.5 * (self._s_lo + self._s_hi)
        if pred is not None:
            state, cov, _ = pred
            xy = np.asarray(state.pose().translation(), dtype=np.float64)[:2]
            station = float(self.path.project(xy[None])[0][0])
            tangent = float(self.path.tangent_yaw_at(station)[0])
            u = np.array([math.cos(tangent), math.sin(tangent)])
            sigma = math.sqrt(max(0.0, float(u @ cov[0:2, 0:2] @ u)))
            reach = cfg.search_sigmas * sigma
            offset = 0.0
            if cfg.derotate and math.sqrt(max(0.0, float(cov[2, 2]))) < cfg.derotate_max_sigma_rad:
                rot = state.pose().rotation().matrix()
                yaw = math.atan2(rot[1, 0], rot[0, 0])
                offset = math.remainder(yaw - tangent, 2 * math.pi)
                offset = offset if abs(offset) <= cfg.derotate_max_rad else 0.0
            if reach + 1.0 <= half:
                return station, half, "prediction", xy, sigma, offset
            return station, min(cfg.max_search_half_m, reach + half), "coarse", xy, sigma, offset
        if self.start is not None and self._misses < cfg.start_search_frames:
            xy = np.asarray(self.start.world_xy, dtype=np.float64)
            station = float(self.path.project(xy[None])[0][0])
            dt = 0.0 if self._first_t_ns is None else (t_ns - self._first_t_ns) * 1e-9
            reach = 3.0 * self.start.sigma_m + cfg.max_speed_mps * dt
            return station, min(cfg.max_search_half_m, reach + half), "start", None, math.nan, 0.0
        return middle, whole, "map", None, math.nan, 0.0

    def _far_station(self, station: float) -> float:
        off = self.faults.wrong_fix_offset_m
        sign = 1.0 if self._rng.random() < 0.5 else -1.0
        for s in (station + sign * off, station - sign * off):
            if self._s_lo <= s <= self._s_hi:
                return s
        return self._s_lo if station - self._s_lo > self._s_hi - station else self._s_hi

    # -- fixes --------------------------------------------------------------------------------

    def _decorrelation(self, t_ns: int, pred: Any | None) -> float | None:
        """Decorrelation of a fix now from the previous used fix, or None (unknown).

        x = a |da| + c |dc| for the motion since then, along and across the path at the
        predicted station (`fix_decorrelation_per_m`).
        """
        motion = self._motion(t_ns, pred)
        if motion is None:
            return None
        a, c = self.fix_decorrelation_per_m
        return a * abs(motion[0]) + c * abs(motion[1])

    def _motion(self, t_ns: int, pred: Any | None) -> tuple[float, float] | None:
        """Predicted motion (along, across the path) since the last used fix [m], or None."""
        if pred is None or self._last_used_ns is None:
            return None
        v = np.asarray(pred[0].velocity(), dtype=np.float64)[:2]
        xy = np.asarray(pred[0].pose().translation(), dtype=np.float64)[:2]
        station, _ = self.path.project(xy)
        tangent = float(self.path.tangent_yaw_at(station)[0])
        dt = (t_ns - self._last_used_ns) * 1e-9
        da = dt * (math.cos(tangent) * v[0] + math.sin(tangent) * v[1])
        dc = dt * (-math.sin(tangent) * v[0] + math.cos(tangent) * v[1])
        return da, dc

    def _at_rest(self, t_ns: int, pred: Any | None) -> bool:
        """Hardly moved since the last used fix, and it is recent (`fix_rest_distance_m`)."""
        cfg = self.config
        motion = self._motion(t_ns, pred)
        if motion is None or math.hypot(*motion) >= cfg.fix_rest_distance_m:
            return False
        assert self._last_used_ns is not None  # noqa: S101
        return (t_ns - self._last_used_ns) * 1e-9 < cfg.fix_rest_interval_s

    def _kappa(self, x: float | None) -> float:
        """`fix_kappa`, capped at `fix_inflation_max`; 1 for an unknown x."""
        if x is None:
            return 1.0
        return min(self.config.fix_inflation_max, fix_kappa(x, self.fix_coloured_fraction))

    def _scaled(
        self, fix: LocalizerFix, x: float | None = None, moved_m: float | None = None
    ) -> Scaled | None:
        """The fix as the graph takes it (xy cov, yaw, yaw sigma, rho_prev, rho_view) or None.

        None when it cannot be used. `x` is its decorrelation from the previous used fix
        (`_decorrelation`), `moved_m` the predicted distance from it (None: unknown). The
        view part of the error is chained with rho_view = exp(-moved / `view_length_m`)
        (0 when unknown; NaN without the view model). The position covariance grows with
        the de-rotation angle (`geonav.localize.calibration.turn_factor`). With `fix_error_state`
        the position's correlation is carried as a state (rho_prev = min(exp(-x),
        `fix_rho_max`), 0 when unknown); otherwise, and always for the heading, the
        variance is multiplied by the sum of the correlations with its predecessors
        (`_kappa`; rho_prev NaN).
        """
        cfg = self.config
        kappa = self._kappa(x)
        if cfg.fix_error_state:
            inflation, rho = 1.0, (0.0 if x is None else min(cfg.fix_rho_max, math.exp(-x)))
        else:
            inflation, rho = kappa, math.nan
        turn = turn_factor(float(fix.yaw_offset_rad), self.turn_scale_rad)
        cov = inflation * turn * self.cov_scale * np.asarray(fix.cov_xy_m2, dtype=np.float64)
        cov = 0.5 * (cov + cov.T)
        w, v = np.linalg.eigh(cov)
        if not np.all(np.isfinite(w)):
            return None
        cov = (v * np.maximum(w, cfg.min_std_m**2)) @ v.T
        yaw, std_yaw = float(fix.yaw_rad), float(fix.std_yaw_rad)
        if math.isfinite(yaw) and math.isfinite(std_yaw):
            std_yaw = max(
                cfg.min_std_yaw_rad,
                std_yaw * math.sqrt(kappa * self.yaw_var_scale),
            )
        else:
            yaw, std_yaw = math.nan, math.nan
        rho_view = math.nan
        if cfg.fix_error_state and self.fix_view_fraction > 0:
            rho_view = 0.0
            if moved_m is not None:
                rho_view = min(cfg.fix_view_rho_max, math.exp(-moved_m / self.fix_view_length_m))
        return cov, yaw, std_yaw, rho, rho_view

    def _consistent(self, a: LocalizerFix, b: LocalizerFix) -> bool:
        """Could the vehicle have been at fix a and then at fix b?"""
        dt = abs(b.t_ns - a.t_ns) * 1e-9
        sa = float(np.sqrt(np.max(np.diag(a.cov_xy_m2)) * self.cov_scale))
        sb = float(np.sqrt(np.max(np.diag(b.cov_xy_m2)) * self.cov_scale))
        d = float(np.hypot(*(a.world_xy - b.world_xy)))
        return d <= self.config.max_speed_mps * dt + 3.0 * (sa + sb) + 1.0

    # -- the step -------------------------------------------------------------------------------

    def step(
        self, t_ns: int, image_u8: npt.NDArray[np.uint8] | None, frame_index: int, why: str = ""
    ) -> list[NavFrame]:
        """Navigate one camera frame.

        Args:
            t_ns: Frame time, after the previous frame's [ns].
            image_u8: The greyscale image at the map camera's size, or None (unreadable).
            frame_index: The frame's index in the flight.
            why: Why the image is None (recorded).

        Returns:
            The frames whose pose became known with this step, in time order: usually this
            one; at start-up, the buffered ones with the start-up solution; frames that come
            before the first fix are returned without a pose.
        """
        t_start = time.perf_counter()
        tm: dict[str, float] = {}
        t_ns = int(t_ns)
        if self._last_pushed_ns is not None and t_ns <= self._last_pushed_ns:
            raise ValueError(f"frame times must increase: {t_ns} after {self._last_pushed_ns}")
        if self._first_t_ns is None:
            self._first_t_ns = t_ns
        nf = NavFrame(frame_index=int(frame_index), t_ns=t_ns)
        faults = self.faults
        if image_u8 is None:
            nf.image = why or "unreadable"
        elif faults.blackout_start_s is not None:
            rel = (t_ns - self._first_t_ns) * 1e-9
            if faults.blackout_start_s <= rel < faults.blackout_start_s + faults.blackout_s:
                nf.image, image_u8 = "blackout", None
        out: list[NavFrame] = []
        if self.fuser.started:
            self._bridge(t_ns)

        # 1. predict
        ta = time.perf_counter()
        pred = self.fuser.predict(t_ns) if self.fuser.started else None
        tm["predict"] = _ms(ta)

        # 2. window, 3. localize
        station, search_half, how, pred_xy, sigma_along, yaw_offset = self._window(t_ns, pred)
        cfg = self.config
        if pred is not None and cfg.derotate and cfg.heading_dither_deg > 0:
            yaw_offset += math.radians(cfg.heading_dither_deg) * float(self._dither_rng.normal())
        nf.search, nf.predicted_xy, nf.predicted_sigma_along_m = how, pred_xy, sigma_along
        nf.search_half_m = search_half
        ta = time.perf_counter()
        if image_u8 is not None:
            if faults.wrong_fix_fraction > 0 and self._rng.random() < faults.wrong_fix_fraction:
                nf.fault = "wrong_fix"
                nf.fix = self.localizer.localize(image_u8, self._far_station(station), t_ns)
            else:
                alt = None
                if pred is not None and self.config.scale_to_map_altitude:
                    alt = float(pred[0].pose().z())
                nf.fix = self.localizer.localize(
                    image_u8, station, t_ns, search_half, yaw_offset, altitude_m=alt
                )
        tm["localize"] = _ms(ta)
        scaled = None
        if nf.fix is not None and nf.fix.status is FixStatus.OK:
            x = self._decorrelation(t_ns, pred)
            nf.fix_inflation = self._kappa(x)
            motion = self._motion(t_ns, pred)
            scaled = self._scaled(nf.fix, x, None if motion is None else math.hypot(*motion))
            if scaled is not None and self._at_rest(t_ns, pred):
                nf.fix_at_rest, scaled = True, None

        # visual odometry to the previous frame, when that frame is the previous keyframe
        ta = time.perf_counter()
        odometry = None
        if (
            self.config.visual_odometry
            and image_u8 is not None
            and self._prev_image is not None
            and self._prev_image[0] == self._last_pushed_ns
        ):
            alt = self.refmap.altitude_m
            if pred is not None:
                alt = float(np.clip(pred[0].pose().z(), 5.0, 500.0))
            res = estimate_motion(
                self._prev_image[1], image_u8, alt, self.refmap.camera, self.config.vo
            )
            nf.vo_ok = res.ok
            if res.ok:
                cov3 = self.config.vo_cov_scale * np.asarray(res.cov3)
                odometry = (res.dx_m, res.dy_m, res.dyaw_rad, cov3)
        self._prev_image = None if image_u8 is None else (t_ns, image_u8)
        tm["vo"] = _ms(ta)

        # 4. factors and update
        ta = time.perf_counter()
        out += self._push(nf, scaled, pred, odometry)
        tm["update"] = _ms(ta)
        tm["total"] = _ms(t_start)
        nf.timings_ms = tm
        if nf.fix_used:
            self._misses = 0
            self._last_used_ns = t_ns
        elif not nf.fix_at_rest:
            self._misses += 1
        return sorted(out, key=lambda f: f.t_ns)

    def _bridge(self, t_ns: int) -> None:
        """IMU-only keyframes across a gap between frames longer than the keyframe step."""
        dt_ns = round(self.config.fuse.keyframe_dt_s * 1e9)
        assert self._last_pushed_ns is not None  # noqa: S101
        while t_ns - self._last_pushed_ns > 1.5 * dt_ns:
            t = self._last_pushed_ns + dt_ns
            self._store(self.fuser.push(t, -1))
            self._last_pushed_ns = t

    def _store(self, kfs: list[_Keyframe]) -> list[NavFrame]:
        done = []
        for kf in kfs:
            if self.keep_graph:
                self._keyframes.append(kf)
            nf = self._waiting.pop(kf.t_ns, None)
            if nf is None:
                continue
            nf.set_state(kf)
            if kf.fix >= 0:
                nf.fix_used = kf.accepted
                nf.gate_d2 = kf.gate_d2
            done.append(nf)
        return done

    def _add_fix(self, fix: LocalizerFix, scaled: Scaled) -> int:
        cov, yaw, std_yaw, rho, rho_view = scaled
        k = self.yaw_per_z_rad_per_m
        return self.fixes.append(
            fix.t_ns,
            fix.world_xy,
            cov,
            yaw,
            std_yaw,
            *self._fix_z,
            rho_prev=rho,
            rho_view_prev=rho_view,
            yaw_per_z_rad_per_m=k,
            yaw_z_ref_m=float(fix.scale) * self.refmap.altitude_m if math.isfinite(k) else math.nan,
        )

    def _push(
        self,
        nf: NavFrame,
        scaled: Scaled | None,
        pred: Any | None,
        odometry: tuple[float, float, float, FloatArray] | None,
    ) -> list[NavFrame]:
        fuser = self.fuser
        if fuser.n_keyframes == 0:  # no first fix yet: it must be confirmed by the next one
            out: list[NavFrame] = []
            held = self._held
            if scaled is None:
                if held is not None:
                    out.append(held)
                out.append(nf)
                self._held = None
                return out
            assert nf.fix is not None  # noqa: S101
            if held is not None and held.fix is not None and self._consistent(held.fix, nf.fix):
                first = held
                row0 = self._add_fix(first.fix, self._scaled(first.fix))  # type: ignore[arg-type]
                self._waiting[first.t_ns] = first
                out += self._store(fuser.push(first.t_ns, row0))
                row = self._add_fix(nf.fix, scaled)
                self._waiting[nf.t_ns] = nf
                out += self._store(fuser.push(nf.t_ns, row))
                self._last_fix = nf.fix
                self._held = None
                self._last_pushed_ns = nf.t_ns
                return out
            if held is not None:
                out.append(held)
            self._held = nf
            return out
        row = -1
        if scaled is not None:
            assert nf.fix is not None  # noqa: S101
            if fuser.started:
                row = self._add_fix(nf.fix, scaled)
            else:  # buffering for start-up: no gate yet; agree with the last buffered fix
                last = self._last_fix
                if last is None or self._consistent(last, nf.fix):
                    row = self._add_fix(nf.fix, scaled)
        if row >= 0 and nf.fix is not None:
            self._last_fix = nf.fix
        self._waiting[nf.t_ns] = nf
        done = self._store(
            fuser.push(nf.t_ns, row, pred[2] if pred is not None else None, odometry)
        )
        self._last_pushed_ns = nf.t_ns
        return done

    def finish(self) -> list[NavFrame]:
        """End of the flight: solve the frames still waiting for the start-up.

        They get the start-up solution of what there is, or are returned without a pose.
        """
        out: list[NavFrame] = []
        if self._held is not None:
            out.append(self._held)
            self._held = None
        if self._waiting and not self.fuser.started and self.fuser.pending:
            try:
                out += self._store(self.fuser.force_start())
            except GeonavError as exc:
                logger.warning("no start-up solution at the end of the flight: %s", exc)
        out += list(self._waiting.values())
        self._waiting.clear()
        return sorted(out, key=lambda f: f.t_ns)

    def smooth(self) -> dict[int, _Keyframe]:
        """Offline: smooth every factor at once; the smoothed keyframes by time.

        Raises:
            RuntimeError: The navigator was not made with ``keep_graph=True``.
        """
        if not self.keep_graph:
            raise RuntimeError("smooth() needs Navigator(keep_graph=True)")
        if not self._keyframes:
            return {}
        self.fuser.smooth(self._keyframes)
        return {kf.t_ns: kf for kf in self._keyframes}

    @property
    def recoveries(self) -> list[str]:
        """Recoveries from indeterminate systems (online and offline)."""
        return list(self.fuser.backend.recoveries) + list(self.fuser.batch_recoveries)
