"""The flight folder layout (EuRoC/ASL), its sensor descriptions, and the writer.

::

    FLIGHT/mav0/imu0/data.csv        #timestamp [ns], w_RS_S_[xyz] [rad s^-1], a_RS_S_[xyz] [m s^-2]
    FLIGHT/mav0/imu0/sensor.yaml     rate_hz, noise densities and random walks (EuRoC keys), T_BS
    FLIGHT/mav0/cam0/data.csv        #timestamp [ns], filename
    FLIGHT/mav0/cam0/data/<t_ns>.png
    FLIGHT/mav0/cam0/sensor.yaml     rate_hz, resolution, intrinsics [fu, fv, cu, cv], T_BS
    FLIGHT/mav0/baro0/data.csv       #timestamp [ns], altitude [m]       (geonav's addition)
    FLIGHT/mav0/baro0/sensor.yaml    rate_hz, altitude noise, and optionally its drift
                                     (a random walk) and initial offset
    FLIGHT/mav0/gnss0/data.csv       #timestamp [ns], lat, lon [deg], alt [m], world p_xyz [m],
                                     std_horizontal, std_vertical [m] (geonav's addition: a
                                     reference track from GNSS, never used for navigation)
    FLIGHT/mav0/state_groundtruth_estimate0/data.csv   EuRoC's 17 columns (optional)
    FLIGHT/mav0/geonav.yaml          map reference (CRS + origin), gravity, altitude source,
                                     camera mount; what EuRoC lacks

`T_BS` is EuRoC's sensor-to-body transform, body_T_sensor. Everything is
written under a temporary name and renamed into place when the writer closes
without error.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import cv2
import numpy as np
import numpy.typing as npt
import yaml

from geonav.errors import InputError
from geonav.files import atomic_dir
from geonav.imaging.camera import BODY_R_CAM
from geonav.imaging.live_camera import LiveCamera

logger = logging.getLogger(__name__)

MAV = "mav0"
IMU = "imu0"
CAM = "cam0"
BARO = "baro0"
GT = "state_groundtruth_estimate0"
GNSS = "gnss0"
META = "geonav.yaml"
FORMAT_VERSION = 1

IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
CAM_HEADER = "#timestamp [ns],filename"
BARO_HEADER = "#timestamp [ns],altitude [m]"
GNSS_HEADER = (
    "#timestamp [ns],latitude [deg],longitude [deg],altitude [m],"
    "p_x [m],p_y [m],p_z [m],std_horizontal [m],std_vertical [m]"
)
GT_HEADER = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
    "q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
    "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
    "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)


class FlightLogError(InputError):
    """A flight folder that is missing parts or holds bad data; the message names the file."""


def _identity() -> npt.NDArray[np.float64]:
    return np.eye(4)


@dataclass(frozen=True)
class ImuInfo:
    """imu0/sensor.yaml: rate and the continuous-time noise model, EuRoC's key names."""

    rate_hz: float = 200.0
    """Declared sample rate [Hz]."""
    gyroscope_noise_density: float = 0.0
    """Gyro white noise [rad/s/sqrt(Hz)]."""
    gyroscope_random_walk: float = 0.0
    """Gyro bias diffusion [rad/s^2/sqrt(Hz)]."""
    accelerometer_noise_density: float = 0.0
    """Accel white noise [m/s^2/sqrt(Hz)]."""
    accelerometer_random_walk: float = 0.0
    """Accel bias diffusion [m/s^3/sqrt(Hz)]."""
    body_T_imu: npt.NDArray[np.float64] = field(default_factory=_identity)
    """EuRoC T_BS, 4x4."""
    comment: str = ""
    """Free text (the sensor's name)."""


@dataclass(frozen=True)
class CameraInfo:
    """cam0/sensor.yaml: a pinhole camera."""

    rate_hz: float
    """Declared frame rate [Hz]."""
    width_px: int
    """Image width [px]."""
    height_px: int
    """Image height [px]."""
    intrinsics: tuple[float, float, float, float]
    """fu, fv, cu, cv [px]."""
    body_T_cam: npt.NDArray[np.float64] = field(default_factory=_identity)
    """EuRoC T_BS, 4x4."""
    distortion_model: str = "radial-tangential"
    """EuRoC's distortion model name."""
    distortion_coefficients: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    """Distortion coefficients (zeros: none)."""
    comment: str = ""
    """Free text."""


@dataclass(frozen=True)
class AltitudeInfo:
    """baro0/sensor.yaml: an altitude source (barometer or altimeter)."""

    rate_hz: float = 25.0
    """Declared sample rate [Hz]."""
    noise_m: float = 0.0
    """Altitude white-noise standard deviation [m]."""
    random_walk_m_per_sqrt_s: float = 0.0
    """Drift of the altitude's offset, a random walk [m/sqrt(s)]; 0: not declared."""
    offset_sigma_m: float = 0.0
    """Standard deviation of the offset at the start [m]; 0: not declared."""
    kind: str = "barometer"
    """barometer or altimeter."""
    comment: str = ""
    """Free text."""


@dataclass(frozen=True)
class FlightMeta:
    """mav0/geonav.yaml: what EuRoC lacks."""

    crs_wkt: str | None = None
    """The world frame's CRS (None: a local frame); the world is ENU at `origin_crs_xy`."""
    origin_crs_xy: tuple[float, float] = (0.0, 0.0)
    """World origin in that CRS."""
    gravity_mps2: float = 9.81
    """Gravity magnitude the IMU data assume [m/s^2]."""
    altitude_source: str = "none"
    """Which stream gives altitude: baro0, or none."""
    camera_mount: str = "gimbal_nadir"
    """gimbal_nadir: roll and pitch stabilised, yaw follows the body; or fixed (T_BS)."""
    source: dict[str, Any] = field(default_factory=dict)
    """Where the flight came from (simulator settings, importer and original file)."""


CAMERA_MOUNTS = {"gimbal_nadir": "gimbal", "fixed": "fixed"}
"""geonav.yaml's `camera_mount` values and the `LiveCamera.mount` each is."""


def live_camera(info: CameraInfo, camera_mount: str = "gimbal_nadir") -> LiveCamera:
    """The flight's camera (cam0/sensor.yaml, geonav.yaml's `camera_mount`) as a model.

    A `T_BS` without rotation (what a sensor.yaml without `T_BS` reads as; a camera along
    body z would look at the sky) is taken as the nadir camera, image up along body
    forward, that geonav's flights have always meant.

    Raises:
        ValueError: A mount, model or coefficient count that cannot be.
    """
    mount = CAMERA_MOUNTS.get(camera_mount)
    if mount is None:
        raise ValueError(
            f"camera_mount must be one of {sorted(CAMERA_MOUNTS)}, got {camera_mount!r}"
        )
    coefficients = info.distortion_coefficients
    if info.distortion_model in ("radial-tangential", "equidistant") and not any(coefficients):
        model, coefficients = "none", ()
    else:
        model = info.distortion_model
    body_T_cam = np.array(info.body_T_cam, dtype=np.float64)
    if np.allclose(body_T_cam[:3, :3], np.eye(3)):
        body_T_cam[:3, :3] = BODY_R_CAM
    return LiveCamera(
        info.width_px, info.height_px, info.intrinsics, model, coefficients, body_T_cam, mount
    )


# -- YAML in EuRoC's style ----------------------------------------------------------------------


def _t_bs_yaml(t: npt.NDArray[np.float64]) -> str:
    rows = [", ".join(repr(float(v)) for v in row) for row in np.asarray(t).reshape(4, 4)]
    body = ",\n         ".join(rows)
    return f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{body}]\n"


def imu_yaml(info: ImuInfo) -> str:
    """imu0/sensor.yaml text, as EuRoC writes it."""
    return (
        "sensor_type: imu\n"
        f"comment: {json_str(info.comment)}\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        f"{_t_bs_yaml(info.body_T_imu)}"
        f"rate_hz: {info.rate_hz!r}\n\n"
        "# inertial sensor noise model parameters (static)\n"
        f"gyroscope_noise_density: {info.gyroscope_noise_density!r}  # [ rad / s / sqrt(Hz) ]\n"
        f"gyroscope_random_walk: {info.gyroscope_random_walk!r}  # [ rad / s^2 / sqrt(Hz) ]\n"
        f"accelerometer_noise_density: {info.accelerometer_noise_density!r}"
        "  # [ m / s^2 / sqrt(Hz) ]\n"
        f"accelerometer_random_walk: {info.accelerometer_random_walk!r}  # [ m / s^3 / sqrt(Hz) ]\n"
    )


def camera_yaml(info: CameraInfo) -> str:
    """cam0/sensor.yaml text, as EuRoC writes it."""
    fu, fv, cu, cv = (repr(float(v)) for v in info.intrinsics)
    dist = ", ".join(repr(float(v)) for v in info.distortion_coefficients)
    return (
        "sensor_type: camera\n"
        f"comment: {json_str(info.comment)}\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        f"{_t_bs_yaml(info.body_T_cam)}\n"
        "# Camera specific definitions.\n"
        f"rate_hz: {info.rate_hz!r}\n"
        f"resolution: [{info.width_px}, {info.height_px}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: [{fu}, {fv}, {cu}, {cv}] #fu, fv, cu, cv\n"
        f"distortion_model: {info.distortion_model}\n"
        f"distortion_coefficients: [{dist}]\n"
    )


def altitude_yaml(info: AltitudeInfo) -> str:
    """baro0/sensor.yaml text."""
    return (
        f"sensor_type: {info.kind}\n"
        f"comment: {json_str(info.comment)}\n"
        f"rate_hz: {info.rate_hz!r}\n"
        f"altitude_noise_density: {info.noise_m!r}  # [ m ] white-noise std per sample\n"
        f"altitude_random_walk: {info.random_walk_m_per_sqrt_s!r}  # [ m / sqrt(s) ] offset drift\n"
        f"altitude_offset_sigma: {info.offset_sigma_m!r}  # [ m ] offset std at the start\n"
    )


def json_str(text: str) -> str:
    """A YAML-safe scalar for free text (JSON strings are valid YAML)."""
    import json

    return json.dumps(text)


# -- the writer ---------------------------------------------------------------------------------


class FlightWriter:
    """Write a flight folder, streaming; atomic on close.

    Use as a context manager::

        with FlightWriter(out, imu=ImuInfo(...), meta=FlightMeta(...)) as w:
            w.append_imu(t_ns, gyro_radps, accel_mps2)
            w.add_frame(t_ns, image)

    On an exception nothing is left at `out`.
    """

    def __init__(
        self,
        root: Path | str,
        imu: ImuInfo | None,
        meta: FlightMeta | None = None,
        camera: CameraInfo | None = None,
        altitude: AltitudeInfo | None = None,
        ground_truth: bool = False,
        gnss: bool = False,
        overwrite: bool = False,
        png_compression: int = 1,
    ) -> None:
        self.root = Path(root)
        self.imu, self.camera, self.altitude = imu, camera, altitude
        self.meta = meta or FlightMeta()
        self._ground_truth = ground_truth
        self._gnss = gnss
        self._overwrite = overwrite
        self._png = [cv2.IMWRITE_PNG_COMPRESSION, png_compression]
        self._stack = contextlib.ExitStack()
        self._files: dict[str, IO[str]] = {}
        self._last_t: dict[str, int] = {}
        self._tmp: Path | None = None

    def __enter__(self) -> FlightWriter:
        self._tmp = self._stack.enter_context(atomic_dir(self.root, overwrite=self._overwrite))
        mav = self._tmp / MAV
        if self.imu is not None:
            self._open(IMU, IMU_HEADER, imu_yaml(self.imu))
        if self.camera is not None:
            (mav / CAM / "data").mkdir(parents=True)
            self._open(CAM, CAM_HEADER, camera_yaml(self.camera))
        if self.altitude is not None:
            self._open(BARO, BARO_HEADER, altitude_yaml(self.altitude))
        if self._ground_truth:
            self._open(GT, GT_HEADER, None)
        if self._gnss:
            self._open(GNSS, GNSS_HEADER, None)
        return self

    def _open(self, name: str, header: str, sensor_yaml: str | None) -> None:
        assert self._tmp is not None  # noqa: S101  (set in __enter__)
        d = self._tmp / MAV / name
        d.mkdir(parents=True, exist_ok=True)
        if sensor_yaml is not None:
            (d / "sensor.yaml").write_text(sensor_yaml)
        f = self._stack.enter_context((d / "data.csv").open("w", newline="\n"))
        f.write(header + "\n")
        self._files[name] = f

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc is None:
                self._finish()
        finally:
            # Files close first; the folder is renamed into place only without an exception.
            self._stack.__exit__(exc_type, exc, tb)

    def _finish(self) -> None:
        assert self._tmp is not None  # noqa: S101
        for f in self._files.values():
            f.flush()
        meta = {
            "format": "geonav-euroc",
            "format_version": FORMAT_VERSION,
            "world": {
                "crs_wkt": self.meta.crs_wkt,
                "origin_crs_xy": [float(v) for v in self.meta.origin_crs_xy],
                "frame": "enu" if self.meta.crs_wkt else "local",
            },
            "gravity_mps2": self.meta.gravity_mps2,
            "altitude_source": self.meta.altitude_source,
            "camera_mount": self.meta.camera_mount,
            "time": "int64 nanoseconds, one clock for every stream",
            "source": self.meta.source,
        }
        (self._tmp / MAV / META).write_text(yaml.safe_dump(meta, sort_keys=False))

    def _check_times(self, name: str, t_ns: npt.NDArray[np.int64]) -> None:
        t = np.asarray(t_ns, dtype=np.int64)
        prev = self._last_t.get(name)
        if len(t) and ((prev is not None and t[0] <= prev) or np.any(np.diff(t) <= 0)):
            raise ValueError(f"{name}: timestamps must increase strictly")
        if len(t):
            self._last_t[name] = int(t[-1])

    def append_imu(
        self,
        t_ns: npt.ArrayLike,
        gyro_radps: npt.ArrayLike,
        accel_mps2: npt.ArrayLike,
    ) -> None:
        """Append IMU samples: t (N,) [ns], gyro (N, 3) [rad/s], accel (N, 3) [m/s^2]."""
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        self._check_times(IMU, t)
        rows = np.column_stack([np.asarray(gyro_radps, float), np.asarray(accel_mps2, float)])
        _write_rows(self._files[IMU], t, rows)

    def append_altitude(self, t_ns: npt.ArrayLike, altitude_m: npt.ArrayLike) -> None:
        """Append altitude samples: t (N,) [ns], altitude (N,) [m]."""
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        self._check_times(BARO, t)
        _write_rows(self._files[BARO], t, np.asarray(altitude_m, float).reshape(-1, 1))

    def append_ground_truth(
        self,
        t_ns: npt.ArrayLike,
        world_t_body: npt.ArrayLike,
        world_quat_wxyz_body: npt.ArrayLike,
        velocity_world_mps: npt.ArrayLike,
        bias_gyro_radps: npt.ArrayLike,
        bias_accel_mps2: npt.ArrayLike,
    ) -> None:
        """Append true states (EuRoC's column order)."""
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        self._check_times(GT, t)
        cols = [
            world_t_body,
            world_quat_wxyz_body,
            velocity_world_mps,
            bias_gyro_radps,
            bias_accel_mps2,
        ]
        rows = np.column_stack([np.asarray(c, float).reshape(len(t), -1) for c in cols])
        _write_rows(self._files[GT], t, rows)

    def append_gnss(
        self,
        t_ns: npt.ArrayLike,
        lat_lon_alt: npt.ArrayLike,
        world_xyz: npt.ArrayLike,
        std_h_v_m: npt.ArrayLike,
    ) -> None:
        """Append GNSS fixes.

        Args:
            t_ns: (N,) times [ns].
            lat_lon_alt: (N, 3) latitude, longitude [deg], altitude [m].
            world_xyz: (N, 3) position in the flight's world frame [m].
            std_h_v_m: (N, 2) horizontal and vertical standard deviations [m].
        """
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        self._check_times(GNSS, t)
        cols = [lat_lon_alt, world_xyz, std_h_v_m]
        rows = np.column_stack([np.asarray(c, float).reshape(len(t), -1) for c in cols])
        _write_rows(self._files[GNSS], t, rows)

    def add_frame(self, t_ns: int, image_gray_u8: npt.NDArray[np.uint8]) -> None:
        """Add one camera frame, written as ``cam0/data/<t_ns>.png``."""
        if self.camera is None or self._tmp is None:
            raise ValueError("add_frame needs a CameraInfo and an open writer")
        shape = (self.camera.height_px, self.camera.width_px)
        if image_gray_u8.shape != shape or image_gray_u8.dtype != np.uint8:
            raise ValueError(
                f"frame must be uint8 {shape}, got {image_gray_u8.dtype} {image_gray_u8.shape}"
            )
        self._check_times(CAM, np.array([t_ns]))
        name = f"{int(t_ns)}.png"
        path = self._tmp / MAV / CAM / "data" / name
        if not cv2.imwrite(str(path), image_gray_u8, self._png):
            raise OSError(f"{path}: could not write the image")
        self._files[CAM].write(f"{int(t_ns)},{name}\n")

    def add_frame_file(self, t_ns: int, source: Path) -> None:
        """Add one camera frame as a copy of an image file (``cam0/data/<t_ns><suffix>``)."""
        if self.camera is None or self._tmp is None:
            raise ValueError("add_frame_file needs a CameraInfo and an open writer")
        self._check_times(CAM, np.array([t_ns]))
        name = f"{int(t_ns)}{Path(source).suffix.lower()}"
        shutil.copyfile(source, self._tmp / MAV / CAM / "data" / name)
        self._files[CAM].write(f"{int(t_ns)},{name}\n")

    def add_text(self, relative_path: str, text: str) -> None:
        """Write a text file at ``mav0/<relative_path>`` (a table geonav adds to a stream)."""
        if self._tmp is None:
            raise ValueError("add_text needs an open writer")
        path = self._tmp / MAV / relative_path
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def _write_rows(f: IO[str], t_ns: npt.NDArray[np.int64], values: npt.NDArray[np.float64]) -> None:
    """Rows of `t_ns, values...`; floats in repr form, so a re-read is equal to the bit."""
    if values.shape[0] != len(t_ns):
        raise ValueError(f"{len(t_ns)} timestamps but {values.shape[0]} rows of values")
    if not np.all(np.isfinite(values)):
        raise ValueError("values must be finite")
    f.writelines(
        f"{t}," + ",".join(map(repr, row)) + "\n"
        for t, row in zip(t_ns.tolist(), values.tolist(), strict=True)
    )
