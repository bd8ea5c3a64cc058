"""The simulator end to end: a map, a flight in the EuRoC layout, and what must hold of it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geonav.geo.ortho import Orthophoto
from geonav.imaging.render import Renderer
from geonav.refmap.store import ReferenceMap, build_map
from geonav.world.build import write_world
from replay.flight.reader import Flight
from replay.sim.flight import SimConfig, quat_wxyz_from_R, simulate_flight
from replay.sim.imu import IMU_PRESETS, simulate_imu
from replay.sim.trajectory import Trajectory, TrajectoryConfig


@pytest.fixture(scope="module")
def world_map(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("simworld")
    files = write_world(d / "w.tif", size_m=(260.0, 180.0), seed=3)
    write_world(d / "w1.tif", size_m=(260.0, 180.0), seed=3, epoch=1)
    return build_map(files.ortho, files.path, d / "map"), d / "w1.tif"


def _cfg(**kw: object) -> SimConfig:
    base: dict[str, object] = {
        "trajectory": TrajectoryConfig(duration_s=12.0),
        "imu_preset": "none",
        "condition": None,
        "sensor_effects": False,
    }
    base.update(kw)
    return SimConfig(**base)  # type: ignore[arg-type]


def test_flight_is_valid_and_frames_are_the_true_views(
    world_map: tuple[Path, Path], tmp_path: Path
) -> None:
    map_dir, _ = world_map
    out = simulate_flight(map_dir, tmp_path / "f", _cfg())
    fl = Flight.open(out)  # strict validation passes
    gt = fl.read_ground_truth()
    assert gt is not None and fl.has_camera
    assert fl.imu_info.rate_hz == 200.0 and fl.camera_info is not None
    imu = fl.read_imu()
    assert np.all(np.diff(imu.t_ns) == 5_000_000)
    frames = list(fl.frames())
    assert np.all(np.diff([f.t_ns for f in frames]) == 100_000_000)
    # Take-off done: the flight starts hovering at the map's altitude.
    assert np.allclose(gt.velocity_world_mps[0], 0.0, atol=1e-6)
    refmap = ReferenceMap.open(map_dir)
    try:
        assert gt.world_t_body[0, 2] == pytest.approx(refmap.altitude_m, abs=0.6)
        # Every frame is the nadir view at the true pose (gimballed camera, yaw with body).
        renderer = Renderer(refmap.ortho, refmap.camera, refmap.altitude_m)
        idx = np.searchsorted(gt.t_ns, [f.t_ns for f in frames])
        for f, i in list(zip(frames, idx, strict=True))[::25]:
            q = gt.world_quat_wxyz_body[i]
            yaw = np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
            p = gt.world_t_body[i]
            expect = renderer.render((p[0], p[1], yaw), altitude_m=float(p[2]))
            diff = np.abs(expect.astype(int) - f.image_gray_u8.astype(int))  # type: ignore[union-attr]
            # yaw from the quaternion differs from the flatness heading by ~roll*pitch
            assert np.median(diff) <= 2
        # Inside the reference grid: lateral offsets stay within +-5 m.
        path = refmap.manifest["path"]["world_xy"]
        from geonav.geo.path import PathPolyline

        _, lateral = PathPolyline.from_world_xy(np.asarray(path)).project(gt.world_t_body[:, :2])
        assert np.abs(lateral).max() < 5.0
    finally:
        refmap.close()
    baro = fl.read_altitude()
    assert baro is not None
    z = np.interp(baro.t_ns, gt.t_ns, gt.world_t_body[:, 2])
    assert np.std(baro.altitude_m - z) == pytest.approx(0.3, rel=0.35)
    info = fl.altitude_info  # the drift it simulates, declared for the graph's offset state
    assert info is not None and info.noise_m == 0.3
    assert info.random_walk_m_per_sqrt_s == SimConfig().baro_drift_m_per_sqrt_s > 0
    assert 0 < info.offset_sigma_m < 0.01


def test_written_imu_is_the_simulated_imu_to_the_bit(
    world_map: tuple[Path, Path], tmp_path: Path
) -> None:
    map_dir, _ = world_map
    cfg = _cfg(imu_preset="adis16448", seed=5)
    out = simulate_flight(map_dir, tmp_path / "f", cfg)
    refmap = ReferenceMap.open(map_dir)
    try:
        from dataclasses import replace

        from geonav.geo.path import PathPolyline

        path = PathPolyline.from_world_xy(np.asarray(refmap.manifest["path"]["world_xy"]))
        tcfg = replace(cfg.trajectory, altitude_m=refmap.altitude_m, seed=5)
        traj = Trajectory.along(path, tcfg)
    finally:
        refmap.close()
    ref = simulate_imu(traj, 200.0, IMU_PRESETS["adis16448"], seed=5)
    imu = Flight.open(out).read_imu()
    assert np.array_equal(imu.t_ns, ref.t_ns)
    assert np.array_equal(imu.gyro_radps, ref.gyro_radps)
    assert np.array_equal(imu.accel_mps2, ref.accel_mps2)
    gt = Flight.open(out).read_ground_truth()
    assert gt is not None and np.array_equal(gt.bias_gyro_radps, ref.bias_gyro_radps)
    R = traj.world_R_body(ref.t_ns / 1e9)
    assert np.array_equal(gt.world_quat_wxyz_body, quat_wxyz_from_R(R))


def test_quaternion_conversion_round_trips() -> None:
    import gtsam

    rng = np.random.default_rng(0)
    for _ in range(20):
        R = gtsam.Rot3.Expmap(rng.normal(size=3) * 1.5)
        q = quat_wxyz_from_R(R.matrix()[None])[0]
        back = gtsam.Rot3.Quaternion(*q)
        assert back.equals(R, 1e-12)


def test_conditions_and_another_date_change_the_views(
    world_map: tuple[Path, Path], tmp_path: Path
) -> None:
    map_dir, other = world_map
    plain = Flight.open(simulate_flight(map_dir, tmp_path / "a", _cfg()))
    lit = Flight.open(simulate_flight(map_dir, tmp_path / "b", _cfg(condition="sunset")))
    dated = Flight.open(simulate_flight(map_dir, tmp_path / "c", _cfg(), live_ortho=other))
    a, b, c = (next(iter(f.frames())).image_gray_u8 for f in (plain, lit, dated))
    assert a is not None and b is not None and c is not None
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 5
    assert not np.array_equal(a, c)
    with Orthophoto.open(other) as o:
        assert o.has_height


def test_cli_sim_flight_and_bad_input(world_map: tuple[Path, Path], tmp_path: Path) -> None:
    map_dir, _ = world_map
    ok = subprocess.run(
        [
            sys.executable,
            "-m",
            "replay.cli",
            "sim",
            "flight",
            "--map",
            str(map_dir),
            "--out",
            str(tmp_path / "f"),
            "--imu-noise",
            "none",
            "--duration",
            "8",
            "--condition",
            "morning",
            "--altitude-wobble",
            "2.5",
            "-q",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert ok.returncode == 0, ok.stderr
    flight = Flight.open(tmp_path / "f")
    assert flight.has_ground_truth
    assert flight.meta.source["trajectory"]["altitude_wobble_m"] == 2.5
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "replay.cli",
            "sim",
            "flight",
            "--map",
            str(tmp_path / "nomap"),
            "--out",
            str(tmp_path / "g"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert bad.returncode == 2 and "nomap" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "g").exists()
    short = subprocess.run(
        [
            sys.executable,
            "-m",
            "replay.cli",
            "sim",
            "flight",
            "--map",
            str(map_dir),
            "--out",
            str(tmp_path / "h"),
            "--duration",
            "1",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert short.returncode == 2 and "duration_s" in short.stderr
    assert len(short.stderr.strip().splitlines()) == 1


def test_cli_hand_held_start_mount_and_biases_are_what_the_flight_holds(
    world_map: tuple[Path, Path], tmp_path: Path
) -> None:
    # --hand-held 4 --imu-mount x-up --gyro-bias 0.05 --accel-bias 0.2: the IMU file is the
    # hand-held motion's exact IMU (replay.sim.handheld) read by an x-up IMU, T_BS says
    # so, and the truth holds the motion and the biases in the IMU's frame.
    from dataclasses import replace

    from geonav.geo.path import PathPolyline
    from replay.sim.handheld import HandHeldStart, imu_rotation
    from replay.sim.imu import in_imu_frame

    map_dir, _ = world_map
    args = ["--hand-held", "4", "--imu-mount", "x-up", "--gyro-bias", "0.05"]
    args += ["--accel-bias", "0.2", "--duration", "12", "--seed", "3", "--no-sensor-effects"]
    cmd = [sys.executable, "-m", "replay.cli", "sim", "flight", "--map", str(map_dir)]
    run = subprocess.run(
        [*cmd, "--out", str(tmp_path / "f"), *args, "-q"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    flight = Flight.open(tmp_path / "f")
    np.testing.assert_allclose(flight.imu_info.body_T_imu[:3, :3], imu_rotation("x-up"))
    refmap = ReferenceMap.open(map_dir)
    try:
        path = PathPolyline.from_world_xy(np.asarray(refmap.manifest["path"]["world_xy"]))
        tcfg = replace(TrajectoryConfig(duration_s=12.0), altitude_m=refmap.altitude_m, seed=3)
        tcfg = replace(tcfg, heading_deg=refmap.grid.config.heading_deg)
        motion = HandHeldStart(Trajectory.along(path, tcfg), 4.0, seed=5)
    finally:
        refmap.close()
    spec = replace(IMU_PRESETS["adis16448"], gyro_bias_init_radps=0.05, accel_bias_init_mps2=0.2)
    ref = in_imu_frame(simulate_imu(motion, 200.0, spec, seed=3), imu_rotation("x-up"))
    imu = flight.read_imu()
    assert np.array_equal(imu.t_ns, ref.t_ns) and np.array_equal(imu.accel_mps2, ref.accel_mps2)
    gt = flight.read_ground_truth()
    assert gt is not None and np.array_equal(gt.bias_gyro_radps, ref.bias_gyro_radps)
    assert np.abs(gt.velocity_world_mps[gt.t_ns < 1_000_000_000]).max() > 0.01  # held: moving
    assert flight.meta.source["hand_held_s"] == 4.0 and flight.meta.source["imu_mount"] == "x-up"
    bad = subprocess.run(
        [*cmd, "--out", str(tmp_path / "g"), "--imu-mount", "sideways"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert bad.returncode == 2 and "IMU mount" in bad.stderr and "Traceback" not in bad.stderr


def test_a_camera_that_sees_past_the_orthophoto_is_refused(
    world_map: tuple[Path, Path], tmp_path: Path
) -> None:
    # 160 deg across: 450 m of ground at 40 m, wider than the 260 m world. The map's own
    # views stay on it, so only the live camera's view can leave it.
    from geonav.errors import InputError
    from geonav.imaging.live_camera import LiveCamera

    map_dir, _ = world_map
    wide = LiveCamera(640, 360, (56.4, 56.4, 319.5, 179.5))
    with pytest.raises(InputError, match=r"leaves the orthophoto at t = 0\.0 s.*640x360"):
        simulate_flight(map_dir, tmp_path / "f", _cfg(), camera=wide)
    assert not (tmp_path / "f").exists()
    # The same lens narrowed to 60 deg stays on it.
    narrow = LiveCamera(640, 360, (554.3, 554.3, 319.5, 179.5))
    out = simulate_flight(map_dir, tmp_path / "g", _cfg(), camera=narrow)
    assert Flight.open(out).camera_info is not None
