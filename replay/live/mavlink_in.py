"""Live sensor streams from an autopilot over MAVLink, and camera frames beside them.

`MavlinkSource` reads, from any pymavlink connection string:

- the IMU: ``HIGHRES_IMU`` (m/s^2, rad/s, ``time_usec``) or ``SCALED_IMU`` (mG, mrad/s,
  ``time_boot_ms``), in the autopilot's body frame (FRD), turned into geonav's FLU body;
- the barometer: ``HIGHRES_IMU``'s ``pressure_alt`` where its ``fields_updated`` says so,
  else ``SCALED_PRESSURE`` through the standard atmosphere, minus `altitude_offset_m`
  (the barometer's altitude of the map's world z = 0);
- ``SYSTEM_TIME``: the offset of the autopilot's boot clock from UNIX time.

Camera frames come from `frames`: a folder being written (one image per file, named by
its exposure time in ns, on the IMU's clock or in UNIX time, which ``SYSTEM_TIME`` maps
onto the IMU's; frames are held until it has arrived; hidden names, with a leading dot,
are files still being written), or a video file, a camera index or a
stream OpenCV opens (each frame stamped on the IMU's clock when it is read; a file is read
at its own frame rate). A frame more than
`MAX_CLOCK_GAP_S` from the IMU's clock is from another clock: it is dropped, counted in
`health` and warned about once. A link that falls silent is waited for (each silence
of more than `SILENCE_S` is warned about and counted); with `idle_end_s` the stream ends
after that long a silence, once it has delivered IMU samples. The run stops on Ctrl-C
or SIGTERM.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geonav.errors import InputError
from geonav.nav.events import AltitudeSample, Event, ImuSample
from geonav.records import CameraFrame
from replay.flight.import_common import pressure_altitude_m
from replay.live.outputs import open_connection

logger = logging.getLogger(__name__)

FLU_FROM_FRD = np.array([1.0, -1.0, -1.0])
"""The autopilot's IMU messages are in its body frame, FRD; geonav's body is FLU (x stays,
y and z flip, as the ULog importer turns PX4's sensor_combined)."""
SILENCE_S = 1.0
"""A link without a message for this long is silent (warned about, counted) [s]."""
MAX_CLOCK_GAP_S = 5.0
"""A frame further than this from the IMU's clock is from another clock [s]."""
HIGHRES_PRESSURE_ALT = 1 << 12
"""HIGHRES_IMU fields_updated: pressure_alt is new."""
G0_MPS2 = 9.80665
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".tif", ".tiff", ".bmp")


class MavlinkSource:
    """IMU and barometer over MAVLink, frames from a folder or a stream (module docstring)."""

    rate = 1.0
    """Sensor seconds per wall second (a live source runs in real time)."""

    def __init__(
        self,
        conn: str,
        frames: str,
        altitude_offset_m: float = 0.0,
        first_imu_timeout_s: float = 10.0,
        idle_end_s: float | None = None,
    ) -> None:
        if not math.isfinite(altitude_offset_m):
            raise InputError(f"--altitude-offset: expected metres, got {altitude_offset_m}")
        self.conn_str, self.frames = conn, frames
        self.folder = Path(frames) if Path(frames).is_dir() else None
        if self.folder is None and not _looks_like_stream(frames):
            raise InputError(
                f"--frames {frames}: not a folder, a video file, a camera index or a stream URL"
            )
        self.altitude_offset_m = altitude_offset_m
        self.first_imu_timeout_s, self.idle_end_s = first_imu_timeout_s, idle_end_s
        self.started = threading.Event()
        self.health: dict[str, int] = {"frames_other_clock": 0, "frames_unreadable": 0,
                                       "imu_out_of_order": 0, "silences": 0}  # fmt: skip
        self._conn = open_connection(conn, "--mavlink-in")
        self._imu_t_ns: int | None = None
        self._imu_wall = 0.0
        self._boot_minus_unix_ns: int | None = None
        self._frames: queue.Queue[CameraFrame] = queue.Queue()
        self._alt_t_ns: int | None = None
        self._highres_baro = False
        self._warned: set[str] = set()

    def sensor_now_ns(self) -> int:
        """The IMU's clock now: its newest sample plus the wall time since it arrived [ns]."""
        if self._imu_t_ns is None:
            return 0
        return self._imu_t_ns + int((time.monotonic() - self._imu_wall) * 1e9)

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            logger.warning("%s", text)

    # -- MAVLink --------------------------------------------------------------------------

    def _imu(self, t_ns: int, gyro: list[float], accel: list[float]) -> ImuSample | None:
        if self._imu_t_ns is not None and t_ns <= self._imu_t_ns:
            self.health["imu_out_of_order"] += 1
            return None
        self._imu_t_ns, self._imu_wall = t_ns, time.monotonic()
        if not self.started.is_set():
            self.started.set()
        return ImuSample(
            t_ns,
            np.asarray(gyro, np.float64) * FLU_FROM_FRD,
            np.asarray(accel, np.float64) * FLU_FROM_FRD,
        )

    def _altitude(self, t_ns: int, altitude_m: float) -> AltitudeSample | None:
        if not math.isfinite(altitude_m) or (self._alt_t_ns is not None and t_ns <= self._alt_t_ns):
            return None
        self._alt_t_ns = t_ns
        return AltitudeSample(t_ns, altitude_m - self.altitude_offset_m)

    def _convert(self, msg: Any) -> list[Event]:
        kind = msg.get_type()
        out: list[Event | None] = []
        if kind == "HIGHRES_IMU":
            t = int(msg.time_usec) * 1000
            out.append(self._imu(t, [msg.xgyro, msg.ygyro, msg.zgyro],
                                 [msg.xacc, msg.yacc, msg.zacc]))  # fmt: skip
            if int(msg.fields_updated) & HIGHRES_PRESSURE_ALT:
                self._highres_baro = True
                out.append(self._altitude(t, float(msg.pressure_alt)))
        elif kind == "SCALED_IMU":
            t = int(msg.time_boot_ms) * 1_000_000
            gyro = [1e-3 * v for v in (msg.xgyro, msg.ygyro, msg.zgyro)]
            accel = [G0_MPS2 * 1e-3 * v for v in (msg.xacc, msg.yacc, msg.zacc)]
            out.append(self._imu(t, gyro, accel))
        elif kind == "SCALED_PRESSURE" and not self._highres_baro:
            t = int(msg.time_boot_ms) * 1_000_000
            alt_m = float(pressure_altitude_m(100.0 * float(msg.press_abs)))  # hPa
            out.append(self._altitude(t, alt_m))
        elif kind == "SYSTEM_TIME" and int(msg.time_unix_usec) > 0:
            self._boot_minus_unix_ns = (
                int(msg.time_boot_ms) * 1_000_000 - int(msg.time_unix_usec) * 1000
            )
        return [e for e in out if e is not None]

    # -- frames ---------------------------------------------------------------------------

    def _frame_time(self, t_ns: int) -> int | None:
        """A frame's name time on the IMU's clock; None: not yet known or another clock."""
        imu = self._imu_t_ns
        if imu is None:
            return None
        if abs(t_ns - imu) > MAX_CLOCK_GAP_S * 1e9 and t_ns > 10**18:  # UNIX time
            if self._boot_minus_unix_ns is None:
                return None  # held until SYSTEM_TIME
            t_ns += self._boot_minus_unix_ns
        return t_ns

    def _watch_folder(self, stop: threading.Event) -> None:
        assert self.folder is not None  # noqa: S101
        seen: set[str] = set()
        held: list[tuple[int, Path]] = []
        last_t: int | None = None
        tries: dict[str, int] = {}
        while not stop.is_set():
            # only the names not seen yet become paths (the folder grows by a frame a tick)
            for name in sorted(set(os.listdir(self.folder)) - seen):
                p = self.folder / name
                if name.startswith("."):  # still being written
                    continue
                if p.suffix.lower() not in IMAGE_SUFFIXES:
                    seen.add(name)
                    continue
                try:
                    t_name = int(p.stem)
                except ValueError:
                    seen.add(p.name)
                    self._warn_once("name", f"--frames {self.folder}: {p.name} is not <t_ns>.png")
                    continue
                seen.add(p.name)
                held.append((t_name, p))
            keep: list[tuple[int, Path]] = []
            for t_name, p in sorted(held):
                t = self._frame_time(t_name)
                if t is None and (self._imu_t_ns is None or t_name > 10**18):
                    keep.append((t_name, p))  # no IMU or no SYSTEM_TIME yet
                    continue
                if t is None or abs(t - (self._imu_t_ns or t)) > MAX_CLOCK_GAP_S * 1e9:
                    self.health["frames_other_clock"] += 1
                    self._warn_once(
                        "clock",
                        f"--frames {self.folder}: {p.name} is more than "
                        f"{MAX_CLOCK_GAP_S:g} s from the IMU's clock; dropped",
                    )
                    continue
                if last_t is not None and t <= last_t:
                    continue
                image = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                if image is None:  # maybe still being written
                    tries[p.name] = tries.get(p.name, 0) + 1
                    if tries[p.name] < 5:
                        keep.append((t_name, p))
                    else:
                        self.health["frames_unreadable"] += 1
                    continue
                last_t = t
                self._frames.put(CameraFrame(t, np.asarray(image, dtype=np.uint8)))
            held = keep
            stop.wait(0.01)

    def _read_stream(self, stop: threading.Event) -> None:
        source: str | int = int(self.frames) if self.frames.isdigit() else self.frames
        cap = cv2.VideoCapture(source)
        if not cap.isOpened():
            self._warn_once("stream", f"--frames {self.frames}: OpenCV cannot open it")
            return
        paced = Path(self.frames).is_file()  # a file plays at its own frame times
        wall0: float | None = None
        last_t: int | None = None
        while not stop.is_set():
            ok, image = cap.read()
            if not ok:
                break
            if paced:
                pos_s = cap.get(cv2.CAP_PROP_POS_MSEC) * 1e-3
                wall0 = time.monotonic() - pos_s if wall0 is None else wall0
                if stop.wait(max(0.0, wall0 + pos_s - time.monotonic())):
                    break
            t = self.sensor_now_ns()
            if self._imu_t_ns is None or (last_t is not None and t <= last_t):
                continue
            last_t = t
            if image.ndim == 3:
                image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            self._frames.put(CameraFrame(t, np.asarray(image, dtype=np.uint8)))
        cap.release()

    # -- the stream -----------------------------------------------------------------------

    def events(self, stop: threading.Event) -> Iterator[Event]:
        """The events as they arrive, until the link falls silent or `stop` is set.

        Raises:
            InputError: No IMU message within `first_imu_timeout_s`.
        """
        watch = self._watch_folder if self.folder is not None else self._read_stream
        done = threading.Event()  # the frames' reader stops with the link or the run
        frames = threading.Thread(target=watch, args=(done,), name="geonav-frames", daemon=True)
        frames.start()
        t_open = time.monotonic()
        last_msg = time.monotonic()
        types = ["HIGHRES_IMU", "SCALED_IMU", "SCALED_PRESSURE", "SYSTEM_TIME"]
        silent = False
        try:
            while not stop.is_set():
                msg = self._conn.recv_match(type=types, blocking=True, timeout=0.02)
                now = time.monotonic()
                if msg is not None:
                    last_msg, silent = now, False
                    yield from self._convert(msg)
                while not self._frames.empty():
                    yield self._frames.get()
                if self._imu_t_ns is None:
                    if now - t_open > self.first_imu_timeout_s:
                        raise InputError(
                            f"--mavlink-in {self.conn_str}: no HIGHRES_IMU or SCALED_IMU in "
                            f"{self.first_imu_timeout_s:g} s"
                        )
                elif now - last_msg > SILENCE_S:
                    if not silent:
                        silent = True
                        self.health["silences"] += 1
                        logger.warning("--mavlink-in %s: no message for %.1f s; waiting",
                                       self.conn_str, SILENCE_S)  # fmt: skip
                    if self.idle_end_s is not None and now - last_msg > self.idle_end_s:
                        logger.info("--mavlink-in %s: silent for %.1f s; the stream ended",
                                    self.conn_str, now - last_msg)  # fmt: skip
                        break
        finally:
            done.set()
            frames.join(timeout=2.0)
        while not self._frames.empty():  # frames that came with the last samples
            yield self._frames.get()

    def close(self) -> None:
        """Close the connection."""
        try:
            self._conn.close()
        except OSError:
            pass


def _looks_like_stream(text: str) -> bool:
    return "://" in text or Path(text).is_file() or text.isdigit()
