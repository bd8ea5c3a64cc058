"""A logged flight played as live sensor streams, in wall-clock time or faster.

`Playback` yields the flight's IMU, altitude and camera events when their time comes:
sensor time t arrives at wall time (t - t0) / rate after the start. A camera frame can be
made to arrive `frame_delay_s` (sensor time) after its exposure, behind the IMU samples
that follow it, as a real camera pipeline delivers it; its timestamp stays the exposure's.
`sensor_now_ns` is the sensor clock now, what the outputs stamp their messages with.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

from geonav.errors import InputError
from geonav.nav.events import Event
from geonav.records import CameraFrame
from replay.flight.events import flight_events
from replay.flight.reader import Flight


@dataclass
class Playback:
    """A flight's sensor events, paced by the wall clock (see the module docstring)."""

    flight: Flight
    rate: float = 1.0
    """Sensor seconds per wall second."""
    frame_delay_s: float = 0.0
    """How long after its exposure a camera frame arrives (sensor time) [s]."""
    n_frames: int | None = None
    """Only the first this many camera frames (None: all)."""
    started: threading.Event = field(default_factory=threading.Event, repr=False)
    """Set once the sensor clock runs (`start`)."""
    _t0_ns: int = 0
    _wall0: float = field(default=0.0, repr=False)

    def __post_init__(self) -> None:
        if not (self.rate > 0):
            raise InputError(f"--rate: expected a positive number, got {self.rate}")
        if not (0.0 <= self.frame_delay_s < 10.0):
            raise InputError(
                f"--frame-delay-ms: expected 0 to 10000, got {1e3 * self.frame_delay_s:g}"
            )

    def start(self, t0_ns: int) -> None:
        """Map sensor time `t0_ns` to now."""
        self._t0_ns, self._wall0 = int(t0_ns), time.monotonic()
        self.started.set()

    def sensor_now_ns(self) -> int:
        """The sensor clock now [ns]."""
        return self._t0_ns + int((time.monotonic() - self._wall0) * self.rate * 1e9)

    def _wait(self, t_ns: int, stop: threading.Event) -> bool:
        """Sleep until sensor time `t_ns`; False when stopped."""
        wall = self._wall0 + (t_ns - self._t0_ns) * 1e-9 / self.rate
        delay = wall - time.monotonic()
        if delay > 0:
            return not stop.wait(delay)
        return not stop.is_set()

    def events(self, stop: threading.Event) -> Iterator[Event]:
        """The events in arrival order, each when it arrives; ends early when `stop` is set."""
        imu = self.flight.read_imu()
        altitude = self.flight.read_altitude()
        n = len(self.flight.camera_t_ns)
        last = n if self.n_frames is None else min(self.n_frames, n)
        # with n_frames, the streams end with the last frame's (and its delay)
        end_ns = None if last >= n or last == 0 else int(self.flight.camera_t_ns[last - 1])
        self.start(int(imu.t_ns[0]))
        delay_ns = int(self.frame_delay_s * 1e9)
        late: list[tuple[int, int, CameraFrame]] = []  # (arrival, order, frame)
        order = 0
        for event in flight_events(self.flight, imu, altitude, self.n_frames):
            if end_ns is not None and event.t_ns > end_ns + delay_ns:
                break
            if isinstance(event, CameraFrame) and delay_ns > 0:
                heapq.heappush(late, (event.t_ns + delay_ns, order, event))
                order += 1
                continue
            while late and late[0][0] <= event.t_ns:
                arrival, _, frame = heapq.heappop(late)
                if not self._wait(arrival, stop):
                    return
                yield frame
            if not self._wait(event.t_ns, stop):
                return
            yield event
        while late:
            arrival, _, frame = heapq.heappop(late)
            if not self._wait(arrival, stop):
                return
            yield frame
