"""The Rerun recording of a run: written by `RerunRecorder`, read back with rerun's own reader."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.records import GroundTruth, ImuBlock
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from geonav.world.build import write_world
from replay.viz import rerun_paths as P
from replay.viz.rerun_layout import weight_heatmap
from replay.viz.rerun_log import RerunRecorder
from replay.viz.rerun_viewer import REPLAY_RRD

DURATION_S, CAMERA_HZ, IMU_HZ, IMAGE_HZ = 10.0, 10.0, 200.0, 2.0


@pytest.fixture(scope="module")
def small_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("rrworld")
    files = write_world(d / "w.tif", size_m=(200.0, 150.0), seed=5)
    with Orthophoto.open(files.ortho) as o:  # the first 45 m of the world's path
        line = PathPolyline.from_waypoints(read_waypoints(files.path), o.world)
        crs_xy = o.world.crs_from_world(line.point_at(np.linspace(0.0, 45.0, 10)))
    short = d / "path.csv"
    short.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in crs_xy.tolist()))
    return build_map(files.ortho, short, d / "map", grid_config=GridConfig(0.5, 5.0))


def _record(map_dir: Path, out: Path) -> int:
    """A fabricated 10 s, 10 Hz run; returns the number of frames logged."""
    rng = np.random.default_rng(0)
    m = ReferenceMap.open(map_dir)
    path = PathPolyline.from_world_xy(m.manifest["path"]["world_xy"])
    t_cam = (np.arange(int(DURATION_S * CAMERA_HZ)) * 1e9 / CAMERA_HZ).astype(np.int64) + 10**12
    t_imu = (np.arange(int(DURATION_S * IMU_HZ)) * 1e9 / IMU_HZ).astype(np.int64) + 10**12
    station = lambda t: 5.0 + 3.0 * (t - t_cam[0]) / 1e9  # noqa: E731
    n_gt = len(t_imu)
    xy_gt = path.point_at(station(t_imu))
    gt = GroundTruth(
        t_imu,
        np.column_stack([xy_gt, np.full(n_gt, 40.0)]),
        np.tile([1.0, 0.0, 0.0, 0.0], (n_gt, 1)),
        np.zeros((n_gt, 3)),
        np.zeros((n_gt, 3)),
        np.zeros((n_gt, 3)),
    )
    imu = ImuBlock(t_imu, rng.normal(0, 0.01, (n_gt, 3)), rng.normal([0, 0, 9.81], 0.05, (n_gt, 3)))
    with RerunRecorder(out, image_rate_hz=IMAGE_HZ) as rec:
        rec.log_map(m)
        rec.log_truth(gt)
        rec.log_imu(imu)
        for i, t in enumerate(t_cam.tolist()):
            s = station(t)
            truth = path.point_at(s)[0]
            yaw = float(path.tangent_yaw_at(s)[0])
            fused = np.eye(4)
            c, sn = math.cos(yaw), math.sin(yaw)
            fused[:3, :3] = [[c, -sn, 0], [sn, c, 0], [0, 0, 1]]
            fused[:3, 3] = [*(truth + rng.normal(0, 0.3, 2)), 40.0]
            win = m.window(s)
            d2 = np.sum((m.grid.world_xyyaw[win, :2] - truth) ** 2, axis=1)
            weights = np.exp(-d2 / 2.0)
            best = win.start + int(np.argmax(weights))
            status = FixStatus.REJECTED_SIGMA if i % 7 == 3 else FixStatus.OK
            cov = np.array([[0.8, 0.3], [0.3, 0.4]]) * (30.0 if not status.accepted else 1.0)
            fix = LocalizerFix(
                t_ns=t,
                status=status,
                world_xy=truth + rng.normal(0, 0.5, 2),
                yaw_rad=yaw,
                cov_xy_m2=cov,
                std_yaw_rad=0.01,
                cov_along_cross_m2=cov,
                window=(win.start, win.stop),
                station_m=s,
                best_index=best,
                timings_ms={"encode": 3.0},
            )
            live = m.renderer.render([*truth, yaw])
            rec.log_frame(
                i,
                t,
                fused,
                np.diag([0.5, 0.2]),
                fix,
                {"window": 0.2, "kernel": 0.5, "isam2": 4.0 + i % 3},
                live_u8=live,
                window_weights=weights,
                truth_xy=truth,
            )
    m.close()
    return len(t_cam)


def test_the_rrd_read_back_has_every_entity_and_bounded_images(
    small_map: Path, tmp_path: Path
) -> None:
    out = tmp_path / REPLAY_RRD
    n_frames = _record(small_map, out)
    reader = RrdReader(out)
    assert reader.recordings() and reader.blueprints()
    rows: Counter[str] = Counter()
    static: set[str] = set()
    timelines: dict[str, set[str]] = {}
    for chunk in reader.stream():
        path = chunk.entity_path.lstrip("/")
        if chunk.is_static:
            static.add(path)
        else:
            rows[path] += chunk.num_rows
            timelines.setdefault(path, set()).update(chunk.timeline_names)
    for path in (P.ORTHO, P.GRID, P.PATH, P.TRUTH, P.FUSED_FOOTPRINT):
        assert path in static, path
    # History: one track segment between each two frames, one fix point a frame.
    assert rows[P.FUSED_TRACK] == n_frames - 1
    n_rejected = len(range(3, n_frames, 7))
    assert (rows[P.FIXES_ACCEPTED], rows[P.FIXES_REJECTED]) == (n_frames - n_rejected, n_rejected)
    per_frame = (P.FUSED_POSE, P.FUSED_COV, P.FIX_CURRENT, P.FIX_ELLIPSE, P.ERROR_FUSED)
    for path in per_frame:
        assert rows[path] == n_frames, path
        assert {P.TIMELINE_FRAME, P.TIMELINE_TIME} <= timelines[path], path
    for path in (P.timing_path("isam2"), P.timing_path("encode"), P.ERROR_FIX):
        assert rows[path] == n_frames, path
    # 10 s at 2 Hz: 20 images, not the 100 camera frames.
    for path in (P.LIVE_IMAGE, P.REFERENCE_IMAGE, P.HEATMAP_WEIGHTS, P.WINDOW):
        assert DURATION_S * IMAGE_HZ <= rows[path] <= DURATION_S * IMAGE_HZ + 1, (path, rows)
    # IMU at 200 Hz decimated to at most 50 Hz, as columns on the time axis only.
    assert 0 < rows[P.IMU_GYRO] <= DURATION_S * 50 and rows[P.IMU_ACCEL] == rows[P.IMU_GYRO]
    assert timelines[P.IMU_GYRO] == {P.TIMELINE_TIME}
    assert rows[P.TRUTH_POSE] == DURATION_S * IMU_HZ + n_frames


def test_heatmap_puts_ahead_on_top_and_left_on_the_left() -> None:
    station = np.repeat([0.0, 0.5, 1.0], 3)
    lateral = np.tile([-1, 0, 1], 3)
    weights = np.zeros(9)
    weights[(station == 1.0) & (lateral == 1)] = 1.0  # furthest ahead, leftmost
    img = weight_heatmap(weights, station, lateral)
    assert img.shape == (3, 3, 3) and img.dtype == np.uint8
    brightest = np.unravel_index(np.argmax(img.sum(axis=2)), img.shape[:2])
    assert tuple(int(v) for v in brightest) == (0, 0)


def test_in_memory_recording_and_closed_recorder(tmp_path: Path) -> None:
    rec = RerunRecorder(None)
    rec.log_frame(0, 0, np.eye(4), np.eye(2), None, {"total": 1.0})
    rec.close()
    assert rec.memory is not None
    with pytest.raises(ValueError, match="closed"):
        rec.log_frame(1, 1, None, None, None, {})
