"""CLI of `geonav nav` (registered by `replay.cli.main.build_parser`).

``geonav nav --map MAP --flight FLIGHT --out RUN`` navigates with the localizer in the
loop (`replay.runs.nav.nav_flight`); ``geonav nav --fixes FIXES.csv --flight FLIGHT --out
RUN`` fuses fixes from any source with the IMU (`replay.runs.nav_fixes.nav_fixes`).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from geonav.errors import GeonavError, InputError


def _numbers(text: str, n_min: int, n_max: int, what: str) -> list[float]:
    try:
        values = [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not n_min <= len(values) <= n_max or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return values


def _start(text: str) -> list[float]:
    v = _numbers(text, 2, 3, "X,Y[,SIGMA_M] (CRS units of the map's orthophoto)")
    if len(v) == 3 and v[2] <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive SIGMA_M, got {text!r}")
    return v


def _blackout(text: str) -> list[float]:
    v = _numbers(text, 1, 2, "START_S[,LENGTH_S] (seconds after the first frame)")
    if v[0] < 0 or (len(v) == 2 and v[1] <= 0):
        raise argparse.ArgumentTypeError(f"expected START_S >= 0 and LENGTH_S > 0, got {text!r}")
    return v


def _fraction(text: str) -> float:
    v = _numbers(text, 1, 1, "a fraction in [0, 1)")[0]
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1), got {text!r}")
    return v


def _cmd_nav(args: argparse.Namespace) -> None:
    from factors.errors import FactorsError

    progress = not getattr(args, "quiet", False)
    if args.fixes is not None:
        from replay.runs.nav_fixes import nav_fixes

        for flag in ("rrd", "start", "blackout", "wrong_fixes", "start_offset"):
            if getattr(args, flag) is not None:
                raise InputError(f"--{flag.replace('_', '-')} needs --map, not --fixes")
        try:
            out = nav_fixes(
                args.flight,
                args.fixes,
                args.out,
                args.mode,
                args.keyframe_dt,
                overwrite=args.overwrite,
                tolerant=args.tolerant,
                progress=progress,
            )
        except FactorsError as exc:  # the graph could not be solved, even after recovery
            raise GeonavError(str(exc)) from None
        print(out)
        return
    print(_nav_map(args, progress))


def _nav_map(args: argparse.Namespace, progress: bool) -> Path:
    from dataclasses import replace

    from geonav.localize.calibration import cross_date_cov_scale
    from geonav.localize.localizer import LocalizerConfig
    from geonav.nav.fuser import FuseConfig
    from geonav.nav.navigator import Faults, NavigatorConfig, StartPose
    from geonav.refmap.store import ReferenceMap
    from replay.runs.nav import nav_flight

    try:
        loc = LocalizerConfig()
        if args.heading_angles is not None:
            angles = tuple(float(a) for a in args.heading_angles.split(","))
            loc = LocalizerConfig(heading_angles_deg=angles)
        fuse = FuseConfig()
        if args.keyframe_dt is not None:
            fuse = replace(fuse, keyframe_dt_s=args.keyframe_dt)
        cov_scale = None
        if args.calibration == "cross-date" and args.map is not None:
            cov_scale = cross_date_cov_scale(args.map)
        cfg = NavigatorConfig(
            fuse=fuse, localizer=loc, visual_odometry=args.vo, cov_scale=cov_scale
        )
        faults = Faults(
            blackout_start_s=None if args.blackout is None else args.blackout[0],
            blackout_s=30.0
            if args.blackout is None or len(args.blackout) < 2
            else args.blackout[1],
            wrong_fix_fraction=args.wrong_fixes or 0.0,
            seed=args.seed,
        )
    except ValueError as exc:
        raise InputError(f"geonav nav: {exc}") from None
    start = None
    if args.start is not None:
        refmap = ReferenceMap.open(args.map)
        try:
            xy = refmap.ortho.world.world_from_crs([args.start[:2]])[0]
        finally:
            refmap.close()
        sigma = args.start[2] if len(args.start) == 3 else 10.0
        start = StartPose((float(xy[0]), float(xy[1])), sigma)
    rrd = args.rrd
    if rrd == "":
        rrd = args.out / "replay.rrd"
    return nav_flight(
        args.map,
        args.flight,
        args.out,
        mode=args.mode,
        rrd=rrd,
        config=cfg,
        start=start,
        faults=faults,
        start_offset_m=args.start_offset,
        threads=args.threads,
        max_frames=args.max_frames,
        tolerant=args.tolerant,
        overwrite=args.overwrite,
        progress=progress,
    )


def add_nav_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `nav` to the `geonav` subcommands."""
    from replay.cli.main import _positive

    nav = sub.add_parser(
        "nav",
        parents=[common],
        help="navigate a flight: localizer + IMU + odometry in a factor graph (GTSAM)",
        description="With --map: every camera frame is localized in the window the graph "
        "predicts (wider while the prediction is uncertain) and fused with the IMU "
        "(CombinedImuFactor), altitude and optionally visual odometry; online = fixed-lag "
        "smoother, causal, what an onboard computer runs; offline = batch smoothing of the "
        "whole log. "
        "With --fixes FIXES.csv (t_ns,x_m,y_m,std_x_m,std_y_m[,yaw_rad,std_yaw_rad,z_m,"
        "std_z_m,cov_xy_m2], world ENU): fuse fixes from any source with the IMU. Writes "
        "RUN/trajectory.tum, frames.jsonl, track.geojson (--map) and, with ground truth, "
        "metrics.json.",
    )
    source = nav.add_mutually_exclusive_group(required=True)
    source.add_argument("--map", type=Path, help="map folder with codes (geonav map train)")
    source.add_argument(
        "--fixes", type=Path, help="fixes CSV in the flight's world frame and clock"
    )
    nav.add_argument("--flight", type=Path, required=True, help="flight folder (holds mav0/)")
    nav.add_argument("--out", type=Path, required=True, help="run folder to write")
    nav.add_argument(
        "--mode",
        choices=["online", "offline"],
        default="online",
        help="online: fixed-lag smoother, causal; offline: batch smoothing (default: %(default)s)",
    )
    nav.add_argument(
        "--rrd",
        nargs="?",
        const="",
        default=None,
        metavar="FILE",
        help="write a Rerun recording (FILE, or RUN/replay.rrd without one; open it with "
        "geonav replay RUN)",
    )
    nav.add_argument(
        "--start",
        type=_start,
        default=None,
        metavar="X,Y[,SIGMA_M]",
        help="search for the first fix around this position (the orthophoto's CRS units; "
        "sigma default 10 m); default: search the whole map",
    )
    nav.add_argument(
        "--keyframe-dt",
        type=_positive("seconds"),
        default=None,
        help="longest time between keyframes, s (default: 0.2)",
    )
    nav.add_argument(
        "--heading-angles",
        default=None,
        metavar="DEG,...",
        help="rotations tried by the heading search, deg (default: the paper's -5,-4,...,5, "
        "as the map's heading covariance was calibrated; -4,-2,0,2,4 is about 30%% faster but "
        "mostly returns the predicted heading)",
    )
    nav.add_argument(
        "--calibration",
        choices=("same-date", "cross-date"),
        default="same-date",
        help="fix covariance scale: the map's own (relit views of its orthophoto), or the "
        "cross-date one `geonav eval --pairs` stored with it, for imagery years older "
        "than the flight (default: %(default)s)",
    )
    nav.add_argument(
        "--vo",
        action="store_true",
        help="add visual odometry factors between consecutive frames (off by default: "
        "their covariance is overconfident, see the README)",
    )
    faults = nav.add_argument_group("fault injection (to test recovery; needs --map)")
    faults.add_argument(
        "--blackout",
        type=_blackout,
        default=None,
        metavar="START_S[,LENGTH_S]",
        help="drop the camera images from START_S after the first frame for LENGTH_S "
        "(default 30 s)",
    )
    faults.add_argument(
        "--wrong-fixes",
        type=_fraction,
        default=None,
        metavar="FRACTION",
        help="localize this fraction of the frames in a window 40 m away from the prediction",
    )
    faults.add_argument(
        "--start-offset",
        type=_positive("metres"),
        default=None,
        metavar="M",
        help="start the search M metres to the left of the true start (needs ground truth; "
        "claimed sigma 5 m)",
    )
    faults.add_argument("--seed", type=int, default=0, help="seed of the wrong-fix choice")
    nav.add_argument("--threads", type=int, default=2, help="encoder threads (default: 2)")
    nav.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    nav.add_argument(
        "--tolerant",
        action="store_true",
        help="accept a flight with bad rows or unreadable images (those frames fall back "
        "to the IMU; metrics.json counts them)",
    )
    nav.add_argument("--overwrite", action="store_true", help="replace an existing RUN")
    nav.set_defaults(func=_cmd_nav)
