"""`geonav localize`: the localizer alone over a flight's camera frames (paper section V).

The window of each frame is centred on the station of the true position (the paper's
set-up: "based on a prediction of the current live image pose"), or on the station of a
prior track read from a TUM file (a filter's output, another localizer, GPS). No IMU and no
graph: every frame is localized on its own. The run folder gets

- ``frames.jsonl``: one `geonav.localize.fixes.LocalizerFix` per camera frame;
- ``fixes.csv``: the accepted fixes in the FIXES format of ``geonav nav --fixes``;
- ``trajectory.tum``: every fix that has a position (yaw from the heading search, else the
  path tangent; z = the map's altitude), so that evo can read a localizer run too;
- ``run.json``: what was run on what, with the resolved configuration;
- ``metrics.json`` when the flight has ground truth (`replay.runs.report.evaluate_run`).
"""

from __future__ import annotations

import csv
import json
import logging
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from geonav.errors import InputError
from geonav.evaluate import json_safe
from geonav.files import atomic_dir
from geonav.geo.path import PathPolyline
from geonav.localize.config import LocalizerConfig
from geonav.localize.fixes import LocalizerFix, write_fixes_jsonl
from geonav.localize.localizer import Localizer
from geonav.localize.nid import NidLocalizer
from geonav.refmap.store import ReferenceMap
from replay.flight.reader import Flight
from replay.flight.tum import read_tum, write_tum

logger = logging.getLogger(__name__)

METHODS = ("kernel", "nid")
FIXES_COLUMNS = ("t_ns", "x_m", "y_m", "std_x_m", "std_y_m", "yaw_rad", "std_yaw_rad", "cov_xy_m2")


def prior_stations(
    path: PathPolyline, t_ns: npt.NDArray[np.int64], track_t_ns: npt.ArrayLike, track_xy: Any
) -> npt.NDArray[np.float64]:
    """Stations of a track interpolated at `t_ns` (clamped at the track's ends) [m]."""
    tt = np.asarray(track_t_ns, dtype=np.float64)
    xy = np.asarray(track_xy, dtype=np.float64)
    at = np.column_stack([np.interp(t_ns.astype(np.float64), tt, xy[:, i]) for i in (0, 1)])
    return path.project(at)[0]


def localize_flight(
    map_dir: Path | str,
    flight_dir: Path | str,
    out_dir: Path | str,
    method: str = "kernel",
    prior_tum: Path | str | None = None,
    prior_sigma_m: float | None = None,
    config: LocalizerConfig | None = None,
    threads: int = 2,
    every: int = 1,
    max_frames: int | None = None,
    tolerant: bool = False,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Localize every camera frame of a flight on its own; write the run folder.

    Args:
        map_dir: Reference map with codes (`geonav map train`).
        flight_dir: Flight folder (EuRoC layout) with a camera stream.
        out_dir: Run folder to write (atomically).
        method: ``kernel`` (the paper's) or ``nid`` (the MI/NID baseline).
        prior_tum: Centre windows on this track (TUM, world frame) instead of the truth;
            ``"gnss"``: on the flight's gnss0 track, placed on the map by its WGS84 position.
        prior_sigma_m: The prior's horizontal standard deviation [m]: a coarse search of
            +-3 sigma along the path before the window (None: the window alone).
        config: Localizer settings.
        threads: onnxruntime threads.
        every: Localize every n-th frame only.
        max_frames: Stop after this many frames.
        tolerant: Accept a flight with unreadable frames (they are counted and skipped).
        overwrite: Replace an existing run folder.
        progress: Show a progress bar.

    Returns:
        The run folder.
    """
    if method not in METHODS:
        raise InputError(f"--method: expected one of {METHODS}, got {method!r}")
    if every < 1:
        raise InputError(f"--every: expected a positive integer, got {every}")
    if prior_sigma_m is not None and not (math.isfinite(prior_sigma_m) and prior_sigma_m > 0):
        raise InputError(
            f"--prior-sigma: expected a positive number of metres, got {prior_sigma_m}"
        )
    search_half_m = None if prior_sigma_m is None else 3.0 * prior_sigma_m
    if search_half_m is not None and method != "kernel":
        raise InputError("--prior-sigma: only the kernel method has a coarse search")
    cfg = config or LocalizerConfig()
    flight = Flight.open(flight_dir, tolerant=tolerant)
    if not flight.has_camera:
        raise InputError(f"{flight_dir}: the flight has no camera stream (mav0/cam0)")
    refmap = ReferenceMap.open(map_dir)
    try:
        path = refmap.path
        t_cam = flight.camera_t_ns
        index = np.arange(0, len(t_cam), every)[:max_frames]
        if prior_tum is not None and str(prior_tum) == "gnss":
            gnss = flight.read_gnss()
            if gnss is None or not len(gnss.t_ns):
                raise InputError(f"{flight_dir}: --prior gnss: the flight has no GNSS (mav0/gnss0)")
            if not refmap.ortho.world.is_geodetic:
                raise InputError(f"{map_dir}: --prior gnss: the map has no CRS to place GNSS on")
            lat_lon = gnss.lat_lon_alt[:, :2]
            xy = refmap.ortho.world.world_from_lonlat(lat_lon[:, 1], lat_lon[:, 0])
            stations = prior_stations(path, t_cam[index], gnss.t_ns, xy)
            window_source = "prior:gnss"
        elif prior_tum is not None:
            track_t, track_p, _ = read_tum(prior_tum)
            stations = prior_stations(path, t_cam[index], track_t, track_p[:, :2])
            window_source = f"prior:{prior_tum}"
        else:
            gt = flight.read_ground_truth()
            if gt is None:
                raise InputError(
                    f"{flight_dir}: no ground truth to centre the windows on; "
                    "give a prior track with --prior TRACK.tum"
                )
            stations = prior_stations(path, t_cam[index], gt.t_ns, gt.world_t_body[:, :2])
            window_source = "truth"
        if method == "kernel":
            if not refmap.has_codes:
                raise InputError(f"{map_dir}: has no codes yet (run geonav map train)")
            loc: Localizer | NidLocalizer = Localizer(refmap, config=cfg, threads=threads)
        else:
            loc = NidLocalizer(refmap)
        fixes: list[LocalizerFix] = []
        bad = 0
        for k, i in enumerate(tqdm(index, desc=f"localize ({method})", disable=not progress)):
            frame = flight.frame(int(i))
            if frame.image_gray_u8 is None:
                bad += 1
                continue
            station = float(stations[k])
            if search_half_m is None:
                fixes.append(loc.localize(frame.image_gray_u8, station, int(frame.t_ns)))
            else:
                assert isinstance(loc, Localizer)  # noqa: S101  (checked above)
                fixes.append(
                    loc.localize(frame.image_gray_u8, station, int(frame.t_ns), search_half_m)
                )
        run_info = {
            "kind": "localize",
            "method": method,
            "map": str(Path(map_dir).resolve()),
            "flight": str(Path(flight_dir).resolve()),
            "window_source": window_source,
            "frames_total": len(index),
            "frames_unreadable": bad,
            "config": asdict(cfg),
            "altitude_m": refmap.altitude_m,
        }
        out = Path(out_dir)
        with atomic_dir(out, overwrite=overwrite) as tmp:
            write_fixes_jsonl(tmp / "frames.jsonl", fixes)
            write_fixes_csv(tmp / "fixes.csv", fixes)
            _write_fix_tum(tmp / "trajectory.tum", fixes, path, refmap.altitude_m)
            (tmp / "run.json").write_text(json.dumps(json_safe(run_info), indent=2) + "\n")
    finally:
        refmap.close()
    if flight.has_ground_truth:
        from replay.runs.report import evaluate_run

        evaluate_run(out, plots=False)
    ok = sum(f.accepted for f in fixes)
    logger.info("%s: %d frames, %d accepted, %d unreadable", out, len(fixes), ok, bad)
    return out


def write_fixes_csv(path: Path, fixes: list[LocalizerFix]) -> Path:
    """Accepted fixes as FIXES.csv; yaw columns are empty when there is no heading.

    Columns: ``t_ns,x_m,y_m,std_x_m,std_y_m,yaw_rad,std_yaw_rad,cov_xy_m2``.
    """
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FIXES_COLUMNS)
        for fx in fixes:
            if not fx.accepted:
                continue
            sx, sy = fx.std_xy_m
            yaw = "" if not fx.has_heading else repr(float(fx.yaw_rad))
            syaw = "" if not math.isfinite(fx.std_yaw_rad) else repr(float(fx.std_yaw_rad))
            w.writerow(
                [
                    fx.t_ns,
                    repr(float(fx.world_xy[0])),
                    repr(float(fx.world_xy[1])),
                    repr(float(sx)),
                    repr(float(sy)),
                    yaw,
                    syaw,
                    repr(float(fx.cov_xy_m2[0, 1])),
                ]
            )
    return path


def _write_fix_tum(path: Path, fixes: list[LocalizerFix], line: PathPolyline, z_m: float) -> None:
    have = [f for f in fixes if np.all(np.isfinite(f.world_xy))]
    xy = np.array([f.world_xy for f in have]).reshape(-1, 2)
    yaw = np.array([f.yaw_rad for f in have], dtype=np.float64)
    if len(have):
        tangent = line.tangent_yaw_at(line.project(xy)[0])
        yaw = np.where(np.isfinite(yaw), yaw, tangent)
    q = np.column_stack([np.cos(yaw / 2), np.zeros(len(yaw)), np.zeros(len(yaw)), np.sin(yaw / 2)])
    write_tum(
        path,
        np.array([f.t_ns for f in have], dtype=np.int64),
        np.column_stack([xy, np.full(len(have), z_m)]),
        q,
        comment="localizer fixes (all statuses with a position); yaw = heading or path tangent",
    )
