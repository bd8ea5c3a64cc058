"""Importers: PX4 ULog files and ROS 1 / ROS 2 bags into the flight folder layout.

Both write through `replay.flight_format.FlightWriter`, so the output appears
atomically and opens with `replay.flight_log.Flight.open` (strict) for a
healthy log. On the way every stream is sorted by time, rows with NaN/inf and
exact duplicate timestamps are dropped (counted, logged, and recorded under
``source.dropped`` in geonav.yaml), and the declared IMU rate is the measured
median rate. Camera frames before the first IMU sample are dropped. An IMU
fragment shorter than `TRIM_FRAGMENT_S` at either end, cut off from the rest
by a gap longer than the reader's `ValidationLimits.max_imu_gap_s` (a start-up
glitch), is dropped too; gaps inside the flight are kept and logged (open such a
flight with ``tolerant=True``).

Frames and units: IMU data go to the FLU body frame in rad/s and m/s^2
(specific force, +9.81 on z at rest). PX4's sensor_combined is FRD and is
rotated (y and z flip sign); ROS sensor_msgs/Imu is REP-103 FLU already.
GNSS fixes give the world frame, ENU at the first valid fix on WGS84
(EPSG:4326, origin (lon, lat)); up is altitude minus the first fix's altitude.
Barometric altitude is written relative to its first sample (above take-off).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pyproj
from tqdm import tqdm

from geonav.geo import WorldFrame
from replay.flight_format import (
    AltitudeInfo,
    CameraInfo,
    FlightLogError,
    FlightMeta,
    FlightWriter,
    ImuInfo,
)
from replay.flight_log import ValidationLimits

logger = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]

TRIM_FRAGMENT_S = 1.0
"""IMU fragments at either end shorter than this, behind a too-long gap, are dropped [s]."""
DEFAULT_GNSS_STD_H_V_M = (5.0, 10.0)
"""Horizontal and vertical std written when a fix carries no covariance [m]."""
_FRD_TO_FLU = np.array([1.0, -1.0, -1.0])  # body_R_frd is diag(1, -1, -1): x stays, y, z flip
_PX4_TS_INVALID = 0x7FFFFFFF  # PX4 RELATIVE_TIMESTAMP_INVALID
_IMU, _IMAGE, _CAMINFO = (
    "sensor_msgs/msg/Imu",
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CameraInfo",
)
_COMPRESSED = "sensor_msgs/msg/CompressedImage"
_NAVSAT, _PRESSURE = "sensor_msgs/msg/NavSatFix", "sensor_msgs/msg/FluidPressure"
_GREY_CODES: dict[str, tuple[int, int | None]] = {  # encoding -> (channels, cv2 code)
    "mono8": (1, None),
    "8uc1": (1, None),
    "rgb8": (3, cv2.COLOR_RGB2GRAY),
    "bgr8": (3, cv2.COLOR_BGR2GRAY),
    "8uc3": (3, cv2.COLOR_BGR2GRAY),
    "rgba8": (4, cv2.COLOR_RGBA2GRAY),
    "bgra8": (4, cv2.COLOR_BGRA2GRAY),
}


def pressure_altitude_m(pressure_pa: npt.ArrayLike) -> F64:
    """ISA pressure altitude [m] of static pressure [Pa] (sea level 101325 Pa)."""
    p = np.asarray(pressure_pa, dtype=np.float64)
    return 44330.8 * (1.0 - (p / 101325.0) ** 0.190263)


# -- cleaned streams and the common writer -------------------------------------------------------


@dataclass
class _Streams:
    """Everything an importer read, before cleaning."""

    file: Path
    imu_t_ns: I64
    gyro_radps: F64
    accel_mps2: F64
    imu_comment: str
    source: dict[str, Any]
    alt_t_ns: I64 | None = None
    alt_abs_m: F64 | None = None
    alt_noise_m: float = 0.0
    alt_comment: str = ""
    gnss_t_ns: I64 | None = None
    lat_lon_alt: F64 | None = None
    std_h_v_m: F64 | None = None
    dropped: dict[str, int] = field(default_factory=dict)


def _clean(
    name: str, t_ns: I64, values: F64, file: Path, dropped: dict[str, int]
) -> tuple[I64, F64]:
    """Sort by time (stable), drop non-finite rows and exact duplicate timestamps (first kept)."""
    t = np.asarray(t_ns, dtype=np.int64)
    v = np.asarray(values, dtype=np.float64).reshape(len(t), -1)
    finite = np.all(np.isfinite(v), axis=1)
    if not finite.all():
        _drop(dropped, f"{name}_nonfinite", int((~finite).sum()), file)
        t, v = t[finite], v[finite]
    if len(t) > 1 and np.any(np.diff(t) < 0):
        logger.info(
            "%s: %s: %d samples out of time order, sorted", file, name, int((np.diff(t) < 0).sum())
        )
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
    if len(t) > 1:
        keep = np.concatenate([[True], np.diff(t) != 0])
        if not keep.all():
            _drop(dropped, f"{name}_duplicate", int((~keep).sum()), file)
            t, v = t[keep], v[keep]
    return t, v


def _drop(dropped: dict[str, int], key: str, n: int, file: Path) -> None:
    if n:
        dropped[key] = dropped.get(key, 0) + n
        logger.warning("%s: dropped %d samples (%s)", file, n, key.replace("_", " "))


def _trim_imu(t: I64, file: Path, dropped: dict[str, int]) -> slice:
    """The IMU samples to keep: short fragments at the ends, behind a too-long gap, go."""
    max_gap = int(ValidationLimits().max_imu_gap_s * 1e9)
    cuts = np.flatnonzero(np.diff(t) > max_gap) + 1  # start indices of new fragments
    bounds = [0, *cuts.tolist(), len(t)]
    lo, hi = 0, len(bounds) - 1  # fragments lo .. hi-1 are kept
    short = TRIM_FRAGMENT_S * 1e9
    while hi - lo > 1 and t[bounds[lo + 1] - 1] - t[bounds[lo]] < short:
        lo += 1
    while hi - lo > 1 and t[bounds[hi] - 1] - t[bounds[hi - 1]] < short:
        hi -= 1
    keep = slice(bounds[lo], bounds[hi])
    _drop(dropped, "imu_start_fragment", bounds[lo], file)
    _drop(dropped, "imu_end_fragment", len(t) - bounds[hi], file)
    inner = hi - lo - 1
    if inner:
        logger.warning(
            "%s: %d IMU gaps longer than %.3f s remain; open the flight with tolerant=True",
            file,
            inner,
            max_gap / 1e9,
        )
    return keep


def _median_rate_hz(t_ns: I64) -> float:
    """1 / median interval [Hz], as `Flight.open` measures it; 0.0 with fewer than 2 samples."""
    if len(t_ns) < 2:
        return 0.0
    return 1e9 / float(np.median(np.diff(t_ns)))


def _gnss_world(lat_lon_alt: F64) -> tuple[FlightMeta, F64]:
    """World ENU positions at the first fix, and the FlightMeta fields naming that frame."""
    lat0, lon0, alt0 = (float(v) for v in lat_lon_alt[0])
    crs = pyproj.CRS.from_epsg(4326)
    en = WorldFrame(crs, (lon0, lat0)).world_from_lonlat(lat_lon_alt[:, 1], lat_lon_alt[:, 0])
    xyz = np.column_stack([en, lat_lon_alt[:, 2] - alt0])
    return FlightMeta(crs_wkt=crs.to_wkt(), origin_crs_xy=(lon0, lat0)), xyz


Frames = Callable[[list[int]], Iterator[tuple[int, U8 | None]]]
"""Yields (t_ns, grey image, or None when undecodable) for the given sorted frame times."""


def _write_flight(
    out: Path,
    s: _Streams,
    overwrite: bool,
    progress: bool,
    camera: CameraInfo | None = None,
    frame_t_ns: list[int] | None = None,
    frames: Frames | None = None,
) -> Path:
    """Clean the streams and write the flight; `frames` yields (t_ns, image or None: bad)."""
    d = s.dropped
    t, v = _clean("imu", s.imu_t_ns, np.column_stack([s.gyro_radps, s.accel_mps2]), s.file, d)
    if len(t) >= 2:
        keep = _trim_imu(t, s.file, d)
        t, v = t[keep], v[keep]
    if len(t) < 2:
        raise FlightLogError(f"{s.file}: expected at least 2 IMU samples, found {len(t)}")
    imu = ImuInfo(rate_hz=_median_rate_hz(t), comment=s.imu_comment)
    logger.info("%s: %d IMU samples at %.2f Hz", s.file, len(t), imu.rate_hz)

    altitude = alt_t = alt_m = None
    if s.alt_t_ns is not None and s.alt_abs_m is not None and len(s.alt_t_ns):
        alt_t, a = _clean("altitude", s.alt_t_ns, s.alt_abs_m, s.file, d)
        if len(alt_t):
            alt_m = a[:, 0] - a[0, 0]  # above the first sample (take-off)
            altitude = AltitudeInfo(
                rate_hz=_median_rate_hz(alt_t), noise_m=s.alt_noise_m, comment=s.alt_comment
            )
    meta_kw: dict[str, Any] = {}
    gnss_t = lla = std = xyz = None
    if s.gnss_t_ns is not None and s.lat_lon_alt is not None and s.std_h_v_m is not None:
        gnss_t, g = _clean(
            "gnss", s.gnss_t_ns, np.column_stack([s.lat_lon_alt, s.std_h_v_m]), s.file, d
        )
        if len(gnss_t):
            lla, std = g[:, :3], g[:, 3:]
            world, xyz = _gnss_world(lla)
            meta_kw = {"crs_wkt": world.crs_wkt, "origin_crs_xy": world.origin_crs_xy}
    if frame_t_ns is not None and len(frame_t_ns):
        before = sum(1 for ft in frame_t_ns if ft < t[0])
        _drop(d, "frames_before_imu", before, s.file)
        frame_t_ns = [ft for ft in frame_t_ns if ft >= t[0]]
    if camera is not None and not frame_t_ns:
        camera = None
    if camera is not None and frame_t_ns:
        camera = replace(camera, rate_hz=_median_rate_hz(np.asarray(frame_t_ns, np.int64)))
    s.source["dropped"] = d  # the same dict: frames dropped while writing still count
    meta = FlightMeta(altitude_source="baro0" if altitude else "none", source=s.source, **meta_kw)

    n_total = len(t) + (len(alt_t) if alt_t is not None else 0) + len(frame_t_ns or [])
    with (
        FlightWriter(
            out,
            imu=imu,
            meta=meta,
            camera=camera,
            altitude=altitude,
            gnss=gnss_t is not None and len(gnss_t) > 0,
            overwrite=overwrite,
        ) as w,
        tqdm(total=n_total, desc=f"writing {out.name}", unit="sample", disable=not progress) as bar,
    ):
        chunk = 50_000
        for i in range(0, len(t), chunk):
            w.append_imu(t[i : i + chunk], v[i : i + chunk, :3], v[i : i + chunk, 3:])
            bar.update(len(t[i : i + chunk]))
        if alt_t is not None and alt_m is not None and altitude is not None:
            w.append_altitude(alt_t, alt_m)
            bar.update(len(alt_t))
        if gnss_t is not None and lla is not None and xyz is not None and std is not None:
            if len(gnss_t):
                w.append_gnss(gnss_t, lla, xyz, std)
        if camera is not None and frames is not None:
            bad = 0
            for ft, img in frames(frame_t_ns or []):
                bar.update(1)
                if img is None or img.shape != (camera.height_px, camera.width_px):
                    bad += 1
                    continue
                w.add_frame(ft, img)
            _drop(d, "frames_unreadable_or_resized", bad, s.file)
    logger.info("%s: wrote %s", s.file, out)
    return out


def _check_source(source: Path | str, kind: str) -> Path:
    path = Path(source)
    if not path.exists():
        raise FlightLogError(f"{path}: no such {kind}")
    return path


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


# -- PX4 ULog -------------------------------------------------------------------------------------


def _ulog_topic(ulog: Any, name: str) -> dict[str, np.ndarray] | None:
    """The data of topic `name`, instance 0, or None."""
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0 and len(d.data.get("timestamp", ())):
            return dict(d.data)
    return None


def _vec3(data: dict[str, np.ndarray], *bases: str) -> F64 | None:
    for b in bases:
        if f"{b}[0]" in data:
            return np.column_stack([np.asarray(data[f"{b}[{i}]"], np.float64) for i in range(3)])
    return None


def _sample_time_ns(data: dict[str, np.ndarray]) -> I64:
    """timestamp_sample when the topic has it (the measurement), else timestamp [us] -> [ns]."""
    ts = data.get("timestamp_sample")
    t = ts if ts is not None and np.all(ts > 0) else data["timestamp"]
    return np.asarray(t, dtype=np.int64) * 1000


def import_ulog(
    source: Path | str, out: Path | str, overwrite: bool = False, progress: bool = False
) -> Path:
    """Import a PX4 ULog file into a flight folder.

    Reads sensor_combined (IMU, FRD -> FLU), vehicle_air_data (barometric altitude; older
    logs: sensor_combined.baro_alt_meter, or sensor_baro pressure through the ISA), and
    vehicle_gps_position or sensor_gps (3D fixes: fix_type >= 3). A ULog has no camera.

    Args:
        source: The .ulg file.
        out: The flight folder to write.
        overwrite: Replace `out` if it exists.
        progress: Show a progress bar.

    Returns:
        `out`.

    Raises:
        FlightLogError: A missing or unreadable file, no or empty sensor_combined.
    """
    from pyulog import ULog

    path, out = _check_source(source, "file"), Path(out)
    if not path.is_file():
        raise FlightLogError(f"{path}: expected a ULog file (.ulg), got a folder")
    topics = [
        "sensor_combined",
        "vehicle_air_data",
        "sensor_baro",
        "vehicle_gps_position",
        "sensor_gps",
    ]
    try:
        with path.open("rb") as f:  # our handle: pyulog leaks its own when parsing fails
            ulog = ULog(f, topics)
    except Exception as exc:  # pyulog raises ULogException, struct.error, IndexError, ...
        raise FlightLogError(f"{path}: not a readable ULog file ({_first_line(exc)})") from exc
    sc = _ulog_topic(ulog, "sensor_combined")
    gyro = None if sc is None else _vec3(sc, "gyro_rad", "gyro_rad_s")
    accel = None if sc is None else _vec3(sc, "accelerometer_m_s2")
    if sc is None or gyro is None or accel is None:
        raise FlightLogError(f"{path}: expected IMU data in topic sensor_combined, found none")
    imu_t = np.asarray(sc["timestamp"], np.int64) * 1000
    rel = sc.get("accelerometer_timestamp_relative")
    if rel is not None and np.any(rel != _PX4_TS_INVALID):
        off = float(np.median(rel[rel != _PX4_TS_INVALID]))
        logger.debug(
            "%s: accelerometer samples %.0f us from the gyro's (kept on gyro time)", path, off
        )
    info = {
        k: v if isinstance(v, int | float | str) else str(v)
        for k, v in ulog.msg_info_dict.items()
        if k in ("sys_name", "ver_hw", "ver_sw", "ver_sw_branch", "ver_sw_release")
    }
    s = _Streams(
        file=path,
        imu_t_ns=imu_t,
        gyro_radps=gyro * _FRD_TO_FLU,
        accel_mps2=accel * _FRD_TO_FLU,
        imu_comment="PX4 sensor_combined, FRD rotated to FLU",
        source={"importer": "ulog", "file": path.name, **info, "imu_topic": "sensor_combined"},
    )
    _ulog_baro(ulog, sc, s)
    _ulog_gnss(ulog, s)
    return _write_flight(out, s, overwrite, progress)


def _ulog_baro(ulog: Any, sc: dict[str, np.ndarray], s: _Streams) -> None:
    air = _ulog_topic(ulog, "vehicle_air_data")
    if air is not None and "baro_alt_meter" in air:
        s.alt_t_ns, s.alt_abs_m = _sample_time_ns(air), np.asarray(air["baro_alt_meter"], float)
        s.source["altitude_topic"] = "vehicle_air_data.baro_alt_meter"
    elif (
        "baro_alt_meter" in sc
        and "baro_timestamp_relative" in sc
        and np.any(
            ok := sc["baro_timestamp_relative"]
            != _PX4_TS_INVALID  # old PX4: baro in sensor_combined
        )
    ):
        t = np.asarray(sc["timestamp"][ok], np.int64) + sc["baro_timestamp_relative"][ok]
        s.alt_t_ns, s.alt_abs_m = t * 1000, np.asarray(sc["baro_alt_meter"][ok], float)
        s.source["altitude_topic"] = "sensor_combined.baro_alt_meter"
    elif (baro := _ulog_topic(ulog, "sensor_baro")) is not None and "pressure" in baro:
        p = np.asarray(baro["pressure"], float)
        # NOTE(importers): PX4 <= 1.12 logs sensor_baro.pressure in hPa, later in Pa.
        p_pa = p * 100.0 if np.nanmedian(p) < 2000.0 else p
        s.alt_t_ns, s.alt_abs_m = _sample_time_ns(baro), pressure_altitude_m(p_pa)
        s.source["altitude_topic"] = "sensor_baro.pressure (ISA)"
    s.alt_comment = "PX4 barometer, ISA altitude relative to the first sample"


def _ulog_gnss(ulog: Any, s: _Streams) -> None:
    name = "vehicle_gps_position"
    gps = _ulog_topic(ulog, name)
    if gps is None:
        name, gps = "sensor_gps", _ulog_topic(ulog, "sensor_gps")
    if gps is None:
        return
    if "latitude_deg" in gps:  # PX4 >= 1.14: degrees and metres
        lat, lon = gps["latitude_deg"], gps["longitude_deg"]
        alt_ell, alt_msl = gps.get("altitude_ellipsoid_m"), gps.get("altitude_msl_m")
        scale = 1.0
    elif "lat" in gps:  # older: 1e-7 degrees and millimetres
        lat, lon = gps["lat"] * 1e-7, gps["lon"] * 1e-7
        alt_ell, alt_msl = gps.get("alt_ellipsoid"), gps.get("alt")
        scale = 1e-3
    else:
        logger.warning("%s: %s has no latitude/longitude fields; no GNSS", s.file, name)
        return
    use_ell = alt_ell is not None and bool(np.any(alt_ell != 0))
    alt = np.asarray(alt_ell if use_ell else alt_msl, float) * scale
    fix = np.asarray(gps.get("fix_type", np.full(len(lat), 3)))
    valid = (fix >= 3) & (np.asarray(lat) != 0) & (np.asarray(lon) != 0)
    _drop(s.dropped, "gnss_no_3d_fix", int((~valid).sum()), s.file)
    std = np.column_stack(
        [
            gps.get("eph", np.full(len(lat), DEFAULT_GNSS_STD_H_V_M[0])),
            gps.get("epv", np.full(len(lat), DEFAULT_GNSS_STD_H_V_M[1])),
        ]
    )
    s.gnss_t_ns = _sample_time_ns(gps)[valid]
    s.lat_lon_alt = np.column_stack([lat, lon, alt]).astype(np.float64)[valid]
    s.std_h_v_m = std.astype(np.float64)[valid]
    s.source["gnss_topic"] = name
    s.source["gnss_altitude"] = "ellipsoid" if use_ell else "msl"


# -- ROS bags -------------------------------------------------------------------------------------


def _stamp_ns(msg: Any) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def _pick(
    topics: dict[str, str],
    types: Iterable[str],
    given: str | None,
    kind: str,
    arg: str,
    path: Path,
) -> str | None:
    """The topic for one stream: `given`, or the only topic of a matching type; '' skips it."""
    types = set(types)
    cands = sorted(t for t, ty in topics.items() if ty in types)
    if given == "":
        return None
    if given is not None:
        if given not in topics:
            raise FlightLogError(
                f"{path}: no topic {given!r}; {kind} topics: {', '.join(cands) or 'none'}"
            )
        if topics[given] not in types:
            raise FlightLogError(
                f"{path}: topic {given} is {topics[given]}, expected {' or '.join(sorted(types))}"
            )
        return given
    if len(cands) > 1:
        raise FlightLogError(
            f"{path}: several {kind} topics ({', '.join(cands)}); choose one with {arg}="
        )
    return cands[0] if cands else None


def _grey(msg: Any, msgtype: str) -> U8 | None:
    """A ROS Image or CompressedImage as greyscale uint8 (H, W); None when undecodable."""
    data = np.asarray(msg.data, dtype=np.uint8)
    if msgtype == _COMPRESSED:
        img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
        return None if img is None else np.asarray(img, np.uint8)
    ch, code = _GREY_CODES[msg.encoding.lower()]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if step < w * ch or data.size < h * step:
        return None
    rows = data[: h * step].reshape(h, step)[:, : w * ch]
    if code is None:
        return np.ascontiguousarray(rows)
    return np.asarray(cv2.cvtColor(np.ascontiguousarray(rows.reshape(h, w, ch)), code), np.uint8)


def _camera_info(msg: Any | None, width: int, height: int, file: Path) -> CameraInfo:
    """CameraInfo from a sensor_msgs/CameraInfo message, or with placeholder intrinsics."""
    if msg is not None:
        k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, float)
        dist = np.asarray(msg.d if hasattr(msg, "d") else msg.D, float)
        same_size = (int(msg.width), int(msg.height)) in ((width, height), (0, 0))
        if k.size == 9 and k[0] > 0 and k[4] > 0 and same_size:
            model = {
                "plumb_bob": "radial-tangential",
                "rational_polynomial": "radial-tangential",
                "equidistant": "equidistant",
            }.get(msg.distortion_model)
            # EuRoC keeps 4 coefficients (k1, k2, p1, p2); plumb_bob's k3 and beyond are dropped.
            coeffs = tuple(float(c) for c in dist[:4]) if model and dist.size else (0.0,) * 4
            coeffs = coeffs + (0.0,) * (4 - len(coeffs))
            return CameraInfo(
                0.0,
                width,
                height,
                (float(k[0]), float(k[4]), float(k[2]), float(k[5])),
                distortion_model=model or "radial-tangential",
                distortion_coefficients=coeffs,
                comment="intrinsics from sensor_msgs/CameraInfo",
            )
        logger.warning(
            "%s: CameraInfo does not fit the %dx%d images; intrinsics unknown", file, width, height
        )
    # intrinsics unknown: a placeholder pinhole (90 degree field of view, centred)
    return CameraInfo(
        0.0,
        width,
        height,
        (width / 2, width / 2, width / 2, height / 2),
        comment="intrinsics unknown (placeholder fu = fv = width / 2)",
    )


class _Bag:
    """An open AnyReader whose errors come out as one-line FlightLogErrors."""

    def __init__(self, path: Path) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        try:
            # Bags without embedded definitions (ROS 2 before Iron) use Humble's types.
            self.reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self.reader.open()
        except Exception as exc:  # AnyReaderError, FileNotFoundError, sqlite3 errors, ...
            raise FlightLogError(f"{path}: not a readable ROS bag ({_first_line(exc)})") from exc
        self.ros2 = bool(self.reader.is2)

    def close(self) -> None:
        self.reader.close()

    def topics(self) -> dict[str, str]:
        return {n: i.msgtype for n, i in self.reader.topics.items() if i.msgtype is not None}

    def messages(
        self, topics: Iterable[str], progress: bool, desc: str
    ) -> Iterator[tuple[str, str, Any]]:
        """(topic, msgtype, message) for `topics`, in bag order."""
        wanted = set(topics)
        conns = [c for c in self.reader.connections if c.topic in wanted]
        if not conns:  # AnyReader reads every connection when given none
            return
        total = sum(max(c.msgcount, 0) for c in conns) or None
        it = self.reader.messages(connections=conns)
        with tqdm(total=total, desc=desc, unit="msg", disable=not progress) as bar:
            while True:
                try:
                    conn, _, raw = next(it)
                    msg = self.reader.deserialize(raw, conn.msgtype)
                except StopIteration:
                    return
                except Exception as exc:
                    raise FlightLogError(
                        f"{self.path}: unreadable message ({_first_line(exc)})"
                    ) from exc
                bar.update(1)
                yield conn.topic, conn.msgtype, msg


def import_bag(
    source: Path | str,
    out: Path | str,
    imu_topic: str | None = None,
    image_topic: str | None = None,
    gnss_topic: str | None = None,
    pressure_topic: str | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Import a ROS 1 bag (.bag) or a ROS 2 bag (folder, .db3 or .mcap) into a flight folder.

    Streams: sensor_msgs/Imu (FLU, REP-103), Image (mono8, rgb8, bgr8, rgba8, bgra8) or
    CompressedImage -> greyscale frames (intrinsics from a CameraInfo topic beside the
    images when there is one), NavSatFix -> GNSS (status >= STATUS_FIX), FluidPressure ->
    ISA altitude. Times are header stamps. A topic left None is picked by message type;
    an empty string skips that stream.

    Args:
        source: The bag.
        out: The flight folder to write.
        imu_topic: The IMU topic, needed when the bag has several.
        image_topic: The camera topic (Image or CompressedImage).
        gnss_topic: The NavSatFix topic.
        pressure_topic: The FluidPressure topic.
        overwrite: Replace `out` if it exists.
        progress: Show progress bars.

    Returns:
        `out`.

    Raises:
        FlightLogError: A missing or unreadable bag, no or several IMU topics (or several of
            another stream) and none chosen, an unsupported image encoding, no IMU messages.
    """
    path, out = _check_source(source, "bag"), Path(out)
    if imu_topic == "":
        raise ValueError("imu_topic must name a topic or be None, got ''")
    bag = _Bag(path)
    try:
        return _import_bag(
            bag, out, imu_topic, image_topic, gnss_topic, pressure_topic, overwrite, progress
        )
    finally:
        bag.close()


def _import_bag(
    bag: _Bag,
    out: Path,
    imu_topic: str | None,
    image_topic: str | None,
    gnss_topic: str | None,
    pressure_topic: str | None,
    overwrite: bool,
    progress: bool,
) -> Path:
    path, topics = bag.path, bag.topics()
    imu = _pick(topics, [_IMU], imu_topic, "IMU", "imu_topic", path)
    if imu is None:
        listed = ", ".join(f"{t} ({ty})" for t, ty in sorted(topics.items())) or "none"
        raise FlightLogError(f"{path}: no IMU topic ({_IMU}); topics: {listed}")
    img = _pick(topics, [_IMAGE, _COMPRESSED], image_topic, "image", "image_topic", path)
    gnss = _pick(topics, [_NAVSAT], gnss_topic, "GNSS", "gnss_topic", path)
    pres = _pick(topics, [_PRESSURE], pressure_topic, "pressure", "pressure_topic", path)
    info_topics = sorted(t for t, ty in topics.items() if ty == _CAMINFO)
    if img is not None and len(info_topics) > 1:  # the CameraInfo beside the image topic
        parent = img.rsplit("/", 2 if img.endswith("/compressed") else 1)[0]
        info_topics = [t for t in info_topics if t.rsplit("/", 1)[0] == parent]
    cam_info_topic = info_topics[0] if img is not None and len(info_topics) == 1 else None
    chosen = {
        "imu": imu,
        "image": img,
        "gnss": gnss,
        "pressure": pres,
        "camera_info": cam_info_topic,
    }
    logger.info("%s: topics %s", path, chosen)

    imu_t: list[int] = []
    imu_v: list[tuple[float, ...]] = []
    alt_t: list[int] = []
    pres_pa: list[float] = []
    pres_var: list[float] = []
    gnss_t: list[int] = []
    gnss_v: list[tuple[float, ...]] = []
    frame_t: list[int] = []
    size: tuple[int, int] | None = None
    info_msg: Any = None
    no_fix = 0
    wanted = [t for t in (imu, img, gnss, pres, cam_info_topic) if t is not None]
    for topic, msgtype, msg in bag.messages(wanted, progress, f"reading {path.name}"):
        if topic == imu:
            w, a = msg.angular_velocity, msg.linear_acceleration
            imu_t.append(_stamp_ns(msg))
            imu_v.append((w.x, w.y, w.z, a.x, a.y, a.z))
        elif topic == img:
            if msgtype == _IMAGE and msg.encoding.lower() not in _GREY_CODES:
                raise FlightLogError(
                    f"{path}: {img}: image encoding {msg.encoding!r} is not supported "
                    f"(supported: {', '.join(_GREY_CODES)})"
                )
            frame_t.append(_stamp_ns(msg))
            if size is None:
                if msgtype == _IMAGE:
                    size = (int(msg.width), int(msg.height))
                elif (grey := _grey(msg, msgtype)) is not None:
                    size = (grey.shape[1], grey.shape[0])
        elif topic == gnss:
            if msg.status.status < 0:  # STATUS_NO_FIX
                no_fix += 1
                continue
            c = np.asarray(msg.position_covariance, float)
            if msg.position_covariance_type > 0 and c.size == 9 and c[0] > 0 and c[8] > 0:
                std = (float(np.sqrt((c[0] + c[4]) / 2)), float(np.sqrt(c[8])))
            else:
                std = DEFAULT_GNSS_STD_H_V_M
            gnss_t.append(_stamp_ns(msg))
            gnss_v.append((msg.latitude, msg.longitude, msg.altitude, *std))
        elif topic == pres:
            alt_t.append(_stamp_ns(msg))
            pres_pa.append(msg.fluid_pressure)
            pres_var.append(msg.variance)
        elif topic == cam_info_topic and info_msg is None:
            info_msg = msg
    if not imu_t:
        raise FlightLogError(f"{path}: IMU topic {imu} has no messages")
    for name, ts in (("imu", imu_t), ("image", frame_t), ("gnss", gnss_t), ("pressure", alt_t)):
        if ts and not any(ts):
            raise FlightLogError(f"{path}: {chosen[name]}: every header stamp is zero")

    v = np.asarray(imu_v, np.float64)
    s = _Streams(
        file=path,
        imu_t_ns=np.asarray(imu_t, np.int64),
        gyro_radps=v[:, :3],
        accel_mps2=v[:, 3:],
        imu_comment=f"ROS sensor_msgs/Imu {imu} (FLU)",
        source={
            "importer": "rosbag2" if bag.ros2 else "rosbag1",
            "file": path.name,
            "topics": {k: t for k, t in chosen.items() if t is not None},
        },
    )
    _drop(s.dropped, "gnss_no_fix", no_fix, path)
    if alt_t:
        p = np.asarray(pres_pa, np.float64)
        s.alt_t_ns, s.alt_abs_m = np.asarray(alt_t, np.int64), pressure_altitude_m(p)
        var = np.asarray(pres_var, np.float64)
        if np.any(var > 0):  # altitude noise = pressure noise * |dh/dp| at the median pressure
            pm = float(np.median(p))
            dh_dp = 44330.8 * 0.190263 / 101325.0 * (pm / 101325.0) ** (0.190263 - 1.0)
            s.alt_noise_m = float(np.sqrt(np.median(var[var > 0])) * dh_dp)
        s.alt_comment = f"ROS sensor_msgs/FluidPressure {pres}, ISA altitude"
    if gnss_t:
        g = np.asarray(gnss_v, np.float64)
        s.gnss_t_ns, s.lat_lon_alt, s.std_h_v_m = np.asarray(gnss_t, np.int64), g[:, :3], g[:, 3:]

    camera = None
    if img is not None and frame_t and size is not None:
        camera = _camera_info(info_msg, size[0], size[1], path)
    elif img is not None and frame_t:
        logger.warning("%s: %s: no decodable frame; no camera stream", path, img)
    # Frame times to write: first of each exact duplicate, sorted.
    order = sorted(set(frame_t))
    _drop(s.dropped, "frame_duplicate", len(frame_t) - len(order), path)

    def frames(expected: list[int]) -> Iterator[tuple[int, U8 | None]]:
        """Pass 2: decode the `expected` frames and yield them in time order (reorder buffer)."""
        want, pending, i = set(expected), {}, 0
        for _, msgtype, msg in bag.messages([img] if img else [], progress=False, desc=""):
            t = _stamp_ns(msg)
            if t not in want:
                continue
            want.discard(t)  # the first of exact duplicates
            pending[t] = _grey(msg, msgtype)
            while i < len(expected) and expected[i] in pending:
                yield expected[i], pending.pop(expected[i])
                i += 1

    return _write_flight(out, s, overwrite, progress, camera, order, frames)
