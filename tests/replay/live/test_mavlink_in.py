"""`MavlinkSource`'s conversions: units, clocks and which barometer wins."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from geonav.nav.events import AltitudeSample, ImuSample
from replay.live.mavlink_in import MavlinkSource

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav  # MAVLink 2 chosen before this import


@pytest.fixture
def source(tmp_path: Path) -> Iterator[MavlinkSource]:
    s = MavlinkSource("udpin:127.0.0.1:0", str(tmp_path), altitude_offset_m=100.0)
    yield s
    s.close()


def test_scaled_imu_is_si_in_the_flu_body_on_the_boot_clock(
    source: MavlinkSource,
) -> None:
    msg = mav.MAVLink_scaled_imu_message(1234, 1000, -500, 0, 100, 0, -20, 0, 0, 0)
    (imu,) = source._convert(msg)
    assert isinstance(imu, ImuSample) and imu.t_ns == 1_234_000_000
    # FRD in, FLU out: forward stays, right and down flip to left and up
    assert imu.accel_mps2 == pytest.approx([9.80665, 4.903325, 0.0])
    assert imu.gyro_radps == pytest.approx([0.1, 0.0, 0.02])
    assert source._convert(msg) == [] and source.health["imu_out_of_order"] == 1


def test_highres_pressure_altitude_wins_over_scaled_pressure(source: MavlinkSource) -> None:
    scaled = mav.MAVLink_scaled_pressure_message(1000, 898.76, 0.0, 2000)
    (alt,) = source._convert(scaled)
    assert isinstance(alt, AltitudeSample)
    assert alt.altitude_m == pytest.approx(1000.0 - 100.0, abs=1.0)  # ISA 1 km, minus the offset
    hi = mav.MAVLink_highres_imu_message(
        2_000_000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 140.0, 20.0, 0x3F | (1 << 12)
    )
    imu, alt2 = source._convert(hi)
    assert isinstance(imu, ImuSample) and imu.accel_mps2 == pytest.approx([0, 0, 9.8])
    assert isinstance(alt2, AltitudeSample) and alt2.altitude_m == pytest.approx(40.0)
    later = mav.MAVLink_scaled_pressure_message(3000, 898.76, 0.0, 2000)
    assert source._convert(later) == []  # HIGHRES_IMU's barometer is the one taken


def test_unix_frame_names_wait_for_system_time(source: MavlinkSource) -> None:
    hi = mav.MAVLink_highres_imu_message(5_000_000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 20, 0x3F)
    source._convert(hi)  # the IMU's clock at 5 s since boot
    unix_boot_ns = 1_766_000_000 * 10**9
    assert source._frame_time(4_900_000_000) == 4_900_000_000  # on the IMU's clock
    assert source._frame_time(unix_boot_ns + 4_900_000_000) is None  # held
    source._convert(mav.MAVLink_system_time_message((unix_boot_ns + 5 * 10**9) // 1000, 5000))
    assert source._frame_time(unix_boot_ns + 4_900_000_000) == 4_900_000_000


def test_a_video_file_plays_at_its_frame_rate_on_the_imu_clock(tmp_path: Path) -> None:
    video = tmp_path / "cam.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for i in range(6):
        w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    w.release()
    src = MavlinkSource("udpin:127.0.0.1:0", str(video))
    try:
        hi = mav.MAVLink_highres_imu_message(
            7_000_000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 20, 0x3F
        )
        src._convert(hi)  # the IMU's clock: 7 s, and running on from here
        stop = threading.Event()
        reader = threading.Thread(target=src._read_stream, args=(stop,))
        reader.start()
        reader.join(timeout=5.0)
        stop.set()
        frames = []
        while not src._frames.empty():
            frames.append(src._frames.get())
    finally:
        src.close()
    assert len(frames) == 6 and all(f.image_gray_u8.shape == (48, 64) for f in frames)
    t = np.array([f.t_ns for f in frames])
    assert t[0] >= 7_000_000_000
    assert np.median(np.diff(t)) * 1e-9 == pytest.approx(0.1, abs=0.03)  # 10 fps, paced
