"""What a live run sends: the navigator's state as GPS_INPUT, ODOMETRY and JSON fields.

Pure conversions, no I/O (`replay.live.outputs` sends them). Frames: geonav's world is
ENU with the body FLU; MAVLink's local frame is NED with the body FRD. Positions go to
WGS84 through the map's CRS (`geonav.geo.ortho.WorldFrame`); the altitude is the world z
(metres above the map's ground datum, which is what the map's orthophoto calls 0).

- `gps_input_fields`: what ArduPilot's and PX4's MAVLink GPS driver read. The accuracies
  are one-sigma values from the graph's covariance: horizontal the larger axis of the
  position's 2x2 covariance, vertical its z, speed the larger axis of the horizontal
  velocity's. Nothing here is a satellite fix, so
  `satellites_visible` is 0 (autopilots that require satellites for a fix must be told
  to accept this one) and `fix_type` is 3D while the navigator has a pose.
- `odometry_fields`: PX4's external-vision input, pose in local NED, the body FRD
  attitude, velocity in the body FRD, their covariances as the upper triangles MAVLink
  wants, and `reset_counter` (raised whenever the estimate jumped: a re-localisation or
  a solver restart).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.records import quat_wxyz_from_rotation

FloatArray = npt.NDArray[np.float64]

NED_R_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""World ENU to local NED (a swap of x, y and a flip of z; its own inverse)."""
FLU_R_FRD = np.diag([1.0, -1.0, -1.0])
"""Body FRD to body FLU (its own inverse)."""

GPS_FIX_TYPE_NO_FIX = 1
GPS_FIX_TYPE_3D_FIX = 3
GPS_INPUT_IGNORE_FLAG_HDOP = 2
GPS_INPUT_IGNORE_FLAG_VDOP = 4
GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY = 32
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
MAV_ESTIMATOR_TYPE_VISION = 2


@dataclass(frozen=True, slots=True)
class LiveState:
    """The navigator's state at one instant, as the outputs send it."""

    t_ns: int
    """Sensor time [ns] (the IMU's clock)."""
    world_T_body: FloatArray
    """Pose (4, 4), world ENU, body FLU."""
    velocity_world_mps: FloatArray
    """Velocity (3,), world [m/s]."""
    cov_enu_m2: FloatArray
    """Position covariance (3, 3), world [m^2]."""
    cov_vel_enu_m2ps2: FloatArray | None
    """Velocity covariance (3, 3), world [m^2/s^2]; None: unknown."""
    yaw_sigma_rad: float
    """Heading sigma [rad]."""
    status: str
    """The navigator's status (`geonav.nav.nav_frame.STATUSES`)."""
    reset_counter: int = 0
    """Times the estimate was re-initialised so far."""
    propagated_s: float = 0.0
    """How far the state was propagated on the IMU past the newest solved frame [s]."""

    @property
    def horizontal_sigma_m(self) -> float:
        """One sigma along the position's worse horizontal axis [m]."""
        w = np.linalg.eigvalsh(0.5 * (self.cov_enu_m2[:2, :2] + self.cov_enu_m2[:2, :2].T))
        return math.sqrt(max(0.0, float(w[-1])))

    @property
    def vertical_sigma_m(self) -> float:
        """One sigma of the world z [m]."""
        return math.sqrt(max(0.0, float(self.cov_enu_m2[2, 2])))

    @property
    def speed_sigma_mps(self) -> float:
        """One sigma of the horizontal velocity along its worse axis [m/s]; NaN: unknown."""
        if self.cov_vel_enu_m2ps2 is None:
            return math.nan
        c = self.cov_vel_enu_m2ps2[:2, :2]
        w = np.linalg.eigvalsh(0.5 * (c + c.T))
        return math.sqrt(max(0.0, float(w[-1])))

    @property
    def yaw_rad(self) -> float:
        """Heading, CCW from east [rad]."""
        R = self.world_T_body
        return math.atan2(float(R[1, 0]), float(R[0, 0]))


def bearing_cdeg(yaw_rad: float) -> int:
    """A world yaw (CCW from east) as GPS_INPUT's yaw: centidegrees from north, 1..36000."""
    b = (90.0 - math.degrees(yaw_rad)) % 360.0
    c = round(b * 100.0)
    return 36000 if c == 0 else int(c)


def gps_input_fields(state: LiveState | None, world: Any, t_ns: int) -> dict[str, Any]:
    """GPS_INPUT's fields for `state` (None: no pose, sent as no fix) at sensor time `t_ns`.

    `world` is the map's `WorldFrame` (with a CRS).
    """
    if state is None:
        return {
            "time_usec": t_ns // 1000, "gps_id": 0, "ignore_flags": 0xFF, "time_week_ms": 0,
            "time_week": 0, "fix_type": GPS_FIX_TYPE_NO_FIX, "lat": 0, "lon": 0, "alt": 0.0,
            "hdop": 0.0, "vdop": 0.0, "vn": 0.0, "ve": 0.0, "vd": 0.0, "speed_accuracy": 0.0,
            "horiz_accuracy": 0.0, "vert_accuracy": 0.0, "satellites_visible": 0, "yaw": 0,
        }  # fmt: skip
    xyz = state.world_T_body[:3, 3]
    lon, lat = world.lonlat_from_world(xyz[:2])[0]
    v = state.velocity_world_mps
    speed_sigma = state.speed_sigma_mps
    ignore = GPS_INPUT_IGNORE_FLAG_HDOP | GPS_INPUT_IGNORE_FLAG_VDOP
    if not math.isfinite(speed_sigma):
        ignore |= GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
    return {
        "time_usec": state.t_ns // 1000,
        "gps_id": 0,
        "ignore_flags": ignore,
        "time_week_ms": 0,
        "time_week": 0,
        "fix_type": GPS_FIX_TYPE_3D_FIX,
        "lat": round(float(lat) * 1e7),
        "lon": round(float(lon) * 1e7),
        "alt": float(xyz[2]),
        "hdop": 0.0,
        "vdop": 0.0,
        "vn": float(v[1]),
        "ve": float(v[0]),
        "vd": -float(v[2]),
        "speed_accuracy": speed_sigma if math.isfinite(speed_sigma) else 0.0,
        "horiz_accuracy": state.horizontal_sigma_m,
        "vert_accuracy": state.vertical_sigma_m,
        "satellites_visible": 0,
        "yaw": bearing_cdeg(state.yaw_rad),
    }


def upper_triangle(cov: FloatArray) -> list[float]:
    """A symmetric 6x6 as MAVLink's 21 numbers (row-major upper triangle)."""
    c = np.asarray(cov, dtype=np.float64)
    return [float(c[i, j]) for i in range(6) for j in range(i, 6)]


def odometry_fields(state: LiveState) -> dict[str, Any]:
    """ODOMETRY's fields (PX4 external vision): local NED, body FRD."""
    R_wb = state.world_T_body[:3, :3]
    ned_R_frd = NED_R_ENU @ R_wb @ FLU_R_FRD
    p = NED_R_ENU @ state.world_T_body[:3, 3]
    v_frd = ned_R_frd.T @ (NED_R_ENU @ state.velocity_world_mps)
    pose_cov = np.full((6, 6), 0.0)
    pose_cov[:3, :3] = NED_R_ENU @ state.cov_enu_m2 @ NED_R_ENU.T
    # roll and pitch are not what the fixes observe; the graph's yaw sigma is
    pose_cov[3, 3] = pose_cov[4, 4] = math.nan
    pose_cov[5, 5] = state.yaw_sigma_rad**2
    if state.cov_vel_enu_m2ps2 is None:
        vel_cov = [math.nan] + [0.0] * 20  # unknown: MAVLink's NaN first element
    else:
        # linear velocity in the body FRD; the angular rates are not estimated
        frd_R_enu = ned_R_frd.T @ NED_R_ENU
        twist_cov = np.zeros((6, 6))
        twist_cov[:3, :3] = frd_R_enu @ state.cov_vel_enu_m2ps2 @ frd_R_enu.T
        twist_cov[3, 3] = twist_cov[4, 4] = twist_cov[5, 5] = math.nan
        vel_cov = upper_triangle(twist_cov)
    quality = {"tracking": 100, "coasting": 50, "lost": 1}.get(state.status, 0)
    return {
        "time_usec": state.t_ns // 1000,
        "frame_id": MAV_FRAME_LOCAL_NED,
        "child_frame_id": MAV_FRAME_BODY_FRD,
        "x": float(p[0]),
        "y": float(p[1]),
        "z": float(p[2]),
        "q": [float(x) for x in quat_wxyz_from_rotation(ned_R_frd)[0]],
        "vx": float(v_frd[0]),
        "vy": float(v_frd[1]),
        "vz": float(v_frd[2]),
        "rollspeed": math.nan,
        "pitchspeed": math.nan,
        "yawspeed": math.nan,
        "pose_covariance": upper_triangle(pose_cov),
        "velocity_covariance": vel_cov,
        "reset_counter": state.reset_counter % 256,
        "estimator_type": MAV_ESTIMATOR_TYPE_VISION,
        "quality": quality,
    }


def json_record(state: LiveState | None, world: Any, t_ns: int) -> dict[str, Any]:
    """One line of the JSON Lines stream: the state in the world and in WGS84 (if any)."""
    if state is None:
        return {"t_ns": int(t_ns), "has_pose": False}
    xyz = state.world_T_body[:3, 3]
    out: dict[str, Any] = {
        "t_ns": int(state.t_ns),
        "has_pose": True,
        "status": state.status,
        "world_t_body": [float(v) for v in xyz],
        "yaw_rad": state.yaw_rad,
        "velocity_world_mps": [float(v) for v in state.velocity_world_mps],
        "cov_enu_m2": np.asarray(state.cov_enu_m2, dtype=np.float64).tolist(),
        "cov_vel_enu_m2ps2": None
        if state.cov_vel_enu_m2ps2 is None
        else np.asarray(state.cov_vel_enu_m2ps2, dtype=np.float64).tolist(),
        "yaw_sigma_rad": state.yaw_sigma_rad,
        "reset_counter": state.reset_counter,
        "propagated_s": state.propagated_s,
    }
    if world is not None and world.is_geodetic:
        lon, lat = world.lonlat_from_world(xyz[:2])[0]
        out.update(lat_deg=float(lat), lon_deg=float(lon))
    return out
