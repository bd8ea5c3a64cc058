"""Reading and validating flight folders (the EuRoC/ASL layout of `replay.flight.format`).

`Flight.open` checks every stream line by line without keeping the samples in
memory (only their timestamps; `replay.flight.streams`): out-of-order or duplicate
timestamps, gaps longer than a bound, NaN/inf and malformed rows, missing or unreadable
images and wrong image sizes, an IMU rate far from the declared one, and a camera that
starts before the IMU. Each problem is a one-line `FlightLogError` naming the
file and line. With ``tolerant=True`` bad rows and frames are marked bad and
skipped instead, and `Flight.report` says how many.

Samples are then read lazily: `iter_imu` in chunks, `frames` one image at a
time, so a one-hour flight is never loaded at once. A real EuRoC folder (IMU
only, or IMU + camera, no geonav.yaml) opens as it is; so does a photo set (camera
and GNSS, no IMU: `replay.flight.photos`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import yaml

from factors.imu import ImuNoise
from geonav.records import AltitudeBlock, CameraFrame, GnssBlock, GroundTruth, ImuBlock
from replay.flight.format import (
    BARO,
    CAM,
    GNSS,
    GT,
    IMU,
    MAV,
    META,
    AltitudeInfo,
    CameraInfo,
    FlightLogError,
    FlightMeta,
    ImuInfo,
    live_camera,
)
from replay.flight.streams import (
    CsvScan,
    ValidationLimits,
    ValidationReport,
    iter_rows,
    png_size,
    scan_csv,
)

logger = logging.getLogger(__name__)

I64Array = npt.NDArray[np.int64]


def read_camera_yaml(p: Path) -> tuple[CameraInfo, str]:
    """A camera calibration in cam0/sensor.yaml's keys, and its `camera_mount` key.

    EuRoC/Kalibr keys: resolution, intrinsics [fu, fv, cu, cv], distortion_model,
    distortion_coefficients, T_BS; `camera_mount` (gimbal_nadir or fixed, default
    gimbal_nadir) is geonav's, for a calibration file given on its own.

    Raises:
        FlightLogError: A missing key, or a model, coefficient count or mount that cannot
            be, naming the file.
    """
    d = _load_yaml(p)
    try:
        w, h = (int(v) for v in d["resolution"])
        fu, fv, cu, cv = (float(v) for v in d["intrinsics"])
    except (KeyError, TypeError, ValueError):
        raise FlightLogError(
            f"{p}: expected resolution [w, h] and intrinsics [fu, fv, cu, cv]"
        ) from None
    try:
        coefficients = tuple(float(v) for v in d.get("distortion_coefficients", []))
    except (TypeError, ValueError):
        raise FlightLogError(f"{p}: distortion_coefficients must be a list of numbers") from None
    info = CameraInfo(
        rate_hz=_num(p, d, "rate_hz", 10.0),
        width_px=w,
        height_px=h,
        intrinsics=(fu, fv, cu, cv),
        body_T_cam=_t_bs(p, d),
        distortion_model=str(d.get("distortion_model", "radial-tangential")),
        distortion_coefficients=coefficients,
        comment=str(d.get("comment", "")),
    )
    mount = str(d.get("camera_mount", "gimbal_nadir"))
    try:
        live_camera(info, mount)
    except ValueError as exc:
        raise FlightLogError(f"{p}: {exc}") from None
    return info, mount


def _load_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise FlightLogError(f"{path}: missing")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0]
        raise FlightLogError(f"{path}: expected YAML ({first})") from None
    if not isinstance(data, dict):
        raise FlightLogError(f"{path}: expected a YAML mapping")
    return data


def _t_bs(path: Path, d: dict[str, Any]) -> npt.NDArray[np.float64]:
    t = d.get("T_BS")
    if t is None:
        return np.eye(4)
    try:
        m = np.asarray(t["data"], dtype=np.float64).reshape(4, 4)
    except (KeyError, TypeError, ValueError):
        raise FlightLogError(f"{path}: expected T_BS with 16 numbers in data") from None
    return m


def _num(
    path: Path,
    d: dict[str, Any],
    key: str,
    default: float | None = None,
    minimum: float | None = None,
) -> float:
    v = d.get(key, default)
    try:
        out = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise FlightLogError(f"{path}: expected a number for {key}, got {v!r}") from None
    if not math.isfinite(out):
        raise FlightLogError(f"{path}: expected a finite {key}, got {v!r}")
    if minimum is not None and out < minimum:
        raise FlightLogError(f"{path}: expected {key} >= {minimum:g}, got {v!r}")
    return out


class Flight:
    """An opened, validated flight folder. Use `Flight.open`."""

    def __init__(self, root: Path, tolerant: bool = False) -> None:
        self.root = root
        self.tolerant = tolerant
        self.report = ValidationReport()
        self.imu_info = ImuInfo()
        self.camera_info: CameraInfo | None = None
        self.altitude_info: AltitudeInfo | None = None
        self.meta = FlightMeta()
        self._imu: CsvScan | None = None
        self._cam: CsvScan | None = None
        self._cam_bad: dict[int, str] = {}
        self._alt: CsvScan | None = None
        self._gt: CsvScan | None = None

    # -- opening ----------------------------------------------------------------------------

    @classmethod
    def open(
        cls,
        root: Path | str,
        tolerant: bool = False,
        limits: ValidationLimits | None = None,
    ) -> Flight:
        """Open and validate a flight folder.

        Args:
            root: The folder holding ``mav0/``.
            tolerant: Mark bad rows and frames and skip them instead of refusing the flight.
            limits: Validation bounds.

        A flight with a camera and no imu0/ (a photo set) opens without an IMU.

        Raises:
            FlightLogError: A missing part or bad data (in tolerant mode only what cannot be
                skipped: a missing IMU stream where there is no camera either, unreadable YAML).
        """
        root = Path(root)
        lim = limits or ValidationLimits()
        mav = root / MAV
        if not mav.is_dir():
            raise FlightLogError(f"{root}: expected a flight folder with {MAV}/ (EuRoC layout)")
        fl = cls(root, tolerant)
        rep = fl.report if tolerant else None
        imu_t0: int | None = None
        if (mav / IMU).is_dir() or not (mav / CAM).is_dir():
            fl.imu_info = _read_imu_info(mav / IMU / "sensor.yaml")
            fl._imu = scan_csv(mav / IMU / "data.csv", 6, IMU, rep, lim.max_imu_gap_s)
            imu_t = fl._imu.t_ns
            if len(imu_t) < 2:
                raise FlightLogError(f"{fl._imu.path}: expected at least 2 IMU samples")
            measured = 1e9 / float(np.median(np.diff(imu_t)))
            if abs(measured / fl.imu_info.rate_hz - 1) > lim.imu_rate_tolerance:
                raise FlightLogError(
                    f"{fl._imu.path}: measured IMU rate {measured:.1f} Hz is far from the "
                    f"rate_hz {fl.imu_info.rate_hz:g} that sensor.yaml declares"
                )
            imu_t0 = int(imu_t[0])
        if (mav / META).is_file():
            fl.meta = _read_meta(mav / META)
        if (mav / CAM).is_dir():
            fl._open_camera(mav / CAM, imu_t0, rep)
        if (mav / BARO).is_dir():
            d = _load_yaml(mav / BARO / "sensor.yaml")
            p = mav / BARO / "sensor.yaml"
            fl.altitude_info = AltitudeInfo(
                rate_hz=_num(p, d, "rate_hz", 25.0),
                noise_m=_num(p, d, "altitude_noise_density", 0.0, minimum=0.0),
                random_walk_m_per_sqrt_s=_num(p, d, "altitude_random_walk", 0.0, minimum=0.0),
                offset_sigma_m=_num(p, d, "altitude_offset_sigma", 0.0, minimum=0.0),
                kind=str(d.get("sensor_type", "barometer")),
                comment=str(d.get("comment", "")),
            )
            fl._alt = scan_csv(mav / BARO / "data.csv", 1, BARO, rep, lim.max_altitude_gap_s)
        if (mav / GT / "data.csv").is_file():
            fl._gt = scan_csv(mav / GT / "data.csv", 16, GT, rep, None)
        if (mav / GNSS / "data.csv").is_file():
            scan_csv(mav / GNSS / "data.csv", 8, GNSS, rep, None)  # checked, not read here
        if rep is not None and rep.total_bad:
            logger.warning("%s: %s", root, rep)
        return fl

    def _open_camera(self, cam_dir: Path, imu_t0: int | None, rep: ValidationReport | None) -> None:
        self.camera_info, _ = read_camera_yaml(cam_dir / "sensor.yaml")
        w, h = self.camera_info.width_px, self.camera_info.height_px
        scan = scan_csv(cam_dir / "data.csv", 1, CAM, rep, None, text_column=True)
        bad: dict[int, str] = {}
        for i, (t, name, no) in enumerate(
            zip(scan.t_ns.tolist(), scan.extra, scan.line_no.tolist(), strict=True)
        ):
            img = cam_dir / "data" / name
            problem = None
            if imu_t0 is not None and t < imu_t0:
                problem = (
                    "before the IMU",
                    f"camera frame at {t} ns starts before the first IMU sample {imu_t0}",
                )
            elif not img.is_file():
                problem = ("missing image", f"image {img} is missing")
            else:
                size = png_size(img)
                if img.suffix.lower() == ".png" and size is None:
                    problem = ("unreadable image", f"image {img} is not a readable PNG")
                elif size is not None and size != (w, h):
                    problem = (
                        "wrong image size",
                        f"image {img} is {size[0]}x{size[1]} px, sensor.yaml says {w}x{h}",
                    )
            if problem is not None:
                if rep is None:
                    raise FlightLogError(f"{scan.path}:{no}: {problem[1]}")
                rep.add(CAM, problem[0])
                bad[i] = problem[0]
        self._cam = scan
        self._cam_bad = bad

    # -- reading ----------------------------------------------------------------------------

    @property
    def has_camera(self) -> bool:
        """True when the flight has a camera stream."""
        return self._cam is not None

    @property
    def has_imu(self) -> bool:
        """True when the flight has an IMU stream (a photo set has none)."""
        return self._imu is not None

    def _require_imu(self) -> CsvScan:
        if self._imu is None:
            raise FlightLogError(
                f"{self.root}: this flight has no IMU stream ({MAV}/{IMU}); a photo set is "
                "for geonav localize"
            )
        return self._imu

    @property
    def has_ground_truth(self) -> bool:
        """True when the flight has state_groundtruth_estimate0."""
        return self._gt is not None

    @property
    def imu_t_ns(self) -> I64Array:
        """Times of the good IMU samples [ns]."""
        return self._require_imu().t_ns

    @property
    def camera_t_ns(self) -> I64Array:
        """Times of all listed camera frames, good and bad [ns]."""
        return np.zeros(0, np.int64) if self._cam is None else self._cam.t_ns

    def iter_imu(self, chunk_rows: int = 20_000) -> Iterator[ImuBlock]:
        """Good IMU samples in chunks of at most `chunk_rows`, in time order."""
        for t, v in iter_rows(self._require_imu(), 6, chunk_rows):
            yield ImuBlock(t, np.ascontiguousarray(v[:, :3]), np.ascontiguousarray(v[:, 3:]))

    def read_imu(self) -> ImuBlock:
        """All good IMU samples at once (short flights; prefer `iter_imu`)."""
        blocks = list(self.iter_imu())
        return ImuBlock(
            np.concatenate([b.t_ns for b in blocks]),
            np.concatenate([b.gyro_radps for b in blocks]),
            np.concatenate([b.accel_mps2 for b in blocks]),
        )

    def imu_noise(self) -> ImuNoise:
        """The IMU noise model of ``imu0/sensor.yaml`` (EuRoC's keys)."""
        info = self.imu_info
        return ImuNoise.from_euroc(
            {
                "gyroscope_noise_density": info.gyroscope_noise_density,
                "gyroscope_random_walk": info.gyroscope_random_walk,
                "accelerometer_noise_density": info.accelerometer_noise_density,
                "accelerometer_random_walk": info.accelerometer_random_walk,
            }
        )

    def read_altitude(self) -> AltitudeBlock | None:
        """The altitude stream, or None."""
        if self._alt is None:
            return None
        parts = list(iter_rows(self._alt, 1, 1 << 30))
        if not parts:
            return AltitudeBlock(np.zeros(0, np.int64), np.zeros(0))
        return AltitudeBlock(parts[0][0], parts[0][1][:, 0].copy())

    def read_ground_truth(self) -> GroundTruth | None:
        """The ground-truth stream, or None."""
        if self._gt is None:
            return None
        parts = list(iter_rows(self._gt, 16, 1 << 30))
        t, v = parts[0] if parts else (np.zeros(0, np.int64), np.zeros((0, 16)))
        return GroundTruth(
            t,
            v[:, 0:3].copy(),
            v[:, 3:7].copy(),
            v[:, 7:10].copy(),
            v[:, 10:13].copy(),
            v[:, 13:16].copy(),
        )

    def read_gnss(self) -> GnssBlock | None:
        """The GNSS reference track (gnss0), or None."""
        p = self.root / MAV / GNSS / "data.csv"
        if not p.is_file():
            return None
        scan = scan_csv(p, 8, GNSS, None, None)
        parts = list(iter_rows(scan, 8, 1 << 30))
        t, v = parts[0] if parts else (np.zeros(0, np.int64), np.zeros((0, 8)))
        return GnssBlock(t, v[:, 0:3].copy(), v[:, 3:6].copy(), v[:, 6:8].copy())

    def frame(self, index: int) -> CameraFrame:
        """Camera frame `index` (of all listed frames), read now."""
        if self._cam is None:
            raise FlightLogError(f"{self.root}: this flight has no camera stream")
        t = int(self._cam.t_ns[index])
        reason = self._cam_bad.get(index)
        if reason is not None:
            return CameraFrame(t, None, reason)
        path = self.root / MAV / CAM / "data" / self._cam.extra[index]
        img: npt.NDArray[np.uint8] | None = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)  # type: ignore[assignment]
        if img is None:
            if not self.tolerant:
                raise FlightLogError(f"{path}: unreadable image (open with --tolerant to skip)")
            self.report.add(CAM, "unreadable image")
            self._cam_bad[index] = "unreadable image"
            return CameraFrame(t, None, "unreadable image")
        if self.camera_info is not None and img.shape != (
            self.camera_info.height_px,
            self.camera_info.width_px,
        ):
            why = f"{img.shape[1]}x{img.shape[0]} px, not as sensor.yaml says"
            if not self.tolerant:
                raise FlightLogError(f"{path}: image is {why}")
            self._cam_bad[index] = "wrong image size"
            return CameraFrame(t, None, "wrong image size")
        return CameraFrame(t, img)

    def frames(self) -> Iterator[CameraFrame]:
        """Every listed camera frame in time order, read one at a time."""
        for i in range(len(self.camera_t_ns)):
            yield self.frame(i)

    def summary(self) -> dict[str, Any]:
        """Streams, sample counts and time spans, for `geonav flight info`."""
        out: dict[str, Any] = {"root": str(self.root)}
        if self._imu is not None:
            t = self._imu.t_ns
            out["imu"] = {
                "samples": len(t),
                "rate_hz": self.imu_info.rate_hz,
                "duration_s": (int(t[-1]) - int(t[0])) / 1e9,
            }
        if self._cam is not None:
            out["cam0"] = {"frames": len(self._cam.t_ns), "bad": len(self._cam_bad)}
        if self._alt is not None:
            out["baro0"] = {"samples": len(self._alt.t_ns)}
            info = self.altitude_info
            if info is not None:
                out["baro0"]["noise_m"] = info.noise_m
                out["baro0"]["random_walk_m_per_sqrt_s"] = info.random_walk_m_per_sqrt_s
        if self._gt is not None:
            out["ground_truth"] = {"samples": len(self._gt.t_ns)}
        out["bad"] = str(self.report)
        return out


def _read_imu_info(path: Path) -> ImuInfo:
    d = _load_yaml(path)
    return ImuInfo(
        rate_hz=_num(path, d, "rate_hz", 200.0),
        gyroscope_noise_density=_num(path, d, "gyroscope_noise_density", 0.0),
        gyroscope_random_walk=_num(path, d, "gyroscope_random_walk", 0.0),
        accelerometer_noise_density=_num(path, d, "accelerometer_noise_density", 0.0),
        accelerometer_random_walk=_num(path, d, "accelerometer_random_walk", 0.0),
        body_T_imu=_t_bs(path, d),
        comment=str(d.get("comment", "")),
    )


def _read_meta(path: Path) -> FlightMeta:
    d = _load_yaml(path)
    world = d.get("world") or {}
    try:
        ox, oy = (float(v) for v in world.get("origin_crs_xy", (0.0, 0.0)))
    except (TypeError, ValueError):
        raise FlightLogError(f"{path}: expected world.origin_crs_xy [x, y]") from None
    return FlightMeta(
        crs_wkt=world.get("crs_wkt"),
        origin_crs_xy=(ox, oy),
        gravity_mps2=_num(path, d, "gravity_mps2", 9.81),
        altitude_source=str(d.get("altitude_source", "none")),
        camera_mount=str(d.get("camera_mount", "gimbal_nadir")),
        source=dict(d.get("source") or {}),
    )
