"""Sensor events: what the streaming navigation core consumes, one at a time.

A vehicle's sensors deliver IMU samples, altitude samples and camera frames (or position
fixes from any source) each with its own timestamp; the core (`geonav.nav.navigator.
Navigator`, `geonav.nav.fix_stream.FixFuser`) takes them in arrival order. Each stream
arrives in its own time order; across streams a camera frame may arrive after the IMU
samples that follow it. `merge_events` turns recorded blocks into one time-ordered stream
(how a logged flight is replayed).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.records import AltitudeBlock, CameraFrame, FixTable, ImuBlock

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU reading (IMU frame)."""

    t_ns: int
    """Sample time [ns]."""
    gyro_radps: FloatArray
    """Angular rate (3,) [rad/s]."""
    accel_mps2: FloatArray
    """Specific force (3,) [m/s^2]."""


@dataclass(frozen=True, slots=True)
class AltitudeSample:
    """One barometric or altimeter reading of the body's world z."""

    t_ns: int
    """Sample time [ns]."""
    altitude_m: float
    """World z of the body [m]."""


@dataclass(frozen=True, slots=True)
class PositionFix:
    """A position fix from any source (localizer, GNSS), world frame (ENU).

    NaN marks what the fix does not say (yaw, z).
    """

    t_ns: int
    """Fix time [ns]."""
    world_xy: tuple[float, float]
    """Position [m]."""
    cov_xy_m2: FloatArray
    """Covariance of x, y (2, 2) [m^2]."""
    yaw_rad: float = math.nan
    """Heading, counter-clockwise from east [rad]."""
    std_yaw_rad: float = math.nan
    """Its sigma [rad]."""
    z_m: float = math.nan
    """World z [m]."""
    std_z_m: float = math.nan
    """Its sigma [m]."""
    rho_prev: float = math.nan
    """Correlation of its error with the previous used fix's, carried as an error state
    (`factors.fix_error`); NaN: an independent fix."""
    rho_view_prev: float = math.nan
    """The same for the part of the error views from nearly the same pose share
    (`geonav.nav.config.FuseConfig.fix_view_fraction`); NaN: none."""
    yaw_per_z_rad_per_m: float = math.nan
    """The heading errs by this times (`yaw_z_ref_m` - z) with the body's z
    (`factors.kernel_pose.heading_with_altitude`); NaN: it does not [rad/m]."""
    yaw_z_ref_m: float = math.nan
    """The altitude the fix's image was magnified to [m]."""


Event = ImuSample | AltitudeSample | CameraFrame | PositionFix
"""Anything the core consumes."""

_ORDER = {ImuSample: 0, AltitudeSample: 1, CameraFrame: 2, PositionFix: 2}


def imu_events(imu: ImuBlock) -> Iterator[ImuSample]:
    """The samples of a recorded IMU block, in time order."""
    gyro, accel = imu.gyro_radps, imu.accel_mps2
    for i, t in enumerate(imu.t_ns.tolist()):
        yield ImuSample(int(t), gyro[i], accel[i])


def altitude_events(altitude: AltitudeBlock | None) -> Iterator[AltitudeSample]:
    """The samples of a recorded altitude block (none for None), in time order."""
    if altitude is None:
        return
    for t, z in zip(altitude.t_ns.tolist(), altitude.altitude_m.tolist(), strict=True):
        yield AltitudeSample(int(t), float(z))


_ERROR_MODEL = ("rho_prev", "rho_view_prev", "yaw_per_z_rad_per_m", "yaw_z_ref_m")


def fix_events(fixes: FixTable | Any) -> Iterator[PositionFix]:
    """The rows of a fix table as fixes, in time order.

    A table with the error-model columns (`geonav.nav.fix_table.GrowingFixes`) gives them
    to the fixes too.
    """
    extra = [c for c in _ERROR_MODEL if hasattr(fixes, c)]
    for i in range(len(fixes.t_ns)):
        yield PositionFix(
            **{c: float(getattr(fixes, c)[i]) for c in extra},
            t_ns=int(fixes.t_ns[i]),
            world_xy=(float(fixes.x_m[i]), float(fixes.y_m[i])),
            cov_xy_m2=fixes.cov_xy(i),
            yaw_rad=float(fixes.yaw_rad[i]),
            std_yaw_rad=float(fixes.std_yaw_rad[i]),
            z_m=float(fixes.z_m[i]),
            std_z_m=float(fixes.std_z_m[i]),
        )


def merge_events(*streams: Iterable[Event]) -> Iterator[Event]:
    """One time-ordered stream from streams each in time order.

    At equal times IMU samples come first, then altitude, then frames and fixes, so a
    recorded flight replays as the sensors would have delivered it.
    """

    def keyed(i: int, stream: Iterable[Event]) -> Iterator[tuple[int, int, int, Event]]:
        for e in stream:
            yield e.t_ns, _ORDER[type(e)], i, e

    for *_, e in heapq.merge(*(keyed(i, s) for i, s in enumerate(streams))):
        yield e
