"""The flight folder: written and read back to the bit, and every validation case refused."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from geonav.imaging.camera import BODY_R_CAM
from replay.flight.format import (
    AltitudeInfo,
    CameraInfo,
    FlightLogError,
    FlightMeta,
    FlightWriter,
    ImuInfo,
    live_camera,
)
from replay.flight.reader import Flight, read_camera_yaml
from replay.flight.tum import read_tum, write_tum

T0 = 1_403_636_579_758_555_392  # a EuRoC-like epoch in ns
IMU_DT = 5_000_000  # 200 Hz


def write_flight(root: Path, seconds: float = 3.0, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = int(seconds * 200)
    t = T0 + np.arange(n, dtype=np.int64) * IMU_DT
    gyro, accel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) + [0, 0, 9.81]
    cam_t = t[10::20]  # 10 Hz, starting after the IMU
    frames = rng.integers(0, 256, size=(len(cam_t), 16, 32), dtype=np.uint8)
    baro_t = t[::8]
    baro = 40 + rng.normal(size=len(baro_t))
    gt = rng.normal(size=(n, 16))
    gt[:, 3:7] /= np.linalg.norm(gt[:, 3:7], axis=1, keepdims=True)
    cam = CameraInfo(rate_hz=10.0, width_px=32, height_px=16, intrinsics=(16.0, 16.0, 15.5, 7.5))
    with FlightWriter(
        root,
        imu=ImuInfo(rate_hz=200.0, gyroscope_noise_density=1.7e-4),
        meta=FlightMeta(crs_wkt=None, altitude_source="baro0"),
        camera=cam,
        altitude=AltitudeInfo(
            rate_hz=25.0, noise_m=0.2, random_walk_m_per_sqrt_s=0.02, offset_sigma_m=0.05
        ),
        ground_truth=True,
    ) as w:
        w.append_imu(t[:300], gyro[:300], accel[:300])
        w.append_imu(t[300:], gyro[300:], accel[300:])
        for ti, f in zip(cam_t, frames, strict=True):
            w.add_frame(int(ti), f)
        w.append_altitude(baro_t, baro)
        w.append_ground_truth(t, gt[:, :3], gt[:, 3:7], gt[:, 7:10], gt[:, 10:13], gt[:, 13:])
    return {
        "t": t,
        "gyro": gyro,
        "accel": accel,
        "cam_t": cam_t,
        "frames": frames,
        "baro_t": baro_t,
        "baro": baro,
        "gt": gt,
    }


@pytest.fixture
def flight(tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path / "flight"
    return root, write_flight(root)


def test_round_trip_is_equal_to_the_bit(flight: tuple[Path, dict[str, np.ndarray]]) -> None:
    root, d = flight
    fl = Flight.open(root)
    imu = fl.read_imu()
    assert np.array_equal(imu.t_ns, d["t"])
    assert np.array_equal(imu.gyro_radps, d["gyro"]) and np.array_equal(imu.accel_mps2, d["accel"])
    frames = list(fl.frames())
    assert [f.t_ns for f in frames] == d["cam_t"].tolist()
    assert all(np.array_equal(f.image_gray_u8, g) for f, g in zip(frames, d["frames"], strict=True))
    alt = fl.read_altitude()
    assert alt is not None and np.array_equal(alt.altitude_m, d["baro"])
    gt = fl.read_ground_truth()
    assert gt is not None and np.array_equal(gt.world_quat_wxyz_body, d["gt"][:, 3:7])
    assert np.array_equal(gt.bias_accel_mps2, d["gt"][:, 13:])
    assert fl.imu_info.gyroscope_noise_density == 1.7e-4
    assert fl.meta.altitude_source == "baro0" and fl.altitude_info is not None
    assert fl.altitude_info.noise_m == 0.2 and fl.altitude_info.offset_sigma_m == 0.05
    assert fl.altitude_info.random_walk_m_per_sqrt_s == 0.02
    chunks = list(fl.iter_imu(chunk_rows=128))
    assert max(len(c) for c in chunks) == 128
    assert np.array_equal(np.concatenate([c.t_ns for c in chunks]), d["t"])


def test_the_altitude_source_declares_its_drift_to_the_graph(
    flight: tuple[Path, dict[str, np.ndarray]],
) -> None:
    from geonav.nav.fuser import FuseConfig
    from replay.runs.nav_fixes import fuse_config_for

    root, _ = flight
    assert Flight.open(root).summary()["baro0"]["random_walk_m_per_sqrt_s"] == 0.02
    cfg = fuse_config_for(FuseConfig(), Flight.open(root))
    assert cfg.altitude_drift_m_per_sqrt_s == 0.02 and cfg.altitude_offset_sigma_m == 0.05
    assert cfg.altitude_noise_m == 0.2 and cfg.altitude_sigma_m == 0.5  # 0.5 floors 0.2
    # Without the keys (a log from before them): no offset state.
    yaml = root / "mav0/baro0/sensor.yaml"
    text = yaml.read_text()
    lines = [
        ln for ln in text.splitlines() if not ln.startswith(("altitude_random", "altitude_off"))
    ]
    yaml.write_text("\n".join(lines) + "\n")
    assert fuse_config_for(FuseConfig(), Flight.open(root)).altitude_drift_m_per_sqrt_s == 0.0
    # A negative drift is refused on one line that names the file and the key.
    yaml.write_text(text.replace("altitude_random_walk: 0.02", "altitude_random_walk: -0.02"))
    with pytest.raises(
        FlightLogError, match=r"baro0/sensor.yaml: expected altitude_random_walk >= 0"
    ):
        Flight.open(root)


def test_writer_error_leaves_nothing(tmp_path: Path) -> None:
    with (
        pytest.raises(ValueError, match="increase"),
        FlightWriter(tmp_path / "f", imu=ImuInfo()) as w,
    ):
        w.append_imu([2, 1], np.zeros((2, 3)), np.zeros((2, 3)))
    assert list(tmp_path.iterdir()) == []


EUROC_IMU_YAML = """#Default imu sensor yaml file
sensor_type: imu
comment: VI-Sensor IMU (ADIS16448)
# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 200

# inertial sensor noise model parameters (static)
gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]   ( gyro "white noise" )
gyroscope_random_walk: 1.9393e-05       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )
accelerometer_noise_density: 2.0000e-3  # [ m / s^2 / sqrt(Hz) ]   ( accel "white noise" )
accelerometer_random_walk: 3.0000e-3    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )
"""


def test_a_euroc_folder_opens_as_it_is(tmp_path: Path) -> None:
    imu = tmp_path / "MH_01" / "mav0" / "imu0"
    imu.mkdir(parents=True)
    (imu / "sensor.yaml").write_text(EUROC_IMU_YAML)
    rows = [
        f"{T0 + k * IMU_DT},-0.099134701513277898,0.14730578886832138,0.02722713633111154,"
        f"8.1476917083333333,-0.37592158333333331,-2.4026292499999999"
        for k in range(400)
    ]
    header = (
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
        "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
    )
    (imu / "data.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    fl = Flight.open(tmp_path / "MH_01")
    assert not fl.has_camera and not fl.has_ground_truth
    assert fl.imu_info.accelerometer_random_walk == 3.0e-3
    imu_data = fl.read_imu()
    assert len(imu_data) == 400 and imu_data.accel_mps2[0, 0] == 8.1476917083333333


def _corrupt(root: Path, rel: str, line: int, new: str | None) -> None:
    p = root / "mav0" / rel
    lines = p.read_text().splitlines()
    if new is None:
        del lines[line - 1]
    else:
        lines[line - 1] = new
    p.write_text("\n".join(lines) + "\n")


def _cases(root: Path, d: dict[str, np.ndarray]) -> list[tuple[str, object, str]]:
    t = d["t"]
    cam_name = f"{int(d['cam_t'][1])}.png"
    return [
        (
            "out of order",
            lambda: _corrupt(root, "imu0/data.csv", 6, f"{t[2]},0,0,0,0,0,9.8"),
            "imu0/data.csv:6: timestamp",
        ),
        (
            "duplicate",
            lambda: _corrupt(root, "imu0/data.csv", 6, f"{t[3]},0,0,0,0,0,9.8"),
            "imu0/data.csv:6: duplicate timestamp",
        ),
        (
            "gap",
            lambda: [_corrupt(root, "imu0/data.csv", 6, None) for _ in range(40)],
            "imu0/data.csv:6: gap of 0.205 s",
        ),
        (
            "nan",
            lambda: _corrupt(root, "imu0/data.csv", 9, f"{t[7]},0,nan,0,0,0,9.8"),
            "imu0/data.csv:9: expected finite",
        ),
        (
            "inf",
            lambda: _corrupt(root, "imu0/data.csv", 9, f"{t[7]},0,0,0,inf,0,9.8"),
            "imu0/data.csv:9: expected finite",
        ),
        (
            "columns",
            lambda: _corrupt(root, "imu0/data.csv", 9, f"{t[7]},0,0,0,9.8"),
            "imu0/data.csv:9: expected 7 columns",
        ),
        (
            "missing image",
            lambda: (root / "mav0/cam0/data" / cam_name).unlink(),
            "cam0/data.csv:3: image",
        ),
        (
            "unreadable image",
            lambda: (root / "mav0/cam0/data" / cam_name).write_bytes(b"junk"),
            "not a readable PNG",
        ),
        (
            "image size",
            lambda: cv2.imwrite(
                str(root / "mav0/cam0/data" / cam_name), np.zeros((16, 30), np.uint8)
            ),
            "is 30x16 px, sensor.yaml says 32x16",
        ),
        (
            "rate",
            lambda: (root / "mav0/imu0/sensor.yaml").write_text(
                (root / "mav0/imu0/sensor.yaml")
                .read_text()
                .replace("rate_hz: 200.0", "rate_hz: 100.0")
            ),
            "measured IMU rate 200.0 Hz",
        ),
        (
            "camera first",
            lambda: _corrupt(root, "cam0/data.csv", 2, f"{t[0] - 10**6},{int(d['cam_t'][0])}.png"),
            "starts before the first IMU sample",
        ),
    ]


@pytest.mark.parametrize("case", range(11))
def test_each_bad_log_is_refused_with_file_and_line(tmp_path: Path, case: int) -> None:
    root = tmp_path / "flight"
    d = write_flight(root)
    name, damage, says = _cases(root, d)[case]
    damage()  # type: ignore[operator]
    with pytest.raises(FlightLogError) as err:
        Flight.open(root)
    msg = str(err.value)
    assert says in msg and "\n" not in msg, (name, msg)
    # The command says the same on one line, exit status 2, and no traceback.
    res = subprocess.run(
        [sys.executable, "-m", "replay.cli", "flight", "info", str(root)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    # Tolerant: opens, and says what it skipped.
    if name not in ("rate",):
        fl = Flight.open(root, tolerant=True)
        assert fl.report.total_bad >= 1
        good = [f for f in fl.frames() if f.ok]
        assert len(fl.read_imu()) >= len(d["t"]) - 40 and len(good) >= len(d["cam_t"]) - 1


def test_tolerant_counts_bad_rows_and_frames(tmp_path: Path) -> None:
    root = tmp_path / "flight"
    d = write_flight(root)
    _corrupt(root, "imu0/data.csv", 9, f"{d['t'][7]},0,nan,0,0,0,9.8")
    _corrupt(root, "imu0/data.csv", 20, f"{d['t'][18]},0,0,0,inf,0,9.8")
    (root / "mav0/cam0/data" / f"{int(d['cam_t'][4])}.png").unlink()
    fl = Flight.open(root, tolerant=True)
    assert fl.report.total_bad == 3
    assert "2 NaN/inf" in str(fl.report) and "1 missing image" in str(fl.report)
    assert len(fl.read_imu()) == len(d["t"]) - 2
    assert sum(not f.ok for f in fl.frames()) == 1
    res = subprocess.run(
        [sys.executable, "-m", "replay.cli", "flight", "info", str(root), "--tolerant"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0 and "3 bad rows/frames" in res.stdout


def test_unreadable_image_found_lazily(tmp_path: Path) -> None:
    root = tmp_path / "flight"
    d = write_flight(root)
    img = root / "mav0/cam0/data" / f"{int(d['cam_t'][2])}.png"
    img.write_bytes(img.read_bytes()[:40])  # a PNG signature, a truncated body
    fl = Flight.open(root)
    with pytest.raises(FlightLogError, match="unreadable image"):
        list(fl.frames())
    fl = Flight.open(root, tolerant=True)
    assert sum(not f.ok for f in fl.frames()) == 1


def test_missing_streams(tmp_path: Path) -> None:
    with pytest.raises(FlightLogError, match="mav0"):
        Flight.open(tmp_path)
    root = tmp_path / "flight"
    write_flight(root)
    shutil.rmtree(root / "mav0" / "cam0")
    fl = Flight.open(root)  # a flight without camera is valid
    assert not fl.has_camera and len(fl.camera_t_ns) == 0
    (root / "mav0/imu0/data.csv").unlink()
    with pytest.raises(FlightLogError, match=r"imu0/data\.csv: missing"):
        Flight.open(root)


def test_tum_round_trip_is_exact(
    flight: tuple[Path, dict[str, np.ndarray]], tmp_path: Path
) -> None:
    root, _d = flight
    gt = Flight.open(root).read_ground_truth()
    assert gt is not None
    out = write_tum(tmp_path / "gt.tum", gt.t_ns, gt.world_t_body, gt.world_quat_wxyz_body)
    text = out.read_text().splitlines()
    assert text[0].startswith("# time: seconds")
    first = next(line for line in text if not line.startswith("#")).split()
    assert first[0] == f"{T0 // 10**9}.{T0 % 10**9:09d}"
    assert float(first[7]) == gt.world_quat_wxyz_body[0, 0]  # qw last in TUM
    t, p, q = read_tum(out)
    assert np.array_equal(t, gt.t_ns) and np.array_equal(p, gt.world_t_body)
    assert np.array_equal(q, gt.world_quat_wxyz_body)
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "replay.cli",
            "flight",
            "tum",
            str(root),
            "--out",
            str(tmp_path / "cli.tum"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    t2, p2, q2 = read_tum(tmp_path / "cli.tum")
    assert np.array_equal(t2, gt.t_ns) and np.array_equal(p2, gt.world_t_body)
    assert np.array_equal(q2, gt.world_quat_wxyz_body)


EUROC_CAM_YAML = """# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""


def test_a_euroc_folder_with_camera_opens_as_it_is(tmp_path: Path) -> None:
    mav = tmp_path / "V1_01" / "mav0"
    (mav / "imu0").mkdir(parents=True)
    (mav / "imu0" / "sensor.yaml").write_text(EUROC_IMU_YAML)
    rows = [f"{T0 + k * IMU_DT},0.0,0.0,0.0,0.0,0.0,9.81" for k in range(200)]
    (mav / "imu0" / "data.csv").write_text("#timestamp [ns],w,w,w,a,a,a\n" + "\n".join(rows))
    (mav / "cam0" / "data").mkdir(parents=True)
    (mav / "cam0" / "sensor.yaml").write_text(EUROC_CAM_YAML)
    names = []
    for k in range(5):
        t = T0 + 10 * IMU_DT + k * 50_000_000
        cv2.imwrite(str(mav / "cam0" / "data" / f"{t}.png"), np.full((480, 752), k, np.uint8))
        names.append(f"{t},{t}.png")
    (mav / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n" + "\n".join(names) + "\n")
    fl = Flight.open(tmp_path / "V1_01")
    assert fl.camera_info is not None and fl.camera_info.intrinsics[0] == 458.654
    assert fl.camera_info.body_T_cam[0, 3] == -0.0216401454975
    assert [int(f.image_gray_u8[0, 0]) for f in fl.frames()] == [0, 1, 2, 3, 4]  # type: ignore[index]


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("distortion_model: pinhole-radtan\ndistortion_coefficients: [0.1, 0, 0, 0]\n", "one of"),
        ("distortion_model: equidistant\ndistortion_coefficients: [0.1, 0.2]\n", "takes 4"),
        ("distortion_coefficients: [a, b]\n", "list of numbers"),
        ("camera_mount: handheld\n", "camera_mount must be one of"),
    ],
)
def test_a_bad_camera_calibration_is_one_line_naming_the_file(
    tmp_path: Path, body: str, message: str
) -> None:
    p = tmp_path / "camera.yaml"
    p.write_text("resolution: [640, 480]\nintrinsics: [300.0, 300.0, 319.5, 239.5]\n" + body)
    with pytest.raises(FlightLogError, match=message) as err:
        read_camera_yaml(p)
    assert str(p) in str(err.value) and "\n" not in str(err.value)


def test_a_camera_calibration_reads_back_as_the_lens_it_describes(tmp_path: Path) -> None:
    p = tmp_path / "camera.yaml"
    p.write_text(
        "resolution: [1280, 720]\nintrinsics: [600.0, 601.0, 640.5, 360.5]\n"
        "distortion_model: equidistant\ndistortion_coefficients: [0.01, -0.002, 0.0, 0.0]\n"
        "camera_mount: fixed\n"
    )
    info, mount = read_camera_yaml(p)
    cam = live_camera(info, mount)
    assert (cam.width_px, cam.height_px, cam.mount) == (1280, 720, "fixed")
    assert cam.distortion_model == "equidistant"
    assert cam.distortion_coefficients == (0.01, -0.002, 0.0, 0.0)
    # All-zero coefficients are no distortion at all; no T_BS (identity) is the nadir
    # camera, image up along body forward, not one looking at the sky.
    p.write_text("resolution: [320, 160]\nintrinsics: [160.0, 160.0, 159.5, 79.5]\n")
    nadir = live_camera(*read_camera_yaml(p))
    assert nadir.distortion_model == "none"
    np.testing.assert_array_equal(nadir.body_T_cam[:3, :3], BODY_R_CAM)
