"""`geonav sim flight`: a simulated flight along a map's planned path, in the EuRoC layout.

The trajectory (`replay.sim.trajectory`) is a smooth multirotor flight: hover,
a smooth speed ramp, cruise with lateral wander inside the reference grid and
small altitude and yaw variation, and a stop. Its IMU at 200 Hz is the exact
derivative of that trajectory plus white noise and random-walk bias from a
named MEMS preset; the barometer at 25 Hz reads the true altitude plus noise and
a slow drift; the camera at 10 Hz is a gimballed nadir camera (roll and pitch
stabilised, yaw with the body) rendered from the map's orthophoto under one of
the paper's lighting conditions, or from another orthophoto of the same place.
Ground truth holds pose, velocity and the true biases at the IMU rate.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from geonav.errors import InputError
from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.imaging.camera import BODY_R_CAM
from geonav.imaging.lighting import CONDITIONS, condition_lighting
from geonav.imaging.live_camera import LiveCamera
from geonav.imaging.live_render import LiveRenderer
from geonav.imaging.render import Renderer
from geonav.imaging.sensor import apply_sensor, no_effects, sensor_preset
from geonav.refmap.store import ReferenceMap
from replay.flight.format import AltitudeInfo, CameraInfo, FlightMeta, FlightWriter, ImuInfo
from replay.sim.handheld import CALM_S, HandHeldStart, imu_rotation
from replay.sim.imu import IMU_PRESETS, in_imu_frame, simulate_imu
from replay.sim.trajectory import GRAVITY_MPS2, Motion, Trajectory, TrajectoryConfig

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class SimConfig:
    """What the simulator does besides the trajectory."""

    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    """The flight itself (speed, wander, duration); altitude and heading come from the map."""
    imu_preset: str = "adis16448"
    """Named IMU noise model (`replay.sim.imu.IMU_PRESETS`); "none" for a perfect IMU."""
    imu_rate_hz: float = 200.0
    """IMU rate [Hz]."""
    camera_rate_hz: float = 10.0
    """Camera rate [Hz]."""
    baro_rate_hz: float = 25.0
    """Barometer rate [Hz]."""
    baro_noise_m: float = 0.3
    """Barometer white noise [m]."""
    baro_drift_m_per_sqrt_s: float = 0.02
    """Barometer drift, a random walk [m/sqrt(s)]."""
    condition: str | None = "noon"
    """Lighting of the live views (one of the six), or None for the orthophoto as it is."""
    sensor_effects: bool = True
    """Apply sensor noise, blur, vignetting and JPEG to the live views."""
    seed: int = 0
    """Seed of everything random."""
    hand_held_s: float = 0.0
    """Seconds of a hand-held start before the flight: the vehicle carried and shaken
    about its start pose (`replay.sim.handheld.HandHeldStart`); 0: none."""
    hand_held_accel_mps2: float = 3.0
    """RMS acceleration of the hand-held start [m/s^2]."""
    hand_held_rate_radps: float = 1.0
    """Largest angular rate of the hand-held start [rad/s]."""
    imu_mount: str = "flu"
    """How the IMU sits in the body: a name of `replay.sim.handheld.MOUNTS` (``x-up``: its
    x axis along the body's z) or ``roll,pitch,yaw`` [deg]; written as imu0's T_BS, and
    the samples and true biases are in the IMU's frame."""
    gyro_bias_radps: float | None = None
    """Turn-on gyro bias sigma per axis [rad/s]; None: the preset's."""
    accel_bias_mps2: float | None = None
    """Turn-on accelerometer bias sigma per axis [m/s^2]; None: the preset's."""

    def __post_init__(self) -> None:
        if self.imu_preset not in IMU_PRESETS:
            raise ValueError(
                f"imu_preset must be one of {sorted(IMU_PRESETS)}, got {self.imu_preset!r}"
            )
        if self.condition is not None and self.condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {self.condition!r}")
        for name in ("imu_rate_hz", "camera_rate_hz", "baro_rate_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.hand_held_s != 0 and not self.hand_held_s >= CALM_S:
            raise ValueError(f"hand_held_s must be 0 or >= {CALM_S}, got {self.hand_held_s!r}")
        imu_rotation(self.imu_mount)  # raises on a bad mount
        for name in ("gyro_bias_radps", "accel_bias_mps2"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")


def quat_wxyz_from_R(R: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Unit quaternions (w, x, y, z), w >= 0, from rotation matrices (N, 3, 3)."""
    m = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    w = np.sqrt(np.maximum(0.0, 1 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2])) / 2
    x = np.sqrt(np.maximum(0.0, 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2])) / 2
    y = np.sqrt(np.maximum(0.0, 1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2])) / 2
    z = np.sqrt(np.maximum(0.0, 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2])) / 2
    x = np.copysign(x, m[:, 2, 1] - m[:, 1, 2])
    y = np.copysign(y, m[:, 0, 2] - m[:, 2, 0])
    z = np.copysign(z, m[:, 1, 0] - m[:, 0, 1])
    q = np.column_stack([w, x, y, z])
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def simulate_flight(
    map_dir: Path | str,
    out: Path | str,
    config: SimConfig | None = None,
    live_ortho: Path | str | None = None,
    overwrite: bool = False,
    progress: bool = False,
    camera: LiveCamera | None = None,
    flight_path: Path | str | None = None,
) -> Path:
    """Simulate a flight along a map's path (or another) and write it as a flight folder.

    Args:
        map_dir: A map folder from `geonav map build`.
        out: The flight folder to write.
        config: Simulator settings.
        live_ortho: Render the live views from this orthophoto (another date of the same
            place) instead of the map's own.
        overwrite: Replace an existing flight folder.
        camera: Render the live views through this camera (lens, size, mount;
            `geonav.imaging.live_render`); None: the map's reference camera, gimballed.
        progress: Show a progress bar over the camera frames.
        flight_path: Fly this planned path (a waypoint file, `geonav.geo.waypoints`) over
            the map instead of the map's own, looking along its tangent: a flight off the
            path the map was built for, or across an area map.

    Returns:
        The flight folder.
    """
    cfg = config or SimConfig()
    refmap = ReferenceMap.open(map_dir)
    try:
        heading = refmap.grid.config.heading_deg
        if flight_path is not None:
            path = PathPolyline.from_waypoints(read_waypoints(flight_path), refmap.ortho.world)
            heading = cfg.trajectory.heading_deg
        else:
            path = PathPolyline.from_world_xy(np.asarray(refmap.manifest["path"]["world_xy"]))
        tcfg = replace(cfg.trajectory, altitude_m=refmap.altitude_m, heading_deg=heading,
                       seed=cfg.seed)  # fmt: skip
        flight = Trajectory.along(path, tcfg)
        traj: Motion = flight
        if cfg.hand_held_s > 0:
            rates = (cfg.hand_held_accel_mps2, cfg.hand_held_rate_radps)
            traj = HandHeldStart(flight, cfg.hand_held_s, *rates, seed=cfg.seed + 2)
        if live_ortho is not None:
            ortho = Orthophoto.open(live_ortho, world=refmap.ortho.world)
        else:
            ortho = refmap.ortho
        try:
            _write(traj, refmap, ortho, cfg, Path(out), overwrite, progress, live_ortho, camera)
        finally:
            if ortho is not refmap.ortho:
                ortho.close()
    finally:
        refmap.close()
    return Path(out)


def _write(
    traj: Motion,
    refmap: ReferenceMap,
    ortho: Orthophoto,
    cfg: SimConfig,
    out: Path,
    overwrite: bool,
    progress: bool,
    live_ortho: Path | str | None,
    camera: LiveCamera | None = None,
) -> None:
    rng = np.random.default_rng(cfg.seed + 1)
    spec = IMU_PRESETS[cfg.imu_preset]
    if cfg.gyro_bias_radps is not None:
        spec = replace(spec, gyro_bias_init_radps=cfg.gyro_bias_radps)
    if cfg.accel_bias_mps2 is not None:
        spec = replace(spec, accel_bias_init_mps2=cfg.accel_bias_mps2)
    imu = simulate_imu(traj, rate_hz=cfg.imu_rate_hz, spec=spec, seed=cfg.seed)
    body_T_imu = np.eye(4)
    body_T_imu[:3, :3] = imu_rotation(cfg.imu_mount)
    imu = in_imu_frame(imu, body_T_imu[:3, :3])
    t_s = imu.t_ns.astype(np.float64) / 1e9

    baro_t_ns = np.arange(
        0, int(traj.t1_s * 1e9) + 1, round(1e9 / cfg.baro_rate_hz), dtype=np.int64
    )
    baro_t = baro_t_ns / 1e9
    drift = np.cumsum(
        rng.normal(0.0, cfg.baro_drift_m_per_sqrt_s * math.sqrt(1 / cfg.baro_rate_hz), len(baro_t))
    )
    baro = traj.world_t_body(baro_t)[:, 2] + drift + rng.normal(0, cfg.baro_noise_m, len(baro_t))

    cam = refmap.camera
    k = cam.K
    cam_period_ns = round(1e9 / cfg.camera_rate_hz)
    cam_t_ns = np.arange(0, int(traj.t1_s * 1e9) + 1, cam_period_ns, dtype=np.int64)
    body_T_cam = np.eye(4)
    body_T_cam[:3, :3] = BODY_R_CAM
    lighting = condition_lighting(cfg.condition) if cfg.condition else None
    renderer = Renderer(ortho, cam, refmap.altitude_m, lighting=lighting)
    live_renderer = (
        None if camera is None else LiveRenderer(ortho, camera, refmap.altitude_m, lighting)
    )
    effects = (
        sensor_preset(cfg.condition)
        if (cfg.condition and cfg.sensor_effects)
        else (sensor_preset("noon") if cfg.sensor_effects else no_effects())
    )

    world = refmap.ortho.world
    meta = FlightMeta(
        crs_wkt=world.crs.to_wkt() if world.crs is not None else None,
        origin_crs_xy=world.origin_crs_xy,
        gravity_mps2=GRAVITY_MPS2,
        altitude_source="baro0",
        camera_mount="fixed" if camera is not None and camera.mount == "fixed" else "gimbal_nadir",
        source={
            "simulator": "geonav sim flight",
            "map": str(Path(refmap.root).resolve()),
            "live_ortho": str(Path(live_ortho).resolve()) if live_ortho else None,
            "condition": cfg.condition,
            "imu_preset": cfg.imu_preset,
            "seed": cfg.seed,
            "hand_held_s": cfg.hand_held_s,
            "imu_mount": cfg.imu_mount,
            "trajectory": {k2: v for k2, v in asdict(cfg.trajectory).items()},
            "duration_s": traj.t1_s,
        },
    )
    imu_info = ImuInfo(
        rate_hz=cfg.imu_rate_hz,
        gyroscope_noise_density=spec.gyroscope_noise_density,
        gyroscope_random_walk=spec.gyroscope_random_walk,
        accelerometer_noise_density=spec.accelerometer_noise_density,
        accelerometer_random_walk=spec.accelerometer_random_walk,
        body_T_imu=body_T_imu,
        comment=f"simulated, preset {cfg.imu_preset}, mount {cfg.imu_mount}",
    )
    live = camera or LiveCamera(
        cam.width_px,
        cam.height_px,
        (float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])),
        body_T_cam=body_T_cam,
    )
    model = "radial-tangential" if live.distortion_model == "none" else live.distortion_model
    cam_info = CameraInfo(
        rate_hz=cfg.camera_rate_hz,
        width_px=live.width_px,
        height_px=live.height_px,
        intrinsics=live.intrinsics,
        body_T_cam=live.body_T_cam,
        distortion_model=model,
        distortion_coefficients=live.distortion_coefficients or (0.0, 0.0, 0.0, 0.0),
        comment=f"simulated {live.mount} camera, {cfg.condition or 'as the orthophoto'}",
    )
    alt_info = AltitudeInfo(
        rate_hz=cfg.baro_rate_hz,
        noise_m=cfg.baro_noise_m,
        random_walk_m_per_sqrt_s=cfg.baro_drift_m_per_sqrt_s,
        offset_sigma_m=cfg.baro_drift_m_per_sqrt_s * math.sqrt(1 / cfg.baro_rate_hz),  # drift[0]
        comment="simulated barometer: true altitude + noise + drift",
    )
    with FlightWriter(
        out,
        imu=imu_info,
        meta=meta,
        camera=cam_info,
        altitude=alt_info,
        ground_truth=True,
        overwrite=overwrite,
    ) as w:
        w.append_imu(imu.t_ns, imu.gyro_radps, imu.accel_mps2)
        w.append_altitude(baro_t_ns, baro)
        R = traj.world_R_body(t_s)
        w.append_ground_truth(
            imu.t_ns,
            traj.world_t_body(t_s),
            quat_wxyz_from_R(R),
            traj.velocity_world(t_s),
            imu.bias_gyro_radps,
            imu.bias_accel_mps2,
        )
        ct = cam_t_ns / 1e9
        pos, yaw = traj.world_t_body(ct), traj.yaw(ct)
        seen_by = (
            "" if camera is None else f" (the {camera.width_px}x{camera.height_px} camera's view)"
        )
        for i in tqdm(
            range(len(cam_t_ns)),
            desc="render frames",
            unit="frame",
            disable=not progress,
            leave=False,
        ):
            if live_renderer is not None:
                r = traj.world_R_body(ct[i : i + 1])[0]
                pitch, roll = -math.asin(max(-1.0, min(1.0, r[2, 0]))), math.atan2(r[2, 1], r[2, 2])
                view, valid = live_renderer.render_masked(
                    (pos[i, 0], pos[i, 1], yaw[i]), pos[i, 2], pitch, roll
                )
            else:
                view, valid = renderer.render_masked(
                    (pos[i, 0], pos[i, 1], yaw[i]), altitude_m=float(pos[i, 2])
                )
            if not valid.all():
                raise InputError(
                    f"{refmap.root}: the simulated flight leaves the orthophoto "
                    f"at t = {ct[i]:.1f} s{seen_by}"
                )
            w.add_frame(int(cam_t_ns[i]), apply_sensor(view, effects, rng))
    logger.info(
        "wrote %s: %.1f s, %d IMU samples, %d frames", out, traj.t1_s, len(imu.t_ns), len(cam_t_ns)
    )
