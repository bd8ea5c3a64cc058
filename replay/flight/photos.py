"""Geotagged photo sets as flights: `geonav import photos`.

Nadir photos as drones write them: EXIF GPS (latitude, longitude, altitude), DJI's XMP
(``drone-dji:RelativeAltitude``, ``GimbalYawDegree``, ``GimbalPitchDegree``, the flight's
roll, pitch and yaw) and the EXIF focal length with its 35 mm equivalent, which give the
intrinsics when no calibration file is given. Photos without EXIF take the same fields
from a metadata CSV (`METADATA_COLUMNS`, the columns of the Brighton Beach set).

The flight written has no IMU: ``cam0`` holds the photos (copied, not re-encoded) in time
order and a ``sensor.yaml`` for the one camera, ``gnss0`` the photos' GNSS as a reference
track, and ``cam0/photos.csv`` (`PHOTOS_HEADER`) what each photo's metadata said: its
file, height above take-off and the gimbal's and airframe's attitude. Angles there are as
the drone writes them: yaw clockwise from north, pitch -90 looking straight down.
"""

from __future__ import annotations

import csv
import logging
import math
import re
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.imaging.camera import BODY_R_CAM
from replay.flight.format import CAM, MAV, CameraInfo, FlightLogError, FlightWriter

logger = logging.getLogger(__name__)

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
PHOTOS_TABLE = f"{CAM}/photos.csv"
PHOTOS_HEADER = (
    "#timestamp [ns],source_file,relative_altitude [m],gimbal_yaw [deg],gimbal_pitch [deg],"
    "gimbal_roll [deg],flight_yaw [deg],flight_pitch [deg],flight_roll [deg]"
)
METADATA_COLUMNS = ("file", "lat", "lon")
"""The columns a metadata CSV must have; `_CSV_FIELDS` are read when present."""
_CSV_FIELDS = {
    "datetime_original": "datetime",
    "exif_gps_alt_m": "alt_m",
    "xmp_RelativeAltitude": "relative_altitude_m",
    "xmp_GimbalYawDegree": "gimbal_yaw_deg",
    "xmp_GimbalPitchDegree": "gimbal_pitch_deg",
    "xmp_GimbalRollDegree": "gimbal_roll_deg",
    "xmp_FlightYawDegree": "flight_yaw_deg",
    "xmp_FlightPitchDegree": "flight_pitch_deg",
    "xmp_FlightRollDegree": "flight_roll_deg",
    "width": "exif_width_px",
    "height": "exif_height_px",
    "focal_mm": "focal_mm",
    "focal_35mm": "focal_35mm",
    "model": "model",
}
_XMP_FIELDS = {
    "RelativeAltitude": "relative_altitude_m",
    "GimbalYawDegree": "gimbal_yaw_deg",
    "GimbalPitchDegree": "gimbal_pitch_deg",
    "GimbalRollDegree": "gimbal_roll_deg",
    "FlightYawDegree": "flight_yaw_deg",
    "FlightPitchDegree": "flight_pitch_deg",
    "FlightRollDegree": "flight_roll_deg",
}
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
"""The 35 mm equivalent focal length gives the sensor's diagonal field of view on this one,
the 36 x 24 mm frame's [mm]."""
SENSOR_ASPECT = 4.0 / 3.0
"""The sensor an image wider than 3:2 was cropped from (`sensor_diagonal_px`) [-]."""
NAN = math.nan


@dataclass(frozen=True)
class PhotoMeta:
    """What one photo's EXIF/XMP (or metadata row) says; NaN / None where it says nothing."""

    file: str
    datetime: str | None = None
    lat_deg: float = NAN
    lon_deg: float = NAN
    alt_m: float = NAN
    """GPS altitude (above the ellipsoid or sea level, as the camera wrote it) [m]."""
    relative_altitude_m: float = NAN
    """Height above the take-off point (DJI's RelativeAltitude) [m]."""
    gimbal_yaw_deg: float = NAN
    gimbal_pitch_deg: float = NAN
    gimbal_roll_deg: float = NAN
    flight_yaw_deg: float = NAN
    flight_pitch_deg: float = NAN
    flight_roll_deg: float = NAN
    exif_width_px: int = 0
    """The size the EXIF describes (the camera's; a photo may have been downsampled since)."""
    exif_height_px: int = 0
    focal_mm: float = NAN
    focal_35mm: float = NAN
    focal_plane_px_per_mm: float = NAN
    """EXIF FocalPlaneXResolution in pixels per mm of the sensor at `exif_width_px`."""
    model: str = ""
    image_size_px: tuple[int, int] = (0, 0)
    """The image's own (width, height), as read (0, 0: not read)."""

    @property
    def has_gps(self) -> bool:
        """True when the photo has a latitude and longitude."""
        return math.isfinite(self.lat_deg) and math.isfinite(self.lon_deg)


def _float(text: Any) -> float:
    try:
        return float(str(text).strip()) if text not in (None, "") else NAN
    except ValueError:
        return NAN


def _rational(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return NAN


def _dms(values: Any, ref: Any, negative: str) -> float:
    try:
        d, m, s = (_rational(v) for v in values)
    except (TypeError, ValueError):
        return NAN
    out = d + m / 60.0 + s / 3600.0
    return -out if str(ref).strip().upper().startswith(negative) else out


def read_exif(path: Path) -> PhotoMeta:
    """A photo's EXIF GPS, focal lengths and DJI XMP (Pillow reads the EXIF).

    Raises:
        InputError: The file is not an image Pillow can open.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            size = im.size
    except (OSError, UnidentifiedImageError) as e:
        raise InputError(f"{path}: not a readable image ({e})") from None
    ex = exif.get_ifd(0x8769)  # Exif IFD
    gps = exif.get_ifd(0x8825)  # GPS IFD
    kw: dict[str, Any] = {"file": path.name, "model": str(exif.get(0x0110, "")).strip("\x00 ")}
    kw["image_size_px"] = (int(size[0]), int(size[1]))
    if 2 in gps and 4 in gps:
        kw["lat_deg"] = _dms(gps[2], gps.get(1, "N"), "S")
        kw["lon_deg"] = _dms(gps[4], gps.get(3, "E"), "W")
    if 6 in gps:
        below = gps.get(5, 0) in (1, b"\x01")
        kw["alt_m"] = -_rational(gps[6]) if below else _rational(gps[6])
    if 0x9003 in ex:
        kw["datetime"] = str(ex[0x9003]).strip("\x00 ")
    kw["focal_mm"] = _rational(ex.get(0x920A))
    kw["focal_35mm"] = _rational(ex.get(0xA405))
    kw["exif_width_px"] = int(ex.get(0xA002, size[0]) or size[0])
    kw["exif_height_px"] = int(ex.get(0xA003, size[1]) or size[1])
    res, unit = _rational(ex.get(0xA20E)), ex.get(0xA210, 2)
    mm_per_unit = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}.get(int(unit), NAN)
    kw["focal_plane_px_per_mm"] = res / mm_per_unit
    kw.update(_read_xmp(path))
    return PhotoMeta(**kw)


def _read_xmp(path: Path) -> dict[str, float]:
    """DJI's drone-dji attributes from the XMP packet (attribute or element form)."""
    data = path.read_bytes()
    a, b = data.find(b"<x:xmpmeta"), data.find(b"</x:xmpmeta>")
    if a < 0 or b < a:
        return {}
    xmp = data[a:b].decode("utf-8", errors="replace")
    out: dict[str, float] = {}
    for key, field_name in _XMP_FIELDS.items():
        m = re.search(rf'drone-dji:{key}\s*=\s*"([^"]*)"', xmp) or re.search(
            rf"<drone-dji:{key}>([^<]*)</drone-dji:{key}>", xmp
        )
        if m:
            out[field_name] = _float(m.group(1))
    return out


def read_metadata_csv(path: Path) -> dict[str, PhotoMeta]:
    """Photo metadata by file name from a CSV (at least `METADATA_COLUMNS`).

    Raises:
        InputError: Unreadable, missing a column, or a row with an unusable number.
    """
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise InputError(f"{path}: not a readable CSV ({e})") from None
    have = set(rows[0]) if rows else set()
    missing = [c for c in METADATA_COLUMNS if c not in have]
    if missing:
        raise InputError(
            f"{path}: expected columns {', '.join(METADATA_COLUMNS)} (and optionally "
            f"{', '.join(_CSV_FIELDS)}); missing {', '.join(missing)}"
        )
    out: dict[str, PhotoMeta] = {}
    for i, row in enumerate(rows, start=2):
        kw: dict[str, Any] = {"file": row["file"].strip()}
        kw["lat_deg"], kw["lon_deg"] = _float(row["lat"]), _float(row["lon"])
        for col, name in _CSV_FIELDS.items():
            text = (row.get(col) or "").strip()
            if name in ("datetime", "model"):
                kw[name] = text or (None if name == "datetime" else "")
            elif name.startswith("exif_"):
                kw[name] = int(_float(text)) if math.isfinite(_float(text)) else 0
            else:
                kw[name] = _float(text)
        if row["lat"].strip() and not PhotoMeta(**kw).has_gps:
            raise InputError(f"{path}:{i}: expected lat, lon in degrees, got {row['lat']!r}")
        out[kw["file"]] = PhotoMeta(**kw)
    return out


def sensor_diagonal_px(width_px: int, height_px: int) -> float:
    """The diagonal of the sensor's frame, in this image's pixels [px].

    A camera writes the 35 mm equivalent of its sensor, whatever the image's aspect. An
    image of 4:3 or 3:2 is the whole sensor: its own diagonal. A wider one (16:9) is taken
    as a 4:3 sensor (`SENSOR_ASPECT`: phones and drone cameras) cropped in height, the full
    width kept: a 4000 x 2250 photo of DJI's FC300S (94 deg across the 4000 x 3000 frame's
    diagonal, 20 mm equivalent) spans 81 deg across, not the 87 deg that the 16:9 image's
    own diagonal would give.
    """
    long_px, short_px = max(width_px, height_px), min(width_px, height_px)
    if long_px > 1.5 * short_px * (1.0 + 1e-3):
        return long_px * math.hypot(1.0, 1.0 / SENSOR_ASPECT)
    return math.hypot(width_px, height_px)


def camera_from_exif(meta: PhotoMeta, width_px: int, height_px: int) -> CameraInfo:
    """A pinhole camera for an image of this size from its EXIF focal length.

    The 35 mm equivalent (on the sensor's diagonal, `sensor_diagonal_px`) first; else the
    focal length with the focal plane resolution, scaled from the EXIF size to this one. No
    distortion: the photo is taken as rectified, as drone cameras write them.

    Raises:
        InputError: Neither is there.
    """
    diag_px = sensor_diagonal_px(width_px, height_px)
    if math.isfinite(meta.focal_35mm) and meta.focal_35mm > 0:
        f_px = meta.focal_35mm * diag_px / FULL_FRAME_DIAGONAL_MM
        how = f"35 mm equivalent {meta.focal_35mm:g} mm"
    elif (
        math.isfinite(meta.focal_mm)
        and meta.focal_mm > 0
        and math.isfinite(meta.focal_plane_px_per_mm)
        and meta.exif_width_px > 0
    ):
        f_px = meta.focal_mm * meta.focal_plane_px_per_mm * width_px / meta.exif_width_px
        how = f"focal length {meta.focal_mm:g} mm on the focal plane resolution"
    else:
        raise InputError(
            f"{meta.file}: no 35 mm equivalent focal length nor focal plane resolution in "
            "its EXIF or metadata; give the camera with --camera CALIB.yaml"
        )
    cu, cv = (width_px - 1) / 2.0, (height_px - 1) / 2.0
    nadir = np.eye(4)
    nadir[:3, :3] = BODY_R_CAM
    return CameraInfo(
        rate_hz=0.0,
        width_px=width_px,
        height_px=height_px,
        intrinsics=(f_px, f_px, cu, cv),
        body_T_cam=nadir,
        distortion_model="none",
        distortion_coefficients=(),
        comment=f"{meta.model or 'camera'}: f = {f_px:.1f} px from the EXIF {how}",
    )


def _t_ns(metas: list[PhotoMeta]) -> npt.NDArray[np.int64]:
    """Times from DateTimeOriginal, distinct [ns], in the order of `metas`.

    The camera's clock is taken as UTC; a photo without a time is 1 s after the one
    before it in `metas` (file-name order); photos of the same second are 1 ms apart in
    file-name order.
    """
    raw, prev = [], None
    for m in metas:
        t = None
        if m.datetime:
            try:
                dt = datetime.strptime(m.datetime, "%Y:%m:%d %H:%M:%S")
                t = int(dt.replace(tzinfo=UTC).timestamp()) * 1_000_000_000
            except ValueError:
                logger.warning("%s: DateTimeOriginal %r is not EXIF's format", m.file, m.datetime)
        if t is None:
            t = (prev + 1_000_000_000) if prev is not None else 1_000_000_000
        raw.append(t)
        prev = t
    out = np.array(raw, dtype=np.int64)
    order = np.argsort(out, kind="stable")
    for j in range(1, len(order)):
        a, b = order[j - 1], order[j]
        out[b] = max(out[b], out[a] + 1_000_000)
    return out


def import_photos(
    source: Path | str,
    out: Path | str,
    camera_yaml: Path | str | None = None,
    metadata_csv: Path | str | None = None,
    gnss_sigma_m: float = 2.0,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Write a photo set as a flight folder (cam0, gnss0, cam0/photos.csv; no IMU).

    Args:
        source: Folder of photos (JPEG, PNG or TIFF).
        out: Flight folder to write.
        camera_yaml: A calibration (cam0/sensor.yaml keys); None: from the EXIF focal length.
        metadata_csv: Metadata by file name (`METADATA_COLUMNS`), for photos without EXIF;
            where both say something the CSV wins. With it, the photos are its rows.
        gnss_sigma_m: Horizontal standard deviation written for the photos' GNSS [m]. A
            photo without a GPS altitude gets 0 m in gnss0 (nothing navigates on it).
        overwrite: Replace an existing flight folder.
        progress: Show a progress bar.

    Raises:
        InputError: No photos, photos of more than one size, no photo with a position, or a
            camera that cannot be found.
    """
    from tqdm import tqdm

    from geonav.imaging.live_camera import LiveCamera
    from replay.flight.import_common import gnss_world
    from replay.flight.reader import read_camera_yaml

    src = Path(source)
    if not src.is_dir():
        raise InputError(f"{src}: expected a folder of photos")
    if not (math.isfinite(gnss_sigma_m) and gnss_sigma_m > 0):
        raise InputError(f"--gnss-sigma: expected a positive number of metres, got {gnss_sigma_m}")
    table = read_metadata_csv(Path(metadata_csv)) if metadata_csv is not None else {}
    if table:
        files = [src / name for name in sorted(table)]
        for p in files:
            if not p.is_file():
                raise InputError(f"{metadata_csv}: lists {p.name}, which is not in {src}")
    else:
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)
    if not files:
        raise InputError(f"{src}: no photos ({', '.join(PHOTO_SUFFIXES)})")
    metas, sizes = [], []
    for p in tqdm(files, desc="read photos", disable=not progress):
        m = read_exif(p)
        sizes.append(m.image_size_px)
        row = table.get(p.name)
        if row is not None:
            m = replace(row, focal_plane_px_per_mm=m.focal_plane_px_per_mm)
        metas.append(m)
    if len(set(sizes)) > 1:
        raise InputError(
            f"{src}: photos of more than one size "
            f"({', '.join(sorted(f'{w}x{h}' for w, h in set(sizes)))}); "
            "import each camera's photos on their own"
        )
    width, height = sizes[0]
    with_gps = [m.has_gps for m in metas]
    if not any(with_gps):
        raise InputError(
            f"{src}: no photo has a GPS position (EXIF GPS or --metadata CSV lat, lon)"
        )
    for m in metas:
        if not m.has_gps:
            logger.warning("%s: no GPS position; it is imported without a GNSS fix", m.file)
    t_ns = _t_ns(metas)
    mount = "gimbal_nadir"
    if camera_yaml is not None:
        info, mount = read_camera_yaml(Path(camera_yaml))
        if (info.width_px, info.height_px) != (width, height):
            raise InputError(
                f"{camera_yaml}: resolution {info.width_px}x{info.height_px} does not match the "
                f"photos' {width}x{height}"
            )
    else:
        info = camera_from_exif(next(m for m in metas if m.has_gps), width, height)
    try:
        LiveCamera(width, height, info.intrinsics, "none")
    except ValueError as e:
        raise InputError(f"{camera_yaml or src}: {e}") from None
    order = np.argsort(t_ns, kind="stable")
    if len(t_ns) > 1:
        info = replace(
            info, rate_hz=1e9 / float(np.median(np.diff(np.sort(t_ns).astype(np.float64))))
        )
    gps_i = [int(i) for i in order if with_gps[i]]
    lla = np.array([[metas[i].lat_deg, metas[i].lon_deg, metas[i].alt_m] for i in gps_i])
    lla[:, 2] = np.where(np.isfinite(lla[:, 2]), lla[:, 2], 0.0)
    world, xyz = gnss_world(lla)
    meta = replace(
        world,
        camera_mount=mount,
        source={
            "importer": "geonav import photos",
            "folder": str(src.resolve()),
            "photos": len(files),
        },
    )
    rows = [PHOTOS_HEADER]
    with FlightWriter(out, imu=None, meta=meta, camera=info, gnss=True, overwrite=overwrite) as w:
        for i in order:
            w.add_frame_file(int(t_ns[i]), files[i])
            m = metas[i]
            vals = (
                m.relative_altitude_m,
                m.gimbal_yaw_deg,
                m.gimbal_pitch_deg,
                m.gimbal_roll_deg,
                m.flight_yaw_deg,
                m.flight_pitch_deg,
                m.flight_roll_deg,
            )
            rows.append(
                f"{int(t_ns[i])},{m.file},"
                + ",".join("" if math.isnan(v) else repr(v) for v in vals)
            )
        w.append_gnss(
            t_ns[gps_i],
            lla,
            xyz,
            np.tile([gnss_sigma_m, 2.5 * gnss_sigma_m], (len(gps_i), 1)),
        )
        w.add_text(PHOTOS_TABLE, "\n".join(rows) + "\n")
    logger.info("%s: %d photos, %d with GPS", out, len(files), len(gps_i))
    return Path(out)


@dataclass(frozen=True)
class PhotoTable:
    """cam0/photos.csv: one row per frame, NaN where the photo said nothing."""

    t_ns: npt.NDArray[np.int64]
    source_file: list[str]
    relative_altitude_m: npt.NDArray[np.float64]
    gimbal_yaw_deg: npt.NDArray[np.float64]
    gimbal_pitch_deg: npt.NDArray[np.float64]


def read_photo_table(flight_root: Path | str) -> PhotoTable | None:
    """A photo set's cam0/photos.csv, or None when the flight is not one.

    Raises:
        FlightLogError: A malformed row (the message names the file and line).
    """
    p = Path(flight_root) / MAV / PHOTOS_TABLE
    if not p.is_file():
        return None
    t, names, vals = [], [], []
    with p.open(newline="") as f:
        for no, row in enumerate(csv.reader(f), start=1):
            if not row or row[0].startswith("#"):
                continue
            if len(row) != 9:
                raise FlightLogError(
                    f"{p}:{no}: expected 9 columns ({PHOTOS_HEADER}), got {len(row)}"
                )
            try:
                t.append(int(row[0]))
            except ValueError:
                raise FlightLogError(
                    f"{p}:{no}: expected an integer timestamp, got {row[0]!r}"
                ) from None
            names.append(row[1])
            vals.append([_float(v) for v in row[2:5]])
    v = np.array(vals, dtype=np.float64).reshape(-1, 3)
    return PhotoTable(np.array(t, np.int64), names, v[:, 0], v[:, 1], v[:, 2])
