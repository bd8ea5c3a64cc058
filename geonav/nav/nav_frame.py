"""`NavFrame`: one camera frame's navigation record (a line of a nav run's frames.jsonl)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from factors.noise_models import position_cov_enu, xyyaw_cov_enu
from geonav.localize.fixes import LocalizerFix
from geonav.nav.keyframe_factors import Keyframe

FloatArray = npt.NDArray[np.float64]

NAV_RECORD_VERSION = 1
"""Version of `NavFrame.to_json`."""

TRACKING = "tracking"
"""Status: a fix was used within `geonav.nav.integrity.IntegrityConfig.coast_after_s`."""
COASTING = "coasting"
"""Status: no fix used for longer; the pose flies on the IMU, its covariance growing as the
IMU's does, and the search still covers its 3-sigma reach."""
SEARCHING = "searching"
"""Status: no consistent start-up yet; the frame has no pose (or, reported later, the
start-up solution's)."""
LOST = "lost"
"""Status: coasting so long that the search no longer covers the 3-sigma reach of the
prediction; the pose is the IMU's, with its (large) covariance."""
STATUSES = (TRACKING, COASTING, SEARCHING, LOST)
"""Every status a frame can have (`NavFrame.status`)."""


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
    image: str = "ok"
    """``ok``, or why the frame has no image (``blackout`` when injected)."""
    levelled_ypr_rad: tuple[float, float, float] | None = None
    """The attitude a camera fixed to the body was levelled under (yaw, pitch, roll)
    [rad]; None: a gimballed camera (or no warp)."""
    tilt_up_body: FloatArray | None = None
    """The world's up in the body frame as the fixed camera's image measured it (3,);
    None: not measured (`NavigatorConfig.tilt_from_image`)."""
    tilt_sigma_rad: float = math.nan
    """Its standard deviation per axis [rad]."""
    fault: str = ""
    """``wrong_fix`` or ``biased_fix`` where such a fault was injected."""
    search: str = ""
    """How the window was chosen: ``prediction``, ``coarse``, ``start``, ``map``."""
    predicted_xy: FloatArray | None = None
    """The IMU prediction the window came from (world) [m]; None before start-up."""
    predicted_sigma_along_m: float = math.nan
    """Its along-track sigma [m]."""
    search_half_m: float = math.nan
    """Half length of the searched stretch of path [m]."""
    world_T_body: FloatArray | None = None
    """Fused pose (4, 4); None: no pose yet."""
    velocity_world_mps: FloatArray | None = None
    """Fused velocity (3,) [m/s]."""
    cov_enu_m2: FloatArray | None = None
    """Fused position covariance, world ENU (3, 3) [m^2]."""
    cov_vel_enu_m2ps2: FloatArray | None = None
    """Fused velocity covariance, world ENU (3, 3) [m^2/s^2]."""
    yaw_sigma_rad: float = math.nan
    """Fused yaw sigma [rad]."""
    bias_accel_mps2: FloatArray | None = None
    """Accelerometer bias estimate (3,) [m/s^2]."""
    bias_gyro_radps: FloatArray | None = None
    """Gyro bias estimate (3,) [rad/s]."""
    timings_ms: dict[str, float] = field(default_factory=dict)
    """Per-stage wall time of the online step: predict, localize, update, total [ms]."""
    status: str = SEARCHING
    """What the navigator knew at this frame's time: one of `STATUSES`."""
    fix_check: str = ""
    """Why a localizer fix with status OK was not used, when the navigator's integrity
    checks said so (`geonav.nav.integrity`): ``no_consensus``, ``disagrees``,
    ``start_disagrees``; ``gate`` when the chi-square gate against the prediction
    rejected it; empty otherwise."""
    recovery: str = ""
    """What was done about a GTSAM failure while solving this frame's keyframe
    (`geonav.records.SolverRecovery.action`: ``restarted from x44``, ...); empty: none."""

    @property
    def has_pose(self) -> bool:
        """True when the frame has a fused pose."""
        return self.world_T_body is not None

    def set_state(self, kf: Keyframe, map_bias_sigma_m: float = 0.0) -> None:
        """Copy a solved keyframe's state and covariance.

        `map_bias_sigma_m` is the map's registration error against the world per
        horizontal axis (`NavigatorConfig.map_bias_sigma_m`), added to the covariance.
        """
        assert kf.state is not None and kf.bias is not None and kf.cov_pose is not None  # noqa: S101
        pose = kf.state.pose()
        self.world_T_body = pose.matrix()
        self.velocity_world_mps = np.asarray(kf.state.velocity(), dtype=np.float64)
        self.cov_enu_m2 = position_cov_enu(pose, kf.cov_pose)
        self.cov_enu_m2[0:2, 0:2] += map_bias_sigma_m**2 * np.eye(2)
        if kf.cov_vel is not None:
            self.cov_vel_enu_m2ps2 = np.array(kf.cov_vel, dtype=np.float64)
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
            "cov_vel_enu_m2ps2": arr(self.cov_vel_enu_m2ps2),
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
            "tilt_up_body": arr(self.tilt_up_body),
            "tilt_sigma_rad": self.tilt_sigma_rad,
            "timings_ms": dict(self.timings_ms),
            "status": self.status,
            "fix_check": self.fix_check,
            "recovery": self.recovery,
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
                tilt_up_body=arr(d.get("tilt_up_body")),
                tilt_sigma_rad=num(d.get("tilt_sigma_rad")),
                image=str(d.get("image", "ok")),
                fault=str(d.get("fault", "")),
                search=str(d.get("search", "")),
                predicted_xy=arr(d.get("predicted_xy_m")),
                predicted_sigma_along_m=num(d.get("predicted_sigma_along_m")),
                search_half_m=num(d.get("search_half_m")),
                world_T_body=arr(d.get("world_T_body")),
                velocity_world_mps=arr(d.get("velocity_world_mps")),
                cov_enu_m2=arr(d.get("cov_enu_m2")),
                cov_vel_enu_m2ps2=arr(d.get("cov_vel_enu_m2ps2")),
                yaw_sigma_rad=num(d.get("yaw_sigma_rad")),
                bias_accel_mps2=arr(d.get("bias_accel_mps2")),
                bias_gyro_radps=arr(d.get("bias_gyro_radps")),
                timings_ms={k: num(v) for k, v in d.get("timings_ms", {}).items()},
                status=str(
                    d.get("status", SEARCHING if d.get("world_T_body") is None else TRACKING)
                ),
                fix_check=str(d.get("fix_check", "")),
                recovery=str(d.get("recovery", "")),
            )
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"malformed nav record: {exc!r}") from None
