"""PX4 ULog importer: a .ulg file into the flight folder layout (via pyulog).

PX4's sensor_combined is FRD and is rotated to the FLU body frame (y and z flip sign).
Cleaning and writing are shared with the bag importer (replay.flight.import_common).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from replay.flight.format import FlightLogError
from replay.flight.import_common import (
    DEFAULT_GNSS_STD_H_V_M,
    F64,
    I64,
    ImportStreams,
    check_source,
    count_dropped,
    first_line,
    pressure_altitude_m,
    write_flight,
)

logger = logging.getLogger(__name__)

_FRD_TO_FLU = np.array([1.0, -1.0, -1.0])  # body_R_frd is diag(1, -1, -1): x stays, y, z flip
_PX4_TS_INVALID = 0x7FFFFFFF  # PX4 RELATIVE_TIMESTAMP_INVALID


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

    path, out = check_source(source, "file"), Path(out)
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
        raise FlightLogError(f"{path}: not a readable ULog file ({first_line(exc)})") from exc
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
    s = ImportStreams(
        file=path,
        imu_t_ns=imu_t,
        gyro_radps=gyro * _FRD_TO_FLU,
        accel_mps2=accel * _FRD_TO_FLU,
        imu_comment="PX4 sensor_combined, FRD rotated to FLU",
        source={"importer": "ulog", "file": path.name, **info, "imu_topic": "sensor_combined"},
    )
    _ulog_baro(ulog, sc, s)
    _ulog_gnss(ulog, s)
    return write_flight(out, s, overwrite, progress)


def _ulog_baro(ulog: Any, sc: dict[str, np.ndarray], s: ImportStreams) -> None:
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


def _ulog_gnss(ulog: Any, s: ImportStreams) -> None:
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
    count_dropped(s.dropped, "gnss_no_3d_fix", int((~valid).sum()), s.file)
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
