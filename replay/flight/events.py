"""A flight folder as the time-ordered sensor events its sensors delivered."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

from geonav.nav.events import Event, altitude_events, imu_events, merge_events
from geonav.records import AltitudeBlock, CameraFrame, ImuBlock
from replay.flight.reader import Flight


def camera_events(flight: Flight, n_frames: int | None = None) -> Iterator[CameraFrame]:
    """The flight's first `n_frames` camera frames (all: None), read one at a time."""
    n = len(flight.camera_t_ns) if n_frames is None else min(n_frames, len(flight.camera_t_ns))
    for i in range(n):
        yield replace(flight.frame(i), frame_index=i)


def flight_events(
    flight: Flight,
    imu: ImuBlock | None = None,
    altitude: AltitudeBlock | None = None,
    n_frames: int | None = None,
) -> Iterator[Event]:
    """IMU, altitude and camera events of a flight, merged in time order.

    Args:
        flight: An opened flight.
        imu: Its IMU block if already read (else it is read).
        altitude: Its altitude block if already read (else it is read; None: none).
        n_frames: Only the first this many camera frames (None: all).
    """
    imu = flight.read_imu() if imu is None else imu
    altitude = flight.read_altitude() if altitude is None else altitude
    yield from merge_events(
        imu_events(imu), altitude_events(altitude), camera_events(flight, n_frames)
    )
