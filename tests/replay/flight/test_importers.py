"""Importers: real PX4 ULogs, and ROS 1 / ROS 2 bags written here with rosbags."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from replay.flight.format import FlightLogError
from replay.flight.import_bag import import_bag
from replay.flight.import_common import pressure_altitude_m
from replay.flight.import_ulog import import_ulog
from replay.flight.reader import Flight

ULOG_DIR = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "px4_ulog"
ULOGS = ["sample.ulg", "sample_log_small.ulg"]


# -- PX4 ULog -------------------------------------------------------------------------------------


def read_gnss(root: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """The flight's GNSS stream read straight from ``mav0/gnss0/data.csv``: t (N,) [ns] and
    (N, 8) lat, lon [deg], alt, p_x, p_y, p_z, std_h, std_v [m]; None without one."""
    csv = root / "mav0" / "gnss0" / "data.csv"
    if not csv.is_file():
        return None
    rows = [r.split(",") for r in csv.read_text().splitlines() if r and not r.startswith("#")]
    t = np.array([int(r[0]) for r in rows], np.int64)
    return t, np.array([[float(x) for x in r[1:]] for r in rows]).reshape(-1, 8)


def _ulog_path(name: str) -> Path:
    path = ULOG_DIR / name
    if not path.is_file():
        pytest.skip(f"real ULog not found at {path}")
    return path


@pytest.fixture(scope="module", params=ULOGS)
def ulog_flight(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, Flight]:
    src = _ulog_path(request.param)
    out = import_ulog(src, tmp_path_factory.mktemp("ulog") / "flight")
    return src, Flight.open(out)  # strict


def _pyulog(src: Path, topic: str) -> dict[str, np.ndarray]:
    from pyulog import ULog

    return ULog(str(src), [topic]).get_dataset(topic).data


def test_ulog_imu_rate_matches_pyulog(ulog_flight: tuple[Path, Flight]) -> None:
    src, fl = ulog_flight
    t_py = _pyulog(src, "sensor_combined")["timestamp"].astype(np.int64) * 1000
    t = fl.imu_t_ns
    # The importer may drop a start-up fragment cut off by a gap (sample_log_small: 1 sample).
    kept = t_py[(t_py >= t[0]) & (t_py <= t[-1])]
    assert len(t_py) - len(kept) <= 1
    np.testing.assert_array_equal(t, kept)
    rate_py = (len(kept) - 1) / ((kept[-1] - kept[0]) / 1e9)
    assert fl.imu_info.rate_hz == pytest.approx(rate_py, rel=0.01)
    assert (len(t) - 1) / ((t[-1] - t[0]) / 1e9) == pytest.approx(rate_py, rel=1e-9)


def test_ulog_units_and_flu_frame_at_rest(tmp_path: Path) -> None:
    src = _ulog_path("sample.ulg")
    fl_dir = import_ulog(src, tmp_path / "f")
    imu = Flight.open(fl_dir).read_imu()
    acc = np.linalg.norm(imu.accel_mps2, axis=1)
    assert np.median(acc) == pytest.approx(9.81, abs=0.2)
    assert np.median(imu.accel_mps2[:, 2]) > 9.0  # FLU: specific force points up
    assert np.median(np.linalg.norm(imu.gyro_radps, axis=1)) < 0.05
    # FRD -> FLU: x kept, y and z negated, bit for bit.
    d = _pyulog(src, "sensor_combined")
    frd = np.column_stack([d[f"accelerometer_m_s2[{i}]"] for i in range(3)]).astype(float)
    np.testing.assert_array_equal(imu.accel_mps2, frd * [1, -1, -1])
    assert read_gnss(fl_dir) is None  # this log has no GPS topic


def test_ulog_gnss_and_baro(tmp_path: Path) -> None:
    src = _ulog_path("sample_log_small.ulg")
    fl = Flight.open(import_ulog(src, tmp_path / "f"))
    gps = _pyulog(src, "vehicle_gps_position")
    assert np.all(gps["fix_type"] >= 3)
    gnss = read_gnss(fl.root)
    assert gnss is not None
    t, v = gnss
    assert len(t) == len(gps["timestamp"]) == 32
    np.testing.assert_allclose(v[:, 0], gps["lat"] * 1e-7)
    np.testing.assert_allclose(v[:, 1], gps["lon"] * 1e-7)
    np.testing.assert_array_equal(v[0, 3:6], 0.0)  # world origin at the first fix
    np.testing.assert_allclose(v[:, 6], gps["eph"], rtol=1e-6)
    np.testing.assert_allclose(v[:, 7], gps["epv"], rtol=1e-6)
    # The small log hops a few metres: the track stays within 50 m of the origin.
    assert np.all(np.abs(v[:, 3:5]) < 50)
    assert fl.meta.crs_wkt is not None and fl.meta.origin_crs_xy == (v[0, 1], v[0, 0])
    alt = fl.read_altitude()
    assert alt is not None and len(alt.t_ns) == 120 and alt.altitude_m[0] == 0.0
    assert fl.meta.altitude_source == "baro0" and fl.altitude_info is not None
    assert fl.meta.source["importer"] == "ulog" and fl.meta.source["sys_name"] == "PX4"


def test_ulog_bad_inputs(tmp_path: Path) -> None:
    with pytest.raises(FlightLogError, match=r"missing\.ulg: no such file"):
        import_ulog(tmp_path / "missing.ulg", tmp_path / "a")
    text = tmp_path / "notes.ulg"
    text.write_text("this is a text file, not a ULog\n" * 10)
    with pytest.raises(FlightLogError, match=r"notes\.ulg: not a readable ULog") as err:
        import_ulog(text, tmp_path / "b")
    assert "\n" not in str(err.value)
    assert not (tmp_path / "b").exists()


# -- ROS bags -------------------------------------------------------------------------------------

N_IMU, IMU_T0_NS, IMU_DT_NS = 300, 1_700_000_000_000_000_000, 10_000_000  # 100 Hz
LAT0, LON0, ALT0 = 47.3769, 8.5417, 408.0


def _stamp(ts: Any, t_ns: int, ros1: bool) -> Any:
    T = ts.types
    stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
    if ros1:
        return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="base")
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id="base")


def _imu_msg(ts: Any, t_ns: int, gyro: np.ndarray, accel: np.ndarray, ros1: bool) -> Any:
    T = ts.types
    v3, q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    cov = np.zeros(9)
    return T["sensor_msgs/msg/Imu"](
        header=_stamp(ts, t_ns, ros1),
        orientation=q(x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=cov,
        angular_velocity=v3(x=gyro[0], y=gyro[1], z=gyro[2]),
        angular_velocity_covariance=cov,
        linear_acceleration=v3(x=accel[0], y=accel[1], z=accel[2]),
        linear_acceleration_covariance=cov,
    )


class _BagData:
    """What the test bag holds."""

    def __init__(self, seed: int = 42) -> None:
        rng = np.random.default_rng(seed)
        self.imu_t = IMU_T0_NS + IMU_DT_NS * np.arange(N_IMU, dtype=np.int64)
        self.gyro = rng.normal(0, 0.1, (N_IMU, 3))
        self.accel = rng.normal([0, 0, 9.81], 0.2, (N_IMU, 3))
        # 10 Hz camera starting 0.05 s before the IMU: the first frame must be dropped.
        self.frame_t = IMU_T0_NS - 50_000_000 + 100_000_000 * np.arange(30, dtype=np.int64)
        self.frames = [rng.integers(0, 256, (24, 32), dtype=np.uint8) for _ in self.frame_t]
        self.colour = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in self.frame_t]
        self.gnss_t = IMU_T0_NS + 200_000_000 * np.arange(10, dtype=np.int64)  # 5 Hz
        self.lat = LAT0 + 0.0001 * np.arange(10)  # north, 0.0001 deg per fix (~11.1 m)
        self.lon = np.full(10, LON0)
        self.pres_t = IMU_T0_NS + 50_000_000 * np.arange(60, dtype=np.int64)  # 20 Hz
        self.height = np.linspace(0, 30, 60)
        self.pressure = 101325.0 * (1 - (400 + self.height) / 44330.8) ** (1 / 0.190263)


def _write_bag(
    path: Path,
    data: _BagData,
    ros1: bool = False,
    compressed: bool = False,
    with_imu: bool = True,
    extra_imu: bool = False,
    encoding: str = "mono8",
    late_frames: bool = False,
    mcap: bool = False,
) -> Path:
    """Write the bag; `encoding` rgb8/bgr8 sends colour frames (padded rows) whose grey is
    `data.frames`' colour version; `late_frames` delays every third frame's bag time past
    the next frame's, so header stamps arrive out of order."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        writer: Any = Writer1(path)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
        ser = ts.serialize_cdr
    msgs: list[tuple[str, str, int, Any]] = []  # topic, type, bag time, message
    if with_imu:
        for t, g, a in zip(data.imu_t.tolist(), data.gyro, data.accel, strict=True):
            msgs.append(("/imu", "sensor_msgs/msg/Imu", t, _imu_msg(ts, t, g, a, ros1)))
        t = int(data.imu_t[5])  # an exact duplicate stamp, with other values: dropped
        dup = _imu_msg(ts, t, data.gyro[0] + 1, data.accel[0], ros1)
        msgs.append(("/imu", "sensor_msgs/msg/Imu", t + 1, dup))
    if extra_imu:
        t = int(data.imu_t[0])
        other = _imu_msg(ts, t, data.gyro[0], data.accel[0], ros1)
        msgs.append(("/imu2", "sensor_msgs/msg/Imu", t, other))
    for i, (t, img) in enumerate(zip(data.frame_t.tolist(), data.frames, strict=True)):
        t_bag = t + (150_000_000 if late_frames and i % 3 == 1 else 0)
        if compressed:
            ok, png = cv2.imencode(".png", img)
            assert ok
            m = T["sensor_msgs/msg/CompressedImage"](
                header=_stamp(ts, t, ros1), format="png", data=np.frombuffer(png, np.uint8)
            )
            msgs.append(("/cam/image/compressed", "sensor_msgs/msg/CompressedImage", t_bag, m))
        elif encoding != "mono8":
            colour = data.colour[i] if encoding == "rgb8" else data.colour[i][..., ::-1]
            padded = np.zeros((24, 32 * 3 + 4), np.uint8)  # step > width * 3
            padded[:, : 32 * 3] = colour.reshape(24, -1)
            m = T["sensor_msgs/msg/Image"](
                header=_stamp(ts, t, ros1),
                height=24,
                width=32,
                encoding=encoding,
                is_bigendian=0,
                step=32 * 3 + 4,
                data=padded.reshape(-1),
            )
            msgs.append(("/cam/image", "sensor_msgs/msg/Image", t_bag, m))
        else:
            m = T["sensor_msgs/msg/Image"](
                header=_stamp(ts, t, ros1),
                height=24,
                width=32,
                encoding="mono8",
                is_bigendian=0,
                step=32,
                data=img.reshape(-1).copy(),
            )
            msgs.append(("/cam/image", "sensor_msgs/msg/Image", t_bag, m))
    if not compressed:
        k = np.array([40.0, 0, 16, 0, 41.0, 12, 0, 0, 1])
        kw = {"D": np.zeros(5), "K": k, "R": np.eye(3).ravel(), "P": np.zeros(12)}
        if not ros1:
            kw = {name.lower(): value for name, value in kw.items()}
        roi = T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        info = T["sensor_msgs/msg/CameraInfo"](
            header=_stamp(ts, int(data.frame_t[0]), ros1),
            height=24,
            width=32,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **kw,
        )
        msgs.append(("/cam/camera_info", "sensor_msgs/msg/CameraInfo", int(data.frame_t[0]), info))
    status = T["sensor_msgs/msg/NavSatStatus"]
    for i, t in enumerate(data.gnss_t.tolist()):
        cov = np.diag([4.0, 4.0, 9.0]).ravel()
        m = T["sensor_msgs/msg/NavSatFix"](
            header=_stamp(ts, t, ros1),
            status=status(status=0, service=1),
            latitude=data.lat[i],
            longitude=data.lon[i],
            altitude=ALT0 + i,
            position_covariance=cov,
            position_covariance_type=2,
        )
        msgs.append(("/fix", "sensor_msgs/msg/NavSatFix", t, m))
    t_nf = int(data.gnss_t[-1]) + 100_000_000  # no fix: dropped
    m = T["sensor_msgs/msg/NavSatFix"](
        header=_stamp(ts, t_nf, ros1),
        status=status(status=-1, service=1),
        latitude=0.0,
        longitude=0.0,
        altitude=0.0,
        position_covariance=np.zeros(9),
        position_covariance_type=0,
    )
    msgs.append(("/fix", "sensor_msgs/msg/NavSatFix", t_nf, m))
    for t, p in zip(data.pres_t.tolist(), data.pressure, strict=True):
        m = T["sensor_msgs/msg/FluidPressure"](
            header=_stamp(ts, t, ros1), fluid_pressure=p, variance=0.0
        )
        msgs.append(("/baro", "sensor_msgs/msg/FluidPressure", t, m))

    with writer:
        conns = {}
        for topic, msgtype, _, _ in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for topic, msgtype, t, m in sorted(msgs, key=lambda x: x[2]):
            writer.write(conns[topic], t, ser(m, msgtype))
    return path


@pytest.fixture(scope="module")
def bag_data() -> _BagData:
    return _BagData()


def _check_imported(fl: Flight, data: _BagData, frames: list[np.ndarray] | None = None) -> None:
    imu = fl.read_imu()
    np.testing.assert_array_equal(imu.t_ns, data.imu_t)
    np.testing.assert_array_equal(imu.gyro_radps, data.gyro)  # the first of a duplicate pair
    np.testing.assert_array_equal(imu.accel_mps2, data.accel)
    assert fl.imu_info.rate_hz == pytest.approx(100.0)
    np.testing.assert_array_equal(fl.camera_t_ns, data.frame_t[1:])  # first one before the IMU
    for f, want in zip(list(fl.frames()), (frames or data.frames)[1:], strict=True):
        assert f.ok and f.image_gray_u8 is not None
        np.testing.assert_array_equal(f.image_gray_u8, want)
    assert fl.camera_info is not None and fl.camera_info.rate_hz == pytest.approx(10.0)
    assert (fl.camera_info.width_px, fl.camera_info.height_px) == (32, 24)
    gnss = read_gnss(fl.root)
    assert gnss is not None
    t, v = gnss
    np.testing.assert_array_equal(t, data.gnss_t)  # the no-fix message is dropped
    assert fl.meta.origin_crs_xy == (LON0, LAT0)
    # 0.0001 deg of latitude is 11.1 m north here (WGS84 meridian arc); east stays 0.
    north_per_fix = 0.0001 * np.pi / 180 * 6_367_000
    np.testing.assert_allclose(v[:, 4], north_per_fix * np.arange(10), rtol=2e-3)
    np.testing.assert_allclose(v[:, 3], 0.0, atol=1e-3)
    np.testing.assert_allclose(v[:, 5], np.arange(10.0))  # up = alt - alt0
    np.testing.assert_allclose(v[:, 6:8], [[2.0, 3.0]] * 10)  # std from the covariance
    alt = fl.read_altitude()
    assert alt is not None and fl.meta.altitude_source == "baro0"
    np.testing.assert_array_equal(alt.t_ns, data.pres_t)
    np.testing.assert_allclose(alt.altitude_m, data.height, atol=1e-6)
    assert fl.altitude_info is not None and fl.altitude_info.rate_hz == pytest.approx(20.0)
    assert fl.meta.source["dropped"]["imu_duplicate"] == 1
    assert fl.meta.source["dropped"]["frames_before_imu"] == 1


@pytest.mark.parametrize("mcap", [False, True], ids=["sqlite3", "mcap"])
def test_ros2_bag_round_trip(tmp_path: Path, bag_data: _BagData, mcap: bool) -> None:
    bag = _write_bag(tmp_path / "bag2", bag_data, mcap=mcap, late_frames=True)
    fl = Flight.open(import_bag(bag, tmp_path / "flight", progress=True))
    _check_imported(fl, bag_data)
    assert fl.camera_info is not None
    assert fl.camera_info.intrinsics == (40.0, 41.0, 16.0, 12.0)  # from the CameraInfo topic
    assert fl.meta.source["importer"] == "rosbag2"
    assert fl.meta.source["topics"]["camera_info"] == "/cam/camera_info"


def test_ros1_bag_with_compressed_images(tmp_path: Path, bag_data: _BagData) -> None:
    # No CameraInfo in this bag: no invented intrinsics, the calibration must be given.
    bag = _write_bag(tmp_path / "flight.bag", bag_data, ros1=True, compressed=True)
    with pytest.raises(FlightLogError, match=r"no sensor_msgs/CameraInfo .* --camera") as err:
        import_bag(bag, tmp_path / "none")
    assert "\n" not in str(err.value) and not (tmp_path / "none").exists()
    calib = tmp_path / "camera.yaml"
    calib.write_text(
        "resolution: [32, 24]\nintrinsics: [20.0, 20.5, 15.5, 11.5]\n"
        "distortion_model: equidistant\ndistortion_coefficients: [0.01, 0.0, 0.0, 0.0]\n"
        "camera_mount: fixed\n"
    )
    fl = Flight.open(import_bag(bag, tmp_path / "flight", camera=calib))
    _check_imported(fl, bag_data)
    assert fl.camera_info is not None
    assert fl.camera_info.intrinsics == (20.0, 20.5, 15.5, 11.5)
    assert fl.camera_info.distortion_model == "equidistant"
    assert fl.meta.camera_mount == "fixed"
    assert fl.meta.source["importer"] == "rosbag1"
    calib.write_text("resolution: [64, 48]\nintrinsics: [40.0, 40.0, 31.5, 23.5]\n")
    with pytest.raises(FlightLogError, match=r"resolution 64x48, the images of .* are 32x24"):
        import_bag(bag, tmp_path / "other", camera=calib)


def test_ros1_bag_raw_images_and_camera_info(tmp_path: Path, bag_data: _BagData) -> None:
    bag = _write_bag(tmp_path / "raw.bag", bag_data, ros1=True)
    fl = Flight.open(import_bag(bag, tmp_path / "flight"))
    _check_imported(fl, bag_data)
    assert fl.camera_info is not None and fl.camera_info.intrinsics == (40.0, 41.0, 16.0, 12.0)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8"])
def test_bag_colour_images_to_grey(tmp_path: Path, bag_data: _BagData, encoding: str) -> None:
    bag = _write_bag(tmp_path / "colour", bag_data, encoding=encoding)
    fl = Flight.open(import_bag(bag, tmp_path / "flight"))
    grey = [cv2.cvtColor(c, cv2.COLOR_RGB2GRAY) for c in bag_data.colour]
    _check_imported(fl, bag_data, frames=grey)


def test_trim_keeps_the_flight_and_drops_a_startup_glitch() -> None:
    from replay.flight.import_common import _trim_imu

    t = np.concatenate([[0], 10**9 + 5_000_000 * np.arange(400)]).astype(np.int64)
    dropped: dict[str, int] = {}
    assert _trim_imu(t, Path("x"), dropped) == slice(1, 401)
    assert dropped == {"imu_start_fragment": 1}
    # A gap inside the flight stays (strict opening refuses it; tolerant opening skips it).
    two = 10**9 + 5_000_000 * np.arange(800, dtype=np.int64)  # 4 s
    inner = np.concatenate([two[:400], two[400:] + 10**9])  # 2 s, gap, 2 s
    assert _trim_imu(inner, Path("x"), {}) == slice(0, 800)


def test_bag_topic_choice(tmp_path: Path, bag_data: _BagData) -> None:
    bag = _write_bag(tmp_path / "two_imus", bag_data, extra_imu=True)
    with pytest.raises(FlightLogError, match=r"several IMU topics \(/imu, /imu2\)") as err:
        import_bag(bag, tmp_path / "a")
    assert str(bag) in str(err.value) and "\n" not in str(err.value)
    fl = Flight.open(import_bag(bag, tmp_path / "b", imu_topic="/imu", image_topic=""))
    assert not fl.has_camera and len(fl.imu_t_ns) == N_IMU
    with pytest.raises(FlightLogError, match=r"no topic '/nope'; IMU topics: /imu, /imu2"):
        import_bag(bag, tmp_path / "c", imu_topic="/nope")
    with pytest.raises(FlightLogError, match=r"topic /fix is sensor_msgs/msg/NavSatFix"):
        import_bag(bag, tmp_path / "d", imu_topic="/fix")


def test_bag_bad_inputs(tmp_path: Path, bag_data: _BagData) -> None:
    with pytest.raises(FlightLogError, match=r"missing\.bag: no such bag"):
        import_bag(tmp_path / "missing.bag", tmp_path / "a")
    for name in ("notes.bag", "notes.mcap", "notes.db3"):
        text = tmp_path / name
        text.write_text("not a bag\n" * 10)
        with pytest.raises(FlightLogError, match=rf"{name}: not a readable ROS bag") as err:
            import_bag(text, tmp_path / "b")
        assert "\n" not in str(err.value)
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(FlightLogError, match=r"empty_dir: not a readable ROS bag"):
        import_bag(tmp_path / "empty_dir", tmp_path / "b")
    no_imu = _write_bag(tmp_path / "no_imu", bag_data, with_imu=False)
    with pytest.raises(FlightLogError, match=r"no_imu: no IMU topic \(sensor_msgs/msg/Imu\)"):
        import_bag(no_imu, tmp_path / "c")
    assert not any(p.name.startswith(("a", "b", "c")) for p in tmp_path.iterdir())


def test_overwrite(tmp_path: Path, bag_data: _BagData) -> None:
    from geonav.errors import InputError

    bag = _write_bag(tmp_path / "bag", bag_data)
    out = import_bag(bag, tmp_path / "flight")
    with pytest.raises(InputError, match="already exists"):
        import_bag(bag, out)
    assert import_bag(bag, out, overwrite=True) == out
    Flight.open(out)


def test_pressure_altitude() -> None:
    assert pressure_altitude_m(101325.0) == 0.0
    assert pressure_altitude_m(89874.6) == pytest.approx(1000.0, abs=1.0)  # ISA table
