"""`geonav nav --map` end to end on a small procedural world: accuracy, faults, outputs.

One map (PCA codes, calibrated) and one 60 s flight with a realistic IMU (ADIS16448);
every assertion is against the simulator's ground truth.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import subprocess
import sys
from collections import Counter
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import pytest
import rasterio
from rasterio.transform import Affine

from geonav.evaluate import truth_at
from geonav.geo.ortho import Orthophoto, height_layer_path
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.imaging.live_camera import ReferenceWarp
from geonav.localize.localizer import Localizer
from geonav.map_train import train_map
from geonav.nav.nav_frame import NavFrame
from geonav.nav.navigator import Navigator
from geonav.nav.navigator_config import NavigatorConfig, StartPose
from geonav.records import CameraFrame
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from geonav.world.build import write_world
from replay.flight.events import flight_events
from replay.flight.format import live_camera
from replay.flight.reader import Flight
from replay.flight.tum import read_tum
from replay.runs.cross_date_fit import wrong_map_scores
from replay.runs.faults import Faults
from replay.runs.nav import nav_flight
from replay.runs.nav_fixes import fuse_config_for
from replay.runs.report import read_nav_frames
from replay.sim.flight import SimConfig, simulate_flight
from replay.sim.trajectory import TrajectoryConfig
from replay.viz import rerun_paths as P
from tests.replay.runs.contract import METRIC_KEYS

logger = logging.getLogger(__name__)

GEONAV = [sys.executable, "-m", "replay.cli"]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("navworld")
    files = write_world(d / "w.tif", size_m=(300.0, 200.0), seed=5)
    with Orthophoto.open(files.ortho) as o:
        line = PathPolyline.from_waypoints(read_waypoints(files.path), o.world)
        length = min(130.0, line.length_m)
        crs_xy = o.world.crs_from_world(line.point_at(np.linspace(0.0, length, 27)))
    short = d / "path.csv"
    short.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in crs_xy.tolist()))
    m = build_map(files.ortho, short, d / "map", grid_config=GridConfig(0.5, 5.0))
    # the raw-pixel PCA of the figures measured on this world (docs/results.md section 9)
    train_map(m, encoder_kind="pca", input_norm="unit", calibration_views=150)
    cfg = SimConfig(
        trajectory=TrajectoryConfig(
            cruise_speed_mps=2.0, start_station_m=6.0, end_station_m=length - 6.0
        ),
        imu_preset="adis16448",
        condition="noon",
        seed=4,
    )
    flight = simulate_flight(m, d / "flight", cfg)
    return m, flight


def _geonav(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*GEONAV, *map(str, args)], capture_output=True, text=True)


def _errors(frames: list[NavFrame], flight: Path) -> tuple[np.ndarray, np.ndarray]:
    gt = Flight.open(flight).read_ground_truth()
    assert gt is not None
    have = [f for f in frames if f.world_T_body is not None]
    tr = truth_at(gt, np.array([f.t_ns for f in have]))
    xy = np.array([f.world_T_body[:2, 3] for f in have])  # type: ignore[index]
    return np.hypot(*(xy - tr.world_xy).T), tr.valid


def test_nav_runs_record_what_the_truth_says_online_and_offline(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    m, flight = world
    online, offline = tmp_path / "online", tmp_path / "offline"
    nav_flight(m, flight, online, rrd=online / "replay.rrd", offline_out=offline)
    n_cam = len(Flight.open(flight).camera_t_ns)
    on = json.loads((online / "metrics.json").read_text())
    off = json.loads((offline / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in on and key in off, key
    # A pose for every frame, from the first.
    assert on["frames"] == on["frames_with_pose"] == n_cam
    # The errors against the truth, recomputed here from the TUM file.
    t, p, _ = read_tum(online / "trajectory.tum")
    gt = Flight.open(flight).read_ground_truth()
    assert gt is not None and len(t) == n_cam
    e = np.hypot(*(p[:, :2] - truth_at(gt, t).world_xy).T)
    assert math.isclose(float(np.sqrt(np.mean(e**2))), on["rmse_horizontal_m"], rel_tol=1e-6)
    assert on["rmse_horizontal_m"] < 0.6 and on["rmse_yaw_deg"] < 1.0
    logger.info(
        "online %.3f m (NEES %.2f), offline %.3f m (NEES %.2f), fixes %.3f m",
        on["rmse_horizontal_m"],
        on["nees_mean"],
        off["rmse_horizontal_m"],
        off["nees_mean"],
        on["localizer_rmse_horizontal_m"],
    )
    # The PCA fixes of this small world are biased for metres at a time (their errors
    # stay correlated), and its covariance is overconfident. Measured 2026-12-24 with
    # the visual odometry: 0.269 m online (NEES 6.5), 0.304 m offline (NEES 15.3),
    # against used fixes of 0.289 m; without it 0.342 m (NEES 3.4) and 0.358 m (NEES
    # 13.1). The odometry holds the track rigid between fixes, so the fixes' shared
    # bias, which the map's fix model does not know, weighs on a tighter covariance.
    # Smoothing a bias that the fixes share does not remove it, so offline is not better
    # here. The bounds below guard those figures; they do not claim consistency.
    assert on["rmse_horizontal_m"] < 0.32 and off["rmse_horizontal_m"] < 0.36
    assert on["rmse_horizontal_m"] < on["localizer_rmse_horizontal_m"]
    assert off["rmse_horizontal_m"] < 1.2 * on["rmse_horizontal_m"]
    assert on["nees_mean"] < 8.0 and off["nees_mean"] < 20.0
    assert on["localizer_success_rate"] > 0.8
    # NEES as reported is the NEES of the frames' own covariances.
    fr = read_nav_frames(online / "frames.jsonl")
    d = np.array([f.world_T_body[:2, 3] for f in fr]) - truth_at(gt, t).world_xy  # type: ignore[index]
    cov = np.array([f.cov_enu_m2[:2, :2] for f in fr])  # type: ignore[index]
    nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov), d)
    assert math.isclose(float(nees.mean()), on["nees_mean"], rel_tol=1e-6)
    # Consecutive frames' NEES are far from independent: the band for the flight's
    # effective number of frames is wider than the one for all of them.
    lo, hi = on["nees_band_95"]
    lo_eff, hi_eff = on["nees_band_95_effective"]
    assert 1 <= on["nees_n_effective"] < on["frames_with_pose"] / 3
    assert lo_eff < lo < 2 < hi < hi_eff
    assert on["nees_in_band_effective"] == bool(lo_eff <= on["nees_mean"] <= hi_eff)
    assert np.isfinite(on["nees_yaw_mean"]) and on["nees_yaw_mean"] > 0
    # GeoJSON: the map is in UTM, so WGS84 lon/lat, one vertex per pose.
    gj = json.loads((online / "track.geojson").read_text())
    line = gj["features"][0]["geometry"]
    assert line["type"] == "LineString" and len(line["coordinates"]) == n_cam
    lon, lat = np.array(line["coordinates"]).T
    assert np.all((-180 < lon) & (lon < 180) & (-90 < lat) & (lat < 90))
    # frames.jsonl: one record per frame, read back.
    frames = read_nav_frames(online / "frames.jsonl")
    assert [f.frame_index for f in frames] == list(range(n_cam))
    assert sum(f.fix_used for f in frames) == on["fixes_used"]
    assert on["fixes_at_rest"] == 0  # every fix is used by default, hovering or not
    # geonav eval recomputes the same metrics from the run folder.
    (online / "metrics.json").unlink()
    r = _geonav("eval", online, "-q")
    assert r.returncode == 0, r.stderr
    again = json.loads((online / "metrics.json").read_text())
    assert again["rmse_horizontal_m"] == pytest.approx(on["rmse_horizontal_m"], rel=1e-9)
    assert "Navigation report" in (online / "report.md").read_text()


def test_streamed_events_with_late_frames_give_the_logged_flights_trajectory(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    # The core fed event by event as a vehicle delivers them: IMU and altitude on time,
    # each camera frame 50-150 ms late (in order), so that it arrives after the IMU
    # samples that follow it. Same trajectory as the logged flight's run, to 1e-6 m.
    m, flight_dir = world
    n = 120
    run = tmp_path / "logged"
    nav_flight(m, flight_dir, run, max_frames=n)
    t_ref, p_ref, _ = read_tum(run / "trajectory.tum")
    flight = Flight.open(flight_dir)
    refmap = ReferenceMap.open(m)
    cfg = NavigatorConfig()
    cfg = replace(cfg, fuse=fuse_config_for(cfg.fuse, flight))
    altitude = flight.read_altitude()
    nav = Navigator(
        refmap,
        flight.imu_noise(),
        cfg,
        flight.imu_info.body_T_imu,
        altitude=altitude is not None and len(altitude.t_ns) > 0,
        localizer=Localizer(refmap, config=cfg.localizer, threads=2),
    )
    rng = np.random.default_rng(3)
    arrivals: list[tuple[int, int, object]] = []
    last = 0
    for k, e in enumerate(flight_events(flight, n_frames=n)):
        t = e.t_ns
        if isinstance(e, CameraFrame):
            t = last = max(last, e.t_ns + int(rng.uniform(50e6, 150e6)))
        arrivals.append((t, k, e))
    arrivals.sort(key=lambda a: (a[0], a[1]))
    late = [a for a in arrivals if isinstance(a[2], CameraFrame)]
    assert all(a[0] - a[2].t_ns >= 50_000_000 for a in late)  # type: ignore[attr-defined]
    frames = []
    for _, _, e in arrivals:
        frames += nav.feed(e)  # type: ignore[arg-type]
    frames += nav.finish()
    refmap.close()
    have = sorted((f for f in frames if f.world_T_body is not None), key=lambda f: f.t_ns)
    assert len(have) == len(t_ref) == n
    assert [f.t_ns for f in have] == t_ref.tolist()
    xyz = np.array([f.world_T_body[:3, 3] for f in have])  # type: ignore[index]
    assert np.abs(xyz - p_ref).max() < 1e-6


def _heading_errors(frames: list[NavFrame], flight: Path, root: Path) -> np.ndarray:
    """Each frame's fix heading minus the truth and its altitude term k (z_ref - z) [rad]."""
    gt = Flight.open(flight).read_ground_truth()
    assert gt is not None
    cal = json.loads((root / "manifest.json").read_text())["calibration"]
    k, h0 = cal["yaw_per_altitude_rad_per_m"], json.loads((root / "manifest.json").read_text())
    h0 = h0["camera"]["altitude_m"]
    t = np.array([f.t_ns for f in frames])
    tr = truth_at(gt, t)
    z = np.interp(t, gt.t_ns, gt.world_t_body[:, 2])
    e = np.full(len(frames), np.nan)
    for i, f in enumerate(frames):
        if f.fix is not None and f.fix.accepted and math.isfinite(f.fix.yaw_rad):
            dz = f.fix.scale * h0 - z[i]
            e[i] = math.remainder(f.fix.yaw_rad - tr.yaw[i] - k * dz, 2 * math.pi)
    return e


def test_the_heading_dither_does_not_add_to_the_heading_error(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    """Each frame's de-rotation is dithered by about `heading_dither_deg`, and the fix's
    heading includes the turn it was given: its errors do not grow by the dither."""
    m, flight = world
    dither = NavigatorConfig().heading_dither_deg
    runs = {}
    for d in (0.0, dither):
        run = tmp_path / f"dither_{d:g}"
        nav_flight(m, flight, run, config=NavigatorConfig(heading_dither_deg=d))
        runs[d] = read_nav_frames(run / "frames.jsonl")
    offsets = []
    for a, b in zip(runs[0.0], runs[dither], strict=True):
        if a.fix is not None and b.fix is not None and a.search == b.search == "prediction":
            offsets.append(b.fix.yaw_offset_rad - a.fix.yaw_offset_rad)
    assert len(offsets) > 100
    assert 0.7 * dither < math.degrees(float(np.std(offsets))) < 1.3 * dither
    rms = {
        d: math.degrees(float(np.sqrt(np.nanmean(_heading_errors(fr, flight, m) ** 2))))
        for d, fr in runs.items()
    }
    # Not subtracted, the errors would be sqrt(rms^2 + dither^2): 0.47 deg here. Measured
    # 0.364 and 0.397 deg (the dither's share in quadrature 0.16 deg; 0.3 deg dithered).
    assert rms[dither] < math.hypot(rms[0.0], 0.7 * dither), rms


def test_the_rrd_holds_the_static_map_and_one_row_per_frame_of_each_stream(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    from rerun.chunk import RrdReader

    m, flight = world
    run = tmp_path / "run"
    nav_flight(m, flight, run, rrd=run / "replay.rrd", max_frames=120)
    rows: Counter[str] = Counter()
    static: set[str] = set()
    for chunk in RrdReader(run / "replay.rrd").stream():
        path = chunk.entity_path.lstrip("/")
        (static.add(path) if chunk.is_static else rows.update({path: chunk.num_rows}))
    for path in (P.ORTHO, P.GRID, P.PATH, P.TRUTH):
        assert path in static, path
    for path in (P.FUSED_POSE, P.FUSED_COV, P.FIX_CURRENT, P.FIX_ELLIPSE):
        assert rows[path] == 120, (path, rows[path])
    assert rows[P.FIXES_ACCEPTED] + rows[P.FIXES_REJECTED] == 120
    for path in (P.LIVE_IMAGE, P.REFERENCE_IMAGE, P.HEATMAP_WEIGHTS):
        assert 0 < rows[path] <= 120 // 5 + 1, (path, rows[path])  # 2 Hz of a 10 Hz camera
    assert rows[P.timing_path("nav_total")] == 120
    assert rows[P.IMU_GYRO] > 0


def test_a_30_s_blackout_is_bridged_and_recovered(world: tuple[Path, Path], tmp_path: Path) -> None:
    m, flight = world
    r = _geonav(
        "nav", "--map", m, "--flight", flight, "--out", tmp_path / "b", "--blackout", "15,30",
        "-q",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    met = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert met["frames_with_pose"] == met["frames"]
    b = met["faults"]["blackout"]
    assert b["frames"] == 300  # 30 s of a 10 Hz camera
    assert b["frames_to_first_fix"] is not None and b["frames_to_first_fix"] < 20
    assert b["frames_to_recover"] is not None and b["frames_to_recover"] < 60
    frames = read_nav_frames(tmp_path / "b" / "frames.jsonl")
    e, _ = _errors(frames, flight)
    dark = np.array([f.image == "blackout" for f in frames])
    # The IMU alone drifts in the dark, and the covariance says so (3-sigma ellipse).
    sig = np.array([math.sqrt(max(np.linalg.eigvalsh(f.cov_enu_m2[:2, :2]))) for f in frames])  # type: ignore[index]
    assert np.mean(e[dark] <= 3 * sig[dark]) > 0.9
    # metrics.json's NEES of the dark frames, against the frames' own errors.
    gt = Flight.open(flight).read_ground_truth()
    assert gt is not None
    black = [f for f in frames if f.image == "blackout"]
    xy = np.array([f.world_T_body[:2, 3] for f in black])  # type: ignore[index]
    d = xy - truth_at(gt, np.array([f.t_ns for f in black])).world_xy
    covs = [f.cov_enu_m2[:2, :2] for f in black]  # type: ignore[index]
    z = np.array([float(v @ np.linalg.solve(c, v)) for v, c in zip(d, covs, strict=True)])
    assert b["nees_mean"] == pytest.approx(np.mean(z))
    assert b["coverage_3sigma"] == pytest.approx(np.mean(z <= 9.0))  # inside 3 sigma
    # The search widened with the prediction's sigma after the blackout.
    after = [f for f in frames[int(np.flatnonzero(dark)[-1]) + 1 :]][:5]
    assert after[0].search == "coarse" and after[0].search_half_m > 4.0
    assert "blackout" in (tmp_path / "b" / "report.md").read_text()


def test_wrong_fixes_and_an_offset_start_are_rejected(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    m, flight = world
    r = _geonav(
        "nav", "--map", m, "--flight", flight, "--out", tmp_path / "w", "--wrong-fixes", "0.2",
        "--start-offset", "15", "-q",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    met = json.loads((tmp_path / "w" / "metrics.json").read_text())
    w = met["faults"]["wrong_fixes"]
    assert 0.12 * met["frames"] < w["injected"] < 0.28 * met["frames"]
    # The localizer refuses most of them itself (their peaks do not beat the map's
    # null), and the graph the rest.
    assert w["localizer_ok"] <= 0.5 * w["injected"], w
    assert w["used"] == 0
    assert met["frames_with_pose"] == met["frames"]
    # 1.36 m measured: at the final hover true fixes are gated for 4 s while the IMU
    # drifts 8 m (docs/results.md, 9.4); it was under 0.6 m before the integrity checks.
    assert met["rmse_horizontal_m"] < 1.5
    s = met["faults"]["start"]
    assert s["frames_to_first_fix"] is not None and s["frames_to_first_fix"] < 10


def test_tolerant_flight_with_unreadable_images_falls_back_to_the_imu(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    m, flight = world
    bad = tmp_path / "flight"
    shutil.copytree(flight, bad)
    images = sorted((bad / "mav0" / "cam0" / "data").iterdir(), key=lambda p: int(p.stem))
    for img in images[50:60]:
        img.write_bytes(b"not a png")
    r = _geonav("nav", "--map", m, "--flight", bad, "--out", tmp_path / "strict", "-q",
                "--max-frames", "80")  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "readable" in r.stderr and not (tmp_path / "strict").exists()
    r = _geonav("nav", "--map", m, "--flight", bad, "--out", tmp_path / "tol", "-q", "--tolerant",
                "--max-frames", "80")  # fmt: skip
    assert r.returncode == 0, r.stderr
    met = json.loads((tmp_path / "tol" / "metrics.json").read_text())
    assert met["frames_without_image"] == 10 and met["frames_with_pose"] == 80


def test_map_calibrate_recalibrates_and_refuses_bad_input(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    m, flight = world
    root = tmp_path / "map"
    shutil.copytree(m, root)
    r = _geonav("map", "calibrate", root, "--views", "40", "--altitude-spread", "0.3", "-q")
    assert r.returncode == 0, r.stderr
    assert "covariance scale" in r.stdout
    cal = json.loads((root / "manifest.json").read_text())["calibration"]
    v, ell = cal["view_fraction"], cal["view_length_m"]
    view = f"view part {v:.2f} over {ell:.2f} m" if v > 0 else "view part none"
    assert view in r.stdout, r.stdout
    assert cal["views"] == 40 and cal["altitude_spread_m"] == 0.3
    assert cal["sequence_views"] == 120 and 0 < cal["cov_scale"] < 1
    for args, what in (
        ((flight,), "manifest.json"),
        ((root, "--views", "0"), "at least 1"),
        ((root, "--altitude-spread", "-1"), ">= 0"),
        ((root, "--altitude-spread", "100"), "altitude spread"),
    ):
        r = _geonav("map", "calibrate", *args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and what in lines[0], (args, r.stderr)


def test_bad_input_is_one_line_and_exit_2(world: tuple[Path, Path], tmp_path: Path) -> None:
    m, flight = world
    cases = [
        (["--map", tmp_path / "nope", "--flight", flight], "nope"),
        (["--map", m, "--flight", tmp_path / "nope"], "nope"),
        (["--map", m, "--flight", flight, "--blackout", "x"], "START_S"),
        (["--map", m, "--flight", flight, "--wrong-fixes", "1.5"], "fraction"),
        (["--fixes", tmp_path / "f.csv", "--flight", flight, "--rrd"], "--rrd"),
    ]
    (tmp_path / "f.csv").write_text("t_ns,x_m,y_m,std_x_m,std_y_m\n1,0,0,1,1\n")
    for args, word in cases:
        r = _geonav("nav", *args, "--out", tmp_path / "run", "-q")
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and word in r.stderr, (args, r.stderr)
        assert not (tmp_path / "run").exists()


def _true_start(flight: Path) -> tuple[np.ndarray, float]:
    gt = Flight.open(flight).read_ground_truth()
    assert gt is not None
    tr = truth_at(gt, gt.t_ns[:1])
    return tr.world_xy[0], float(tr.yaw[0])


def test_over_the_wrong_map_it_coasts_on_the_imu_and_says_so(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    # The flight rendered from another place (another world's orthophoto under the same
    # path): with a start pose and heading the navigator flies on the IMU, takes none of
    # the localizer's fixes, says it is coasting or lost, and its covariance covers the
    # IMU's drift.
    m, _ = world
    other = write_world(tmp_path / "other.tif", size_m=(300.0, 200.0), seed=11)
    cfg = SimConfig(
        trajectory=TrajectoryConfig(cruise_speed_mps=2.0, start_station_m=6.0, end_station_m=40.0),
        imu_preset="adis16448",
        condition="noon",
        seed=4,
    )
    wrong = simulate_flight(m, tmp_path / "flight", cfg, live_ortho=other.ortho)
    xy, yaw = _true_start(wrong)
    # The start 2 m off (one sigma of its 2-D chi-square: NEES 1), so that the NEES below
    # measures what the navigator adds to it, not the luck of one draw: the visual
    # odometry keeps the start's error as it was (a draw 6.5 m off at that sigma, NEES
    # 10.7, stays so), where the IMU alone soon drifts past it.
    start = StartPose((float(xy[0] + 1.414), float(xy[1] - 1.414)), 2.0,
                      yaw + math.radians(2.0), math.radians(3.0))  # fmt: skip
    run = nav_flight(m, wrong, tmp_path / "run", start=start)
    met = json.loads((run / "metrics.json").read_text())
    frames = read_nav_frames(run / "frames.jsonl")
    assert met["frames_with_pose"] == met["frames"]
    seen = Counter(f.fix.status.value for f in frames if f.fix is not None)
    assert seen["low_peak"] >= 20  # their peaks do not beat the map's null ...
    assert met["fixes_used"] == 0  # ... and the graph takes none
    status = Counter(f.status for f in frames)
    assert set(status) <= {"coasting", "lost"}
    assert sum(met["status_time_s"].values()) == pytest.approx(
        (frames[-1].t_ns - frames[0].t_ns) * 1e-9 + 0.1, abs=0.05
    )
    _, hi = met["nees_band_95_effective"]
    assert met["nees_mean"] < hi, met["nees_mean"]
    assert met["coverage_3sigma"] > 0.9
    # The visual odometry holds the track near the start's 2 m error (measured 2.47 m RMS,
    # NEES 1.21); on the IMU alone it drifts to 30.8 m.
    assert met["rmse_horizontal_m"] < 5.0
    # What `geonav eval --pairs` fits the null margin across dates on: in units of the
    # map's null, the other world's views score below its 99.9% quantile, the map's own
    # above it by more than its spread (measured: at most -0.18; 1.22 for 95% of them).
    other_scores = wrong_map_scores(m, wrong, every=4)
    own_scores = wrong_map_scores(m, world[1], every=8)
    assert np.max(other_scores) < 0.0 and np.quantile(own_scores, 0.05) > 1.0


def _shifted_copy(ortho: Path, out: Path, dx_m: float, dy_m: float) -> Path:
    """The orthophoto (and its height layer) with its georeference moved by (dx, dy)."""
    for src_path in (ortho, height_layer_path(ortho)):
        dst = out if src_path == ortho else height_layer_path(out)
        with rasterio.open(src_path) as src:
            profile = src.profile
            t = src.transform
            profile["transform"] = Affine(t.a, t.b, t.c + dx_m, t.d, t.e, t.f + dy_m)
            with rasterio.open(dst, "w", **profile) as out_ds:
                out_ds.write(src.read())
    return out


def test_a_map_registered_off_the_world_reports_its_offset_in_the_covariance(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    # The ground 0.6 m east and 0.6 m south of where the map has it (an orthophoto's
    # georeferencing error): every fix errs by that offset, which no averaging along the
    # flight removes. In the map's frame the fused track claims centimetres; with the
    # map's registration error declared (0.6 m per axis, `map_bias_sigma_m`) the reported
    # covariance holds the offset, and the estimate is the same.
    m, _ = world
    ground = _shifted_copy(m.parent / "w.tif", tmp_path / "shifted.tif", 0.6, -0.6)
    cfg = SimConfig(
        trajectory=TrajectoryConfig(cruise_speed_mps=2.0, start_station_m=6.0, end_station_m=40.0),
        imu_preset="adis16448",
        condition="noon",
        seed=4,
    )
    flight = simulate_flight(m, tmp_path / "flight", cfg, live_ortho=ground)
    bias = NavigatorConfig(map_bias_sigma_m=0.6)
    runs = [nav_flight(m, flight, tmp_path / name, config=c)
            for name, c in (("map", NavigatorConfig()), ("world", bias))]  # fmt: skip
    plain, declared = (read_nav_frames(r / "frames.jsonl") for r in runs)
    gt = Flight.open(flight).read_ground_truth()
    assert gt is not None
    nees = []
    for frames in (plain, declared):
        have = [f for f in frames if f.status == "tracking"]
        assert len(have) > 50
        tr = truth_at(gt, np.array([f.t_ns for f in have]))
        err = np.array([f.world_T_body[:2, 3] for f in have]) - tr.world_xy  # type: ignore[index]
        # The fixes' offset: the ground's shift, with the sign of the map's view of it.
        assert np.allclose(np.median(err, axis=0), [-0.6, 0.6], atol=0.25)
        covs = [f.cov_enu_m2[:2, :2] for f in have]  # type: ignore[index]
        d2 = [e @ np.linalg.solve(c, e) for e, c in zip(err, covs, strict=True)]
        nees.append(float(np.mean(d2)))
    for a, b in zip(plain, declared, strict=True):
        if a.has_pose:
            assert np.allclose(a.world_T_body, b.world_T_body, atol=1e-9)  # type: ignore[arg-type]
            assert np.allclose(b.cov_enu_m2[:2, :2] - a.cov_enu_m2[:2, :2], 0.36 * np.eye(2))  # type: ignore[index]
    assert nees[0] > 20.0  # sure of itself, and wrong
    assert nees[1] < 3.0, nees  # a 1-sigma draw per axis: about 2


def test_a_run_of_scattered_fixes_before_the_start_is_no_start_up(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    # Without a start, scattered fixes are "searching" until fixes agree; the graph then
    # starts on the truth, not on one of them.
    m, flight = world
    run = nav_flight(m, flight, tmp_path / "w", max_frames=150,
                     faults=Faults(wrong_fix_fraction=0.5, wrong_fix_offset_m=25.0))  # fmt: skip
    met = json.loads((run / "metrics.json").read_text())
    frames = read_nav_frames(run / "frames.jsonl")
    assert met["faults"]["wrong_fixes"]["used"] == 0
    first = next(i for i, f in enumerate(frames) if f.status != "searching")
    assert first < 60
    e, _ = _errors(frames, flight)
    assert float(np.max(e)) < 1.5
    assert met["status_frames"]["lost"] == 0 and met["frames_searching_after_start"] == 0


def test_start_up_fixes_that_err_together_are_not_averaged_down(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    # Under a fix error model whose errors stay alike over 100 m (beta 0.95, as across
    # dates), the start-up's fixes are chained to each other over the distance between
    # them: the graph's first position variance stays near beta P + (1 - beta) P / n
    # (generalised least squares of a common mean), not P / n as for independent fixes.
    m, flight = world
    cfg = NavigatorConfig(fix_coloured_fraction=0.95, fix_decorrelation_per_m=(0.01, 0.01),
                          fix_view_fraction=0.0, fix_rho_max=0.999)  # fmt: skip
    run = nav_flight(m, flight, tmp_path / "run", config=cfg, max_frames=40)
    frames = read_nav_frames(run / "frames.jsonl")
    first = next(i for i, f in enumerate(frames) if f.status == "tracking")
    var0 = float(np.trace(frames[0].cov_enu_m2[:2, :2]))  # type: ignore[index]
    var = float(np.trace(frames[first].cov_enu_m2[:2, :2]))  # type: ignore[index]
    used = sum(f.fix_used for f in frames[: first + 1])
    assert used >= 5
    assert var > 0.8 * var0, (var, var0, used)


def _calibration(path: Path, mount: str) -> Path:
    """A 640 x 360 radial-tangential camera (90 deg across) with a lever arm."""
    path.write_text(
        "resolution: [640, 360]\n"
        "intrinsics: [320.0, 321.0, 321.2, 178.9]\n"
        "distortion_model: radial-tangential\n"
        "distortion_coefficients: [-0.1, 0.008, 0.0005, -0.0003]\n"
        "T_BS:\n  cols: 4\n  rows: 4\n  data: [0.0, -1.0, 0.0, 0.1, -1.0, 0.0, 0.0, 0.0,\n"
        "         0.0, 0.0, -1.0, -0.05, 0.0, 0.0, 0.0, 1.0]\n"
        f"camera_mount: {mount}\n"
    )
    return path


SHORT = SimConfig(
    trajectory=TrajectoryConfig(cruise_speed_mps=2.0, start_station_m=6.0, end_station_m=50.0),
    imu_preset="adis16448",
    condition="noon",
    seed=4,
)
SHORT_ARGS = ["--speed", "2", "--seed", "4", "--start-m", "6", "--end-m", "50", "-q"]


def test_a_distorted_higher_resolution_gimballed_camera_navigates_as_the_maps_own(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    # The same flight rendered through the camera of `_calibration`, gimballed, against
    # the map's own 320 x 160 camera: each frame is warped into the map's camera and
    # navigates as well, with a pose every frame.
    m, _ = world
    calib = _calibration(tmp_path / "camera.yaml", "gimbal_nadir")
    ref_flight = simulate_flight(m, tmp_path / "ref", SHORT)
    r = _geonav("sim", "flight", "--map", m, "--out", tmp_path / "live", "--camera", calib,
                *SHORT_ARGS)  # fmt: skip
    assert r.returncode == 0, r.stderr
    live = Flight.open(tmp_path / "live")
    assert live.camera_info is not None and live.camera_info.width_px == 640
    runs = {}
    for name, flight in (("ref", ref_flight), ("live", tmp_path / "live")):
        run = nav_flight(m, flight, tmp_path / f"run_{name}")
        runs[name] = json.loads((run / "metrics.json").read_text())
    ref, got = runs["ref"], runs["live"]
    logger.info(
        "gimballed 640 x 360 camera: %.3f m (fixes %.3f m, %.0f%%) against the map's own %.3f m",
        got["rmse_horizontal_m"],
        got["localizer_rmse_horizontal_m"],
        100 * got["localizer_success_rate"],
        ref["rmse_horizontal_m"],
    )
    assert got["frames_with_pose"] == got["frames"]
    assert got["rmse_horizontal_m"] < 1.2 * ref["rmse_horizontal_m"] + 0.05  # measured 0.26, 0.28
    assert got["localizer_success_rate"] > 0.9 * ref["localizer_success_rate"]


def test_a_fixed_mount_flight_warps_back_with_its_true_attitude_and_navigates(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    # Rendered through the camera fixed to the body, each frame warped with the true
    # roll and pitch matches the map camera's own render of the same flight; warped level
    # it does not where the body tilts. Navigated, each frame is levelled under the
    # predicted attitude, its fix is a `factors.tilted_fix` factor and its image measures
    # the tilt (`geonav.imaging.tilt`): a pose every frame, nearly as accurate as the
    # map's own camera (without the tilt from the image: twice its error).
    m, _ = world
    calib = _calibration(tmp_path / "camera.yaml", "fixed")
    ref = Flight.open(simulate_flight(m, tmp_path / "ref", SHORT))
    r = _geonav("sim", "flight", "--map", m, "--out", tmp_path / "live", "--camera", calib,
                "--no-sensor-effects", *SHORT_ARGS)  # fmt: skip
    assert r.returncode == 0, r.stderr
    live = Flight.open(tmp_path / "live")
    assert live.meta.camera_mount == "fixed" and live.camera_info is not None
    gt = live.read_ground_truth()
    assert gt is not None
    refmap = ReferenceMap.open(m)
    warp = ReferenceWarp(live_camera(live.camera_info, "fixed"), refmap.camera)
    altitude_m = refmap.altitude_m
    refmap.close()
    ref_frames = {f.t_ns: f.image_gray_u8 for f in ref.frames()}
    true_corr, level_corr, tilt = [], [], []
    for f in list(live.frames())[::10]:
        q = gt.world_quat_wxyz_body[np.searchsorted(gt.t_ns, f.t_ns)]
        rot = gtsam.Rot3.Quaternion(*q)
        b = ref_frames[f.t_ns].astype(np.float64).ravel()
        try:  # a tilt the 90 deg camera cannot cover the map's 90 deg view under
            pair = [warp(f.image_gray_u8, altitude_m, p, rr).astype(np.float64).ravel()
                    for p, rr in ((rot.pitch(), rot.roll()), (0, 0))]  # fmt: skip
        except ValueError:
            continue
        for corr, a in zip((true_corr, level_corr), pair, strict=True):
            corr.append(np.corrcoef(a, b)[0, 1])
        tilt.append(math.hypot(rot.pitch(), rot.roll()))
    tilted = np.array(tilt) > math.radians(2.0)
    assert tilted.sum() >= 2
    assert min(true_corr) > 0.85  # measured: 0.93-0.96 (the ref render has sensor effects)
    assert max(np.array(level_corr)[tilted]) < min(np.array(true_corr)[tilted]) - 0.1
    runs = {}
    for name, flight in (("ref", ref.root), ("fixed", tmp_path / "live")):
        run_dir = nav_flight(m, flight, tmp_path / f"run_{name}")
        runs[name] = json.loads((run_dir / "metrics.json").read_text())
    got, own = runs["fixed"], runs["ref"]
    logger.info(
        "fixed 640 x 360 camera: %.3f m (NEES %.2f) against the map's own %.3f m",
        got["rmse_horizontal_m"],
        got["nees_mean"],
        own["rmse_horizontal_m"],
    )
    assert got["frames_with_pose"] == got["frames"]
    # Both with the visual odometry (the fixed camera's frames levelled again under the
    # solved attitude), the start-up's fixes with their tilt: measured 0.208 against
    # 0.170 m (0.230 m with neither that nor the localizer's heading passes).
    assert got["rmse_horizontal_m"] < 1.4 * own["rmse_horizontal_m"]
    assert got["nees_mean"] < 3.5  # measured 2.04 (2.51 with neither)
    lines = (tmp_path / "run_fixed" / "frames.jsonl").read_text().splitlines()
    records = [json.loads(x) for x in lines]
    tilts = [r for r in records if r["tilt_up_body"] is not None]
    assert len(tilts) > 0.5 * len(records) / 5  # at most one per 0.5 s of 10 Hz frames
    # The first frame's too, before there is a prediction (rendered at its fix's heading).
    assert records[0]["status"] == "searching" and records[0]["tilt_up_body"] is not None
    for r in tilts[::5]:  # against the truth's up
        q = gt.world_quat_wxyz_body[np.searchsorted(gt.t_ns, r["t_ns"])]
        up = gtsam.Rot3.Quaternion(*q).matrix().T @ np.array([0.0, 0.0, 1.0])
        err = math.acos(min(1.0, float(up @ np.array(r["tilt_up_body"]))))
        assert err < 4 * r["tilt_sigma_rad"]
