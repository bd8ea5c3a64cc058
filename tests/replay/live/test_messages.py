"""The live outputs' conversions: ENU/FLU to NED/FRD, WGS84, MAVLink's covariance layout."""

from __future__ import annotations

import math

import numpy as np
import pyproj
import pytest

from geonav.geo.frames import WorldFrame
from replay.live.messages import (
    LiveState,
    bearing_cdeg,
    gps_input_fields,
    json_record,
    odometry_fields,
)

UTM15 = pyproj.CRS.from_epsg(32615)
ORIGIN = (576720.0, 5188170.0)


def _state(yaw_deg: float = 30.0, pitch_deg: float = 0.0, velocity_known: bool = True) -> LiveState:
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    # FLU body: a positive pitch about y (left) turns the nose down
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry
    T[:3, 3] = [12.0, -7.0, 40.0]
    return LiveState(
        t_ns=2_500_000_000,
        world_T_body=T,
        velocity_world_mps=np.array([3.0 * math.cos(y), 3.0 * math.sin(y), 1.0]),
        cov_enu_m2=np.diag([1.0, 4.0, 9.0]),
        cov_vel_enu_m2ps2=np.diag([0.04, 0.01, 0.09]) if velocity_known else None,
        yaw_sigma_rad=0.01,
        status="tracking",
        reset_counter=3,
    )


def test_bearings_are_centidegrees_clockwise_from_north() -> None:
    assert bearing_cdeg(math.radians(90.0)) == 36000  # north: 36000, 0 means "unknown"
    assert bearing_cdeg(0.0) == 9000  # east
    assert bearing_cdeg(math.radians(180.0)) == 27000  # west
    assert bearing_cdeg(math.radians(-90.0)) == 18000  # south


def test_gps_input_is_wgs84_ned_velocity_and_one_sigma_accuracies() -> None:
    world = WorldFrame(UTM15, ORIGIN)
    s = _state()
    f = gps_input_fields(s, world, s.t_ns)
    # the world is the ENU tangent plane at the origin: 12 m east, 7 m south of it
    to_ll = pyproj.Transformer.from_crs(UTM15, "EPSG:4326", always_xy=True)
    lon0, lat0 = to_ll.transform(*ORIGIN)
    az = math.degrees(math.atan2(12.0, -7.0))
    lon, lat, _ = pyproj.Geod(ellps="WGS84").fwd(lon0, lat0, az, math.hypot(12.0, 7.0))
    assert abs(f["lat"] - lat * 1e7) <= 1.0 and abs(f["lon"] - lon * 1e7) <= 1.0  # 1e-7 deg
    assert f["alt"] == 40.0 and f["time_usec"] == 2_500_000
    v = s.velocity_world_mps
    assert (f["vn"], f["ve"], f["vd"]) == pytest.approx((v[1], v[0], -1.0))
    assert f["horiz_accuracy"] == pytest.approx(2.0)  # the worse axis: north, 4 m^2
    assert f["vert_accuracy"] == pytest.approx(3.0)
    assert f["speed_accuracy"] == pytest.approx(0.2)  # the worse axis: east, 0.04 m^2/s^2
    assert not f["ignore_flags"] & 32  # so the speed accuracy is to be read
    unknown = gps_input_fields(_state(velocity_known=False), world, s.t_ns)
    assert unknown["ignore_flags"] & 32 and unknown["speed_accuracy"] == 0.0
    assert f["fix_type"] == 3 and f["satellites_visible"] == 0
    assert f["yaw"] == 6000  # 30 deg CCW from east is 60 deg from north
    none = gps_input_fields(None, world, 7_000)
    assert none["fix_type"] == 1 and none["time_usec"] == 7


@pytest.mark.parametrize("pitch_deg", [0.0, 10.0])
def test_odometry_is_local_ned_and_body_frd(pitch_deg: float) -> None:
    s = _state(yaw_deg=30.0, pitch_deg=pitch_deg)
    f = odometry_fields(s)
    assert (f["x"], f["y"], f["z"]) == pytest.approx((-7.0, 12.0, -40.0))
    w, x, y, z = f["q"]
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    p = math.radians(pitch_deg)
    # the nose (FRD x) points 60 deg east of north, pitched down by p (NED z is down)
    nose = [math.cos(p) * math.cos(math.radians(60)), math.cos(p) * math.sin(math.radians(60)),
            math.sin(p)]  # fmt: skip
    assert R @ [1.0, 0.0, 0.0] == pytest.approx(nose, abs=1e-9)
    # the right wing (FRD y) stays level, 90 deg clockwise of the nose
    assert R @ [0.0, 1.0, 0.0] == pytest.approx(
        [math.cos(math.radians(150)), math.sin(math.radians(150)), 0.0], abs=1e-9
    )
    # velocity in the body FRD: 3 m/s along the heading and 1 m/s up, seen from the body
    v_frd = R.T @ np.array([s.velocity_world_mps[1], s.velocity_world_mps[0], -1.0])
    assert (f["vx"], f["vy"], f["vz"]) == pytest.approx(tuple(v_frd))
    c = f["pose_covariance"]
    assert len(c) == 21 and len(f["velocity_covariance"]) == 21
    # upper triangle, row-major: (0,0) (1,1) (2,2) (5,5) at 0, 6, 11, 20
    assert (c[0], c[6], c[11], c[20]) == pytest.approx((4.0, 1.0, 9.0, 1e-4))
    assert math.isnan(c[15]) and math.isnan(c[18])  # roll and pitch: not sent
    assert f["reset_counter"] == 3 and f["quality"] == 100
    # the velocity's covariance in the body FRD: north 0.01, east 0.04, down 0.09 turned
    cv = R.T @ np.diag([0.01, 0.04, 0.09]) @ R
    v = f["velocity_covariance"]
    assert (v[0], v[1], v[2], v[6], v[7], v[11]) == pytest.approx(
        (cv[0, 0], cv[0, 1], cv[0, 2], cv[1, 1], cv[1, 2], cv[2, 2]), abs=1e-12
    )
    assert all(math.isnan(v[i]) for i in (15, 18, 20))  # the angular rates: not estimated
    assert math.isnan(odometry_fields(_state(velocity_known=False))["velocity_covariance"][0])


def test_json_records_carry_the_state_and_wgs84() -> None:
    world = WorldFrame(UTM15, ORIGIN)
    r = json_record(_state(), world, 0)
    assert r["world_t_body"] == [12.0, -7.0, 40.0] and r["status"] == "tracking"
    assert "lat_deg" in r and json_record(None, world, 5) == {"t_ns": 5, "has_pose": False}
