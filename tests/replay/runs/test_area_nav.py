"""An area map flown off its planned path: `map build --area`, `sim flight --path`, `nav`.

A procedural world; the area covers the first 70 m of its path and 10 m to its right. One
flight follows the path; the other leaves it after 10 m, drifting 10 m to the right over 35 m
(beyond a corridor map's +-5 m), and both navigate online with a pose every frame and the
same accuracy against the simulator's ground truth.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.world.build import write_world
from replay.flight.reader import Flight
from tests.conftest import geonav


def _csv(path: Path, xy: np.ndarray) -> Path:
    path.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in xy.tolist()))
    return path


def test_a_flight_off_its_planned_path_navigates_on_an_area_map(tmp_path: Path) -> None:
    files = write_world(tmp_path / "w.tif", size_m=(300.0, 220.0), seed=3)
    with Orthophoto.open(files.ortho) as o:
        line = PathPolyline.from_waypoints(read_waypoints(files.path), o.world)
        s = np.linspace(0.0, 70.0, 15)
        xy, t = line.point_at(s), line.tangent_yaw_at(s)
        left = np.column_stack([-np.sin(t), np.cos(t)])
        drift = np.clip((s - 10.0) / 35.0, 0.0, 1.0)  # on the path for its first 10 m
        leaving = xy - (10.0 * (3 - 2 * drift) * drift**2)[:, None] * left  # to the right
        h = math.atan2(*(xy[-1] - xy[0])[::-1])
        u, v = np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
        pts = np.vstack([xy, leaving])
        pu, pv = pts @ u, pts @ v
        u0, u1, v0, v1 = pu.min() - 6, pu.max() + 6, pv.min() - 6, pv.max() + 6
        ring = np.array([a * u + b * v for a, b in ((u0, v0), (u1, v0), (u1, v1), (u0, v1))])
        area = _csv(tmp_path / "area.csv", o.world.crs_from_world(ring))
        on = _csv(tmp_path / "on.csv", o.world.crs_from_world(xy))
        off = _csv(tmp_path / "off.csv", o.world.crs_from_world(leaving))
    m = tmp_path / "map"
    res = geonav("map", "build", "--ortho", files.ortho, "--area", area, "--heading",
                 math.degrees(h), "--out", m)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert json.loads((m / "manifest.json").read_text())["area"]["tracks"] >= 2
    res = geonav("map", "train", m, "--encoder", "pca", "--calibration-views", "100")
    assert res.returncode == 0, res.stderr
    rmse = {}
    for name, path in (("on", on), ("off", off)):
        flight, run = tmp_path / f"flight_{name}", tmp_path / f"nav_{name}"
        res = geonav("sim", "flight", "--map", m, "--path", path, "--out", flight, "--seed", 1,
                     "--start-m", 5, "--end-m", 65)  # fmt: skip
        assert res.returncode == 0, res.stderr
        res = geonav("nav", "--map", m, "--flight", flight, "--out", run)
        assert res.returncode == 0, res.stderr
        metrics = json.loads((run / "metrics.json").read_text())
        assert metrics["frames_with_pose"] >= metrics["frames"] - 12  # all after start-up
        rmse[name] = metrics["rmse_horizontal_m"]
        if name == "off":  # it did leave: most of it more than 5 m from the planned path
            gt = Flight.open(flight).read_ground_truth()
            _, lateral = line.project(gt.world_t_body[:, :2])
            assert np.mean(np.abs(lateral) > 5.0) > 0.5
    assert rmse["on"] < 0.4 and rmse["off"] <= 1.3 * rmse["on"] + 0.03, rmse
