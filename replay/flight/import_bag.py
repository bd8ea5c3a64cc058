"""ROS bag importer: a ROS 1 or ROS 2 bag into the flight folder layout (via rosbags).

ROS sensor_msgs/Imu is REP-103 FLU already; images become greyscale frames.
Cleaning and writing are shared with the ULog importer (replay.flight.import_common).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from replay.flight.format import CameraInfo, FlightLogError
from replay.flight.import_common import (
    DEFAULT_GNSS_STD_H_V_M,
    U8,
    ImportStreams,
    check_source,
    count_dropped,
    first_line,
    pressure_altitude_m,
    write_flight,
)
from replay.flight.reader import read_camera_yaml

logger = logging.getLogger(__name__)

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


def _camera(
    msg: Any | None, size: tuple[int, int], file: Path, topic: str, calib: Path | None
) -> tuple[CameraInfo, str]:
    """The camera and its mount: from `calib` if given, else from the CameraInfo message.

    Raises:
        FlightLogError: No calibration and no CameraInfo that fits the images, or a
            calibration of another size.
    """
    width, height = size
    if calib is not None:
        info, mount = read_camera_yaml(calib)
        if (info.width_px, info.height_px) != size:
            raise FlightLogError(
                f"{calib}: resolution {info.width_px}x{info.height_px}, the images of {topic} "
                f"in {file} are {width}x{height}"
            )
        return replace(info, comment=info.comment or f"calibration from {calib.name}"), mount
    info_from_msg = _camera_info(msg, width, height, file)
    if info_from_msg is None:
        raise FlightLogError(
            f"{file}: {topic}: no sensor_msgs/CameraInfo that fits its {width}x{height} images; "
            "give the camera's calibration with --camera CALIB.yaml (cam0/sensor.yaml's keys)"
        )
    return info_from_msg, "gimbal_nadir"


def _camera_info(msg: Any | None, width: int, height: int, file: Path) -> CameraInfo | None:
    """CameraInfo from a sensor_msgs/CameraInfo message that fits the images, or None."""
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
        logger.warning("%s: CameraInfo does not fit the %dx%d images", file, width, height)
    return None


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
            raise FlightLogError(f"{path}: not a readable ROS bag ({first_line(exc)})") from exc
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
                        f"{self.path}: unreadable message ({first_line(exc)})"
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
    camera: Path | str | None = None,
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
        camera: The camera's calibration (cam0/sensor.yaml's keys and `camera_mount`;
            `replay.flight.reader.read_camera_yaml`); needed when the bag has no
            CameraInfo that fits its images, and used instead of one when given.

    Returns:
        `out`.

    Raises:
        FlightLogError: A missing or unreadable bag, no or several IMU topics (or several of
            another stream) and none chosen, an unsupported image encoding, no IMU messages,
            images without a calibration.
    """
    path, out = check_source(source, "bag"), Path(out)
    if imu_topic == "":
        raise ValueError("imu_topic must name a topic or be None, got ''")
    bag = _Bag(path)
    try:
        calib = None if camera is None else Path(camera)
        return _import_bag(
            bag, out, imu_topic, image_topic, gnss_topic, pressure_topic, overwrite, progress, calib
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
    calib: Path | None = None,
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
    s = ImportStreams(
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
    count_dropped(s.dropped, "gnss_no_fix", no_fix, path)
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

    camera, mount = None, "gimbal_nadir"
    if img is not None and frame_t and size is not None:
        camera, mount = _camera(info_msg, size, path, img, calib)
    elif img is not None and frame_t:
        logger.warning("%s: %s: no decodable frame; no camera stream", path, img)
    # Frame times to write: first of each exact duplicate, sorted.
    order = sorted(set(frame_t))
    count_dropped(s.dropped, "frame_duplicate", len(frame_t) - len(order), path)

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

    return write_flight(out, s, overwrite, progress, camera, order, frames, mount)
