"""`geonav nav --fixes`: a simulated flight folder + fixes -> the run folder, library and CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replay.flight.format import AltitudeInfo, FlightMeta, FlightWriter, ImuInfo
from replay.flight.tum import read_tum
from replay.runs.nav_fixes import nav_fixes
from replay.sim.flight import quat_wxyz_from_R
from tests.conftest import geonav
from tests.replay.runs.contract import METRIC_KEYS

T0 = 1_403_636_579_758_555_392  # a EuRoC-like epoch [ns]
FIX_SIGMA_M = 1.0
IMU_R_BODY = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # upside down


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, float]:
    """45 s along an L path, the IMU mounted upside down (T_BS), barometer, ground truth;
    fixes at 10 Hz (sigma 1 m) written as FIXES.csv with a yaw column left empty."""
    from geonav.geo.path import PathPolyline
    from replay.sim.imu import IMU_PRESETS, simulate_imu
    from replay.sim.trajectory import Trajectory, TrajectoryConfig

    root = tmp_path_factory.mktemp("nav")
    traj = Trajectory.along(
        PathPolyline.from_world_xy([[0.0, 0.0], [120.0, 0.0], [120.0, 80.0]]),
        TrajectoryConfig(duration_s=45.0),
    )
    spec = IMU_PRESETS["adis16448"]
    imu = simulate_imu(traj, 200.0, spec, seed=2)
    t_s = imu.t_ns * 1e-9
    body_T_imu = np.eye(4)
    body_T_imu[:3, :3] = IMU_R_BODY.T
    info = ImuInfo(
        rate_hz=200.0,
        gyroscope_noise_density=spec.gyroscope_noise_density,
        gyroscope_random_walk=spec.gyroscope_random_walk,
        accelerometer_noise_density=spec.accelerometer_noise_density,
        accelerometer_random_walk=spec.accelerometer_random_walk,
        body_T_imu=body_T_imu,
    )
    rng = np.random.default_rng(5)
    baro_t = imu.t_ns[::8]
    baro = traj.world_t_body(baro_t * 1e-9)[:, 2] + rng.normal(0, 0.3, len(baro_t))
    with FlightWriter(
        root / "flight",
        imu=info,
        meta=FlightMeta(altitude_source="baro0"),
        altitude=AltitudeInfo(noise_m=0.3),
        ground_truth=True,
    ) as w:
        w.append_imu(T0 + imu.t_ns, imu.gyro_radps @ IMU_R_BODY.T, imu.accel_mps2 @ IMU_R_BODY.T)
        w.append_altitude(T0 + baro_t, baro)
        w.append_ground_truth(
            T0 + imu.t_ns,
            traj.world_t_body(t_s),
            quat_wxyz_from_R(traj.world_R_body(t_s)),
            traj.velocity_world(t_s),
            imu.bias_gyro_radps,
            imu.bias_accel_mps2,
        )
    t_fix = np.arange(0, int(traj.t1_s * 1e9), 100_000_000, dtype=np.int64)
    xy = traj.world_t_body(t_fix * 1e-9)[:, :2] + rng.normal(0, FIX_SIGMA_M, (len(t_fix), 2))
    lines = ["t_ns,x_m,y_m,std_x_m,std_y_m,yaw_rad,std_yaw_rad"]
    lines += [
        f"{T0 + t},{x!r},{y!r},1.0,1.0,," for t, (x, y) in zip(t_fix, xy.tolist(), strict=True)
    ]
    fixes = root / "fixes.csv"
    fixes.write_text("\n".join(lines) + "\n")
    return root / "flight", fixes, float(np.sqrt(2.0) * FIX_SIGMA_M)


def test_nav_fixes_writes_the_run_folder(flight: tuple[Path, Path, float], tmp_path: Path) -> None:
    flight_dir, fixes, fix_rms = flight
    run = nav_fixes(flight_dir, fixes, tmp_path / "run", mode="online")
    t, pos, quat = read_tum(run / "trajectory.tum")
    frames = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    assert len(frames) == len(t) > 400
    assert frames[10]["t_ns"] == t[10] and np.allclose(frames[10]["world_t_body"], pos[10])
    assert np.allclose(frames[10]["world_quat_wxyz_body"], quat[10])
    assert {"cov_enu_m2", "yaw_sigma_rad", "fix_accepted", "velocity_world_mps"} <= set(frames[0])
    m = json.loads((run / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in m, key
    assert m["frames"] == m["frames_with_pose"] == len(frames)
    # The IMU is mounted upside down (T_BS): the fused estimate still beats the fixes.
    assert m["rmse_horizontal_m"] < 0.5 * fix_rms
    assert m["localizer_rmse_horizontal_m"] == pytest.approx(fix_rms, rel=0.15)
    assert 0.8 < m["nees_mean"] < 3.5
    assert m["rmse_yaw_deg"] < 5.0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["mode"] == "online" and cfg["heading_init"]["method"] == "imu_motion"
    assert cfg["heading_init"]["consistent"] and cfg["heading_init"]["tries"] >= 1


@pytest.mark.parametrize("mode", ["online", "offline"])
def test_a_solver_failure_is_recorded_and_every_keyframe_keeps_a_pose(
    flight: tuple[Path, Path, float],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    mode: str,
) -> None:
    # The online update of keyframe 200 gets a factor on a key with no value, once: GTSAM
    # raises, the smoother restarts from keyframe 199 and the run goes on; frames.jsonl
    # and metrics.json say where and why. Offline smoothing takes the whole kept graph.
    import gtsam
    from gtsam.symbol_shorthand import Q, X

    from factors.backend import FixedLagBackend

    flight_dir, fixes, fix_rms = flight
    add, armed = FixedLagBackend.add, [True]

    def broken_add(self: FixedLagBackend, graph: Any, values: Any, stamps: Any) -> None:
        if armed and X(200) in stamps and values.exists(X(200)):
            armed.clear()
            graph = gtsam.NonlinearFactorGraph(graph)
            noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
            graph.add(gtsam.PriorFactorVector(Q(3), np.zeros(2), noise))
        add(self, graph, values, stamps)

    monkeypatch.setattr(FixedLagBackend, "add", broken_add)
    run = nav_fixes(flight_dir, fixes, tmp_path / "run", mode=mode)
    assert not armed
    frames = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    m = json.loads((run / "metrics.json").read_text())
    assert m["frames"] == m["frames_with_pose"] == len(frames)
    assert [f["recovery"] for f in frames if f["recovery"]] == ["restarted from x199"]
    assert frames[200]["recovery"] == "restarted from x199"
    (rec,) = m["recoveries"]
    assert rec["keyframe"] == 200 and rec["t_ns"] == frames[200]["t_ns"] and rec["key"] == "q3"
    assert "does not exist" in rec["cause"]
    assert m["rmse_horizontal_m"] < 0.5 * fix_rms and 0.5 < m["nees_mean"] < 3.5


def test_cli_nav_offline_halves_the_fixes_error(
    flight: tuple[Path, Path, float], tmp_path: Path
) -> None:
    flight_dir, fixes, fix_rms = flight
    res = geonav(
        "nav",
        "--flight",
        flight_dir,
        "--fixes",
        fixes,
        "--out",
        tmp_path / "r",
        "--mode",
        "offline",
        "-q",
    )
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()) == tmp_path / "r"
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert m["mode"] == "offline" and m["rmse_horizontal_m"] < 0.5 * fix_rms


def test_cli_bad_input_is_one_line_and_exit_2(
    flight: tuple[Path, Path, float], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from replay.cli.main import main

    flight_dir = flight[0]
    bad = tmp_path / "bad.csv"
    bad.write_text("t_ns,x_m,y_m\n1,2,3\n")
    assert main(["nav", "--flight", str(flight_dir), "--fixes", str(bad), "--out", "r2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(bad) in err and "std_x_m" in err
    late = tmp_path / "late.csv"
    late.write_text("t_ns,x_m,y_m,std_x_m,std_y_m\n5,0,0,1,1\n")  # before the flight
    assert main(["nav", "--flight", str(flight_dir), "--fixes", str(late), "--out", "r3"]) == 2
    assert "time span" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["nav", "--flight", str(flight_dir), "--out", str(tmp_path / "r4")])
    assert info.value.code == 2 and "--fixes" in capsys.readouterr().err
