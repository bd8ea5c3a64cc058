"""Shared stage of the importers: clean the streams an importer read and write the flight.

`import_ulog` (replay.flight.import_ulog) and `import_bag` (replay.flight.import_bag) fill
an `ImportStreams` and hand it to `write_flight`, which writes through
`replay.flight.format.FlightWriter`, so the output appears atomically and opens with
`replay.flight.reader.Flight.open` (strict) for a healthy log. On the way every stream is
sorted by time, rows with NaN/inf and exact duplicate timestamps are dropped (counted,
logged, and recorded under ``source.dropped`` in geonav.yaml), and the declared IMU rate
is the measured median rate. Camera frames before the first IMU sample are dropped. An IMU
fragment shorter than `TRIM_FRAGMENT_S` at either end, cut off from the rest by a gap
longer than the reader's `ValidationLimits.max_imu_gap_s` (a start-up glitch), is dropped
too; gaps inside the flight are kept and logged (open such a flight with
``tolerant=True``).

Frames and units: IMU data arrive in the FLU body frame in rad/s and m/s^2 (specific
force, +9.81 on z at rest). GNSS fixes give the world frame, ENU at the first valid fix on
WGS84 (EPSG:4326, origin (lon, lat)); up is altitude minus the first fix's altitude.
Barometric altitude is written relative to its first sample (above take-off).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyproj
from tqdm import tqdm

from geonav.geo.frames import WorldFrame
from replay.flight.format import (
    AltitudeInfo,
    CameraInfo,
    FlightLogError,
    FlightMeta,
    FlightWriter,
    ImuInfo,
)
from replay.flight.streams import ValidationLimits

logger = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]

TRIM_FRAGMENT_S = 1.0
"""IMU fragments at either end shorter than this, behind a too-long gap, are dropped [s]."""
DEFAULT_GNSS_STD_H_V_M = (5.0, 10.0)
"""Horizontal and vertical std written when a fix carries no covariance [m]."""


def pressure_altitude_m(pressure_pa: npt.ArrayLike) -> F64:
    """ISA pressure altitude [m] of static pressure [Pa] (sea level 101325 Pa)."""
    p = np.asarray(pressure_pa, dtype=np.float64)
    return 44330.8 * (1.0 - (p / 101325.0) ** 0.190263)


# -- cleaned streams and the common writer -------------------------------------------------------


@dataclass
class ImportStreams:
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
        count_dropped(dropped, f"{name}_nonfinite", int((~finite).sum()), file)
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
            count_dropped(dropped, f"{name}_duplicate", int((~keep).sum()), file)
            t, v = t[keep], v[keep]
    return t, v


def count_dropped(dropped: dict[str, int], key: str, n: int, file: Path) -> None:
    """Add `n` samples dropped for reason `key` to the tally, and warn naming the file."""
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
    count_dropped(dropped, "imu_start_fragment", bounds[lo], file)
    count_dropped(dropped, "imu_end_fragment", len(t) - bounds[hi], file)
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


def gnss_world(lat_lon_alt: F64) -> tuple[FlightMeta, F64]:
    """World ENU positions at the first fix, and the FlightMeta fields naming that frame."""
    lat0, lon0, alt0 = (float(v) for v in lat_lon_alt[0])
    crs = pyproj.CRS.from_epsg(4326)
    en = WorldFrame(crs, (lon0, lat0)).world_from_lonlat(lat_lon_alt[:, 1], lat_lon_alt[:, 0])
    xyz = np.column_stack([en, lat_lon_alt[:, 2] - alt0])
    return FlightMeta(crs_wkt=crs.to_wkt(), origin_crs_xy=(lon0, lat0)), xyz


Frames = Callable[[list[int]], Iterator[tuple[int, U8 | None]]]
"""Yields (t_ns, grey image, or None when undecodable) for the given sorted frame times."""


def write_flight(
    out: Path,
    s: ImportStreams,
    overwrite: bool,
    progress: bool,
    camera: CameraInfo | None = None,
    frame_t_ns: list[int] | None = None,
    frames: Frames | None = None,
    camera_mount: str = "gimbal_nadir",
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
            world, xyz = gnss_world(lla)
            meta_kw = {"crs_wkt": world.crs_wkt, "origin_crs_xy": world.origin_crs_xy}
    if frame_t_ns is not None and len(frame_t_ns):
        before = sum(1 for ft in frame_t_ns if ft < t[0])
        count_dropped(d, "frames_before_imu", before, s.file)
        frame_t_ns = [ft for ft in frame_t_ns if ft >= t[0]]
    if camera is not None and not frame_t_ns:
        camera = None
    if camera is not None and frame_t_ns:
        camera = replace(camera, rate_hz=_median_rate_hz(np.asarray(frame_t_ns, np.int64)))
    s.source["dropped"] = d  # the same dict: frames dropped while writing still count
    meta = FlightMeta(
        altitude_source="baro0" if altitude else "none",
        camera_mount=camera_mount,
        source=s.source,
        **meta_kw,
    )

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
            count_dropped(d, "frames_unreadable_or_resized", bad, s.file)
    logger.info("%s: wrote %s", s.file, out)
    return out


def check_source(source: Path | str, kind: str) -> Path:
    """The source log as a path; `FlightLogError` naming it when it does not exist."""
    path = Path(source)
    if not path.exists():
        raise FlightLogError(f"{path}: no such {kind}")
    return path


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type name when it has none)."""
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]
