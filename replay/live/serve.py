"""A logged flight served as an autopilot and a camera would: MAVLink IMU and frames.

`serve_flight` sends the flight's IMU as ``HIGHRES_IMU`` (the body frame FRD, with the
barometer's altitude as ``pressure_alt`` on the samples where it has one), or as
``SCALED_IMU`` (mG and mrad/s integers, milliseconds) with the barometer as
``SCALED_PRESSURE`` (its ISA pressure, hPa), and a ``SYSTEM_TIME`` every second over a
pymavlink connection, and writes its camera frames
into a folder when their time comes (`frame_delay_s` after exposure), each written to a
temporary name first and renamed, named by its exposure time: on the IMU's clock, or in
UNIX time (`unix_names`, which ``SYSTEM_TIME`` maps back). What `geonav nav --live
--mavlink-in CONN --frames DIR` reads (`replay.live.mavlink_in`); the tests' and the
bench's stand-in for a vehicle.
"""

from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from replay.flight.reader import Flight
from replay.live.mavlink_in import G0_MPS2
from replay.live.messages import FLU_R_FRD
from replay.live.outputs import open_connection

UNIX_BOOT_NS = 1_766_000_000 * 10**9
"""The UNIX time the served vehicle booted at (for `unix_names`) [ns]."""


def serve_flight(
    flight_dir: Path | str,
    conn: str,
    frames_dir: Path | str,
    rate: float = 1.0,
    frame_delay_s: float = 0.0,
    unix_names: bool = False,
    stop: threading.Event | None = None,
    n_frames: int | None = None,
    imu_message: str = "highres_imu",
) -> int:
    """Serve the flight until it ends (or `stop`); the number of IMU messages sent.

    `imu_message`: ``highres_imu`` or ``scaled_imu`` (with ``SCALED_PRESSURE``).
    """
    if imu_message not in ("highres_imu", "scaled_imu"):
        raise ValueError(f"imu_message must be highres_imu or scaled_imu, got {imu_message!r}")
    flight = Flight.open(flight_dir)
    imu = flight.read_imu()
    alt = flight.read_altitude()
    R = FLU_R_FRD.T @ np.asarray(flight.imu_info.body_T_imu)[:3, :3]  # IMU frame to FRD
    gyro = imu.gyro_radps @ R.T
    accel = imu.accel_mps2 @ R.T
    alt_at: dict[int, float] = {}
    if alt is not None:
        k = np.searchsorted(imu.t_ns, alt.t_ns)  # each baro sample on the next IMU sample
        for i, j in enumerate(k.tolist()):
            if j < len(imu.t_ns):
                alt_at.setdefault(j, float(alt.altitude_m[i]))
    cam_t = np.asarray(flight.camera_t_ns, dtype=np.int64)
    if n_frames is not None:
        cam_t = cam_t[:n_frames]
    end_ns = int(cam_t[-1] + frame_delay_s * 1e9) if len(cam_t) else int(imu.t_ns[-1])
    out = Path(frames_dir)
    out.mkdir(parents=True, exist_ok=True)
    link = open_connection(conn, "serve")
    stop = stop or threading.Event()
    t0 = int(imu.t_ns[0])
    wall0 = time.monotonic()

    def wait(t_ns: int) -> bool:
        delay = wall0 + (t_ns - t0) * 1e-9 / rate - time.monotonic()
        return not stop.wait(delay) if delay > 0 else not stop.is_set()

    next_frame, next_time, sent = 0, t0, 0

    def write_frames(until_ns: float) -> None:
        nonlocal next_frame
        while next_frame < len(cam_t) and cam_t[next_frame] + frame_delay_s * 1e9 <= until_ns:
            frame = flight.frame(next_frame)
            t_name = int(cam_t[next_frame]) + (UNIX_BOOT_NS if unix_names else 0)
            if frame.image_gray_u8 is not None:
                part = out / f".{t_name}.part.png"  # hidden until renamed
                cv2.imwrite(str(part), frame.image_gray_u8)
                os.replace(part, out / f"{t_name}.png")
            next_frame += 1

    for i, t in enumerate(imu.t_ns.tolist()):
        if t > end_ns:
            break
        write_frames(t)
        if not wait(t):
            break
        if t >= next_time:
            link.mav.system_time_send((UNIX_BOOT_NS + t) // 1000, t // 1_000_000)
            next_time += 1_000_000_000
        baro = alt_at.get(i)
        g, a = gyro[i], accel[i]
        if imu_message == "scaled_imu":
            _send_scaled(link, t, a, g, baro)
            sent += 1
            continue
        link.mav.highres_imu_send(
            t // 1000, a[0], a[1], a[2], g[0], g[1], g[2], 0.0, 0.0, 0.0, 0.0, 0.0,
            baro if baro is not None else 0.0, 20.0, 0x3F | ((1 << 12) if baro is not None else 0),
        )  # fmt: skip
        sent += 1
    if not stop.is_set():
        write_frames(math.inf)  # the frames after the IMU's last sample
    link.close()
    return sent


def _send_scaled(link: Any, t_ns: int, accel: Any, gyro: Any, baro_m: float | None) -> None:
    """One IMU sample as SCALED_IMU, and the barometer's as SCALED_PRESSURE when it has one."""
    ms = t_ns // 1_000_000

    def int16(v: float) -> int:
        return int(np.clip(round(v), -32767, 32767))

    mg = [int16(1000.0 * v / G0_MPS2) for v in accel]
    mrad = [int16(1000.0 * v) for v in gyro]
    link.mav.scaled_imu_send(ms, *mg, *mrad, 0, 0, 0)
    if baro_m is not None:  # the ISA pressure at that altitude, inverted as mavlink_in reads it
        pressure_pa = 101325.0 * (1.0 - baro_m / 44330.8) ** (1.0 / 0.190263)
        link.mav.scaled_pressure_send(ms, pressure_pa / 100.0, 0.0, 2000)
