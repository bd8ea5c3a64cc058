"""Benchmark of the online navigator: time per frame and memory over a one-hour flight.

Two parts, one JSON object:

- ``step``: `geonav.nav.navigator.Navigator` fed a logged flight's events (default: the
  turku noon flight of bench/turku_localize.py, or any ``--map`` / ``--flight``), online
  (fixed-lag), per frame: median and p95 of the whole step and of its stages (predict,
  localize, update), beside the bare encoder calls the localizer makes (the floor): one
  normalisation of the live image and the network on the 11 turned images.
- ``hour``: a simulated one-hour flight, laps of a closed path (the procedural world's,
  built here with PCA codes unless ``--hour-map`` is given), IMU at 200 Hz (ADIS16448),
  the camera at ``--hour-camera-hz`` (1 Hz by default, to keep the run short; the graph
  gets a keyframe every 0.2 s either way), images rendered in memory under noon light,
  fed to the navigator event by event. Resident memory (RSS) and what the core holds (IMU
  samples, fix rows) are sampled every simulated minute; the report gives RSS at 5, 30
  and 60 minutes and the slope after the first five.

Usage::

    .venv/bin/python bench/nav.py                       # both parts
    .venv/bin/python bench/nav.py --skip-hour           # per-frame time only
    .venv/bin/python bench/nav.py --hour-s 600          # a shorter "hour"
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from factors.imu import ImuNoise
from geonav.geo.path import PathPolyline
from geonav.imaging.lighting import condition_lighting
from geonav.imaging.render import Renderer
from geonav.imaging.sensor import apply_sensor, sensor_preset
from geonav.localize.config import LocalizerConfig
from geonav.localize.heading import rotate_images
from geonav.nav.events import Event, imu_events, merge_events
from geonav.nav.navigator import Navigator
from geonav.nav.navigator_config import NavigatorConfig
from geonav.records import CameraFrame, ImuBlock
from geonav.refmap.store import ReferenceMap
from replay.flight.events import flight_events
from replay.flight.reader import Flight
from replay.sim.imu import IMU_PRESETS, simulate_imu
from replay.sim.trajectory import Trajectory, TrajectoryConfig

ROOT = Path(__file__).resolve().parents[1]
ANGLES = LocalizerConfig().heading_angles_deg  # geonav nav's default: the paper's 11


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms, dtype=np.float64)
    a = a[np.isfinite(a)]
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95))}


def bench_step(map_dir: Path, flight_dir: Path, threads: int) -> dict[str, object]:
    flight = Flight.open(flight_dir)
    refmap = ReferenceMap.open(map_dir)
    cfg = NavigatorConfig(localizer=LocalizerConfig(heading_angles_deg=ANGLES))
    altitude = flight.read_altitude()
    nav = Navigator(
        refmap, flight.imu_noise(), cfg, flight.imu_info.body_T_imu,
        altitude=altitude is not None and len(altitude.t_ns) > 0, threads=threads,
    )  # fmt: skip
    frames = []
    floor = []
    for e in flight_events(flight):
        frames += nav.feed(e)
        if not isinstance(e, CameraFrame):
            continue
        fr = e
        if fr.frame_index % 4 == 0 and fr.image_gray_u8 is not None:  # the bare encoder calls
            # as the localizer makes them: the live image normalised once, the normalised
            # image turned (outside the timing), the network on the 11 images
            enc = nav.localizer.encoder
            turns = np.array([a for a in ANGLES if a != 0.0])
            t0 = time.perf_counter()
            normed = enc.normalise(fr.image_gray_u8[None])
            t1 = time.perf_counter()
            batch = np.concatenate([normed, rotate_images(normed[0], turns)])
            t2 = time.perf_counter()
            enc.encode_normalised(batch)
            floor.append((time.perf_counter() - t2 + t1 - t0) * 1e3)
    frames += nav.finish()
    steady = frames[20:]  # after the start-up
    out: dict[str, object] = {
        "map": str(map_dir),
        "flight": str(flight_dir),
        "frames": len(frames),
        "threads": threads,
        "step_ms": _stats([f.timings_ms.get("total", math.nan) for f in steady]),
        "stages_ms_median": {
            k: float(np.nanmedian([f.timings_ms.get(k, math.nan) for f in steady]))
            for k in ("predict", "localize", "update")
        },
        "encoder_floor_ms": _stats(floor),
    }
    med = out["step_ms"]["median"]  # type: ignore[index]
    out["step_over_encoder_floor"] = med / out["encoder_floor_ms"]["median"]  # type: ignore[index]
    refmap.close()
    return out


def _hour_map(work: Path) -> Path:
    from geonav.map_train import train_map
    from geonav.refmap.store import build_map
    from geonav.world.build import write_world

    files = write_world(work / "world.tif", size_m=(600.0, 400.0), seed=0)
    m = build_map(files.ortho, files.path, work / "map")
    train_map(m, encoder_kind="pca", input_norm="unit", calibration_views=150)
    return m


def bench_hour(
    map_dir: Path | None, hour_s: float, camera_hz: float, threads: int
) -> dict[str, object]:
    work = Path(tempfile.mkdtemp(prefix="geonav-nav-bench-"))
    t_build = time.perf_counter()
    map_dir = map_dir or _hour_map(work)
    build_s = time.perf_counter() - t_build
    refmap = ReferenceMap.open(map_dir)
    loop = np.asarray(refmap.manifest["path"]["world_xy"], dtype=np.float64)
    if np.hypot(*(loop[0] - loop[-1])) > 1.0:
        raise SystemExit(f"{map_dir}: the hour needs a closed path (laps)")
    length = PathPolyline.from_world_xy(loop).length_m
    laps = math.ceil(hour_s * TrajectoryConfig().cruise_speed_mps / length) + 1
    many = np.concatenate([loop] + [loop[1:]] * (laps - 1))
    traj = Trajectory.along(
        PathPolyline.from_world_xy(many),
        TrajectoryConfig(duration_s=hour_s, altitude_m=refmap.altitude_m),
    )
    spec = IMU_PRESETS["adis16448"]
    imu = simulate_imu(traj, rate_hz=200.0, spec=spec, seed=0)
    block = ImuBlock(imu.t_ns, imu.gyro_radps, imu.accel_mps2)
    noise = ImuNoise(
        gyro_noise_density_radps_rthz=spec.gyroscope_noise_density,
        gyro_random_walk_radps2_rthz=spec.gyroscope_random_walk,
        accel_noise_density_mps2_rthz=spec.accelerometer_noise_density,
        accel_random_walk_mps3_rthz=spec.accelerometer_random_walk,
    )
    cfg = NavigatorConfig(localizer=LocalizerConfig(heading_angles_deg=ANGLES))
    nav = Navigator(refmap, noise, cfg, threads=threads)
    renderer = Renderer(
        refmap.ortho, refmap.camera, refmap.altitude_m, lighting=condition_lighting("noon")
    )
    effects = sensor_preset("noon")
    rng = np.random.default_rng(1)
    cam_t = np.arange(0.0, traj.t1_s, 1.0 / camera_hz)
    pos, yaw = traj.world_t_body(cam_t), traj.yaw(cam_t)
    rss: list[tuple[float, float]] = []
    held: list[tuple[float, int, int]] = []
    step_ms: list[float] = []
    errors: list[float] = []
    next_sample = 0.0

    def frames() -> Iterator[CameraFrame]:
        for i, t in enumerate(cam_t):
            view = renderer.render((pos[i, 0], pos[i, 1], yaw[i]), altitude_m=float(pos[i, 2]))
            yield CameraFrame(round(t * 1e9), apply_sensor(view, effects, rng), frame_index=i)

    events: Iterator[Event] = merge_events(imu_events(block), frames())
    t0 = time.perf_counter()
    for e in events:
        done = nav.feed(e)
        for f in done:
            step_ms.append(f.timings_ms.get("total", math.nan))
            if f.world_T_body is not None:
                k = round(f.t_ns * 1e-9 * camera_hz)
                errors.append(
                    float(np.hypot(*(f.world_T_body[:2, 3] - pos[min(k, len(pos) - 1), :2])))
                )
        t = e.t_ns * 1e-9
        if isinstance(e, CameraFrame) and t >= next_sample:
            rss.append((t / 60.0, _rss_mb()))
            fixes = nav.fuser.fixes
            held.append((t / 60.0, len(nav.fuser.stream), len(fixes) - fixes.first_row))
            next_sample += 60.0
    wall = time.perf_counter() - t0
    rss.append((cam_t[-1] / 60.0, _rss_mb()))
    minutes = np.array([m for m, _ in rss])
    mb = np.array([r for _, r in rss])
    late = minutes >= 5.0
    slope = float(np.polyfit(minutes[late], mb[late], 1)[0]) if late.sum() >= 2 else math.nan
    refmap.close()

    def at(m: float) -> float:
        return float(mb[np.argmin(np.abs(minutes - m))])

    return {
        "simulated_s": float(traj.t1_s),
        "camera_hz": camera_hz,
        "frames": len(cam_t),
        "keyframes": nav.fuser.n_keyframes,
        "laps": float(traj.t1_s * 5.0 / length),
        "map": str(map_dir),
        "map_build_s": build_s,
        "wall_s": wall,
        "rss_mb": {
            "5_min": at(5.0),
            "30_min": at(30.0),
            "60_min": at(60.0),
            "max": float(mb.max()),
        },
        "rss_slope_mb_per_hour_after_5_min": slope * 60.0,
        "imu_samples_held_max": max(n for _, n, _ in held),
        "fix_rows_held_max": max(n for _, _, n in held),
        "step_ms": _stats(step_ms),
        "fused_error_m": _stats(errors) if errors else None,
        "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--map", type=Path, default=ROOT / "bench_out/turku/map_ae")
    p.add_argument("--flight", type=Path, default=ROOT / "bench_out/turku/flight_noon")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--skip-step", action="store_true")
    p.add_argument("--skip-hour", action="store_true")
    p.add_argument("--hour-map", type=Path, default=None, help="a map with a closed path")
    p.add_argument("--hour-s", type=float, default=3600.0)
    p.add_argument("--hour-camera-hz", type=float, default=1.0)
    a = p.parse_args()
    out: dict[str, object] = {}
    if not a.skip_step:
        if not (a.map.is_dir() and a.flight.is_dir()):
            out["step"] = {"skipped": f"{a.map} or {a.flight} missing: run turku_localize.py"}
        else:
            out["step"] = bench_step(a.map, a.flight, a.threads)
    if not a.skip_hour:
        out["hour"] = bench_hour(a.hour_map, a.hour_s, a.hour_camera_hz, a.threads)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
