"""`geonav nav`: navigate a flight with the localizer in the loop, or fuse given fixes.

``geonav nav --map MAP --flight FLIGHT --out RUN`` navigates with the localizer in the
loop (`replay.runs.nav.nav_flight`); ``geonav nav --fixes FIXES.csv --flight FLIGHT --out
RUN`` fuses fixes from any source with the IMU (`replay.runs.nav_fixes.nav_fixes`).
Takes ``--config FILE`` (its ``[nav]`` table, `replay.runs.nav_settings.NavSettings`: mode,
start, faults and every navigator setting) and writes the resolved settings as
RUN/config.toml: ``--config RUN/config.toml`` with the same inputs runs it again.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from geonav.errors import InputError
from replay.cli.args import angles, numbers, positive, positive_int, progress
from replay.cli.configfile import CONFIG_TOML, Section

if TYPE_CHECKING:
    from replay.runs.nav_settings import NavSettings


def _settings() -> type[NavSettings]:
    from replay.runs.nav_settings import NavSettings

    return NavSettings


NAV = Section("nav", _settings)


# -- argument types -----------------------------------------------------------------------------


def _start(text: str) -> list[float]:
    v = numbers(
        text, 2, 5, "X,Y[,SIGMA_M[,YAW_DEG[,YAW_SIGMA_DEG]]] (CRS units of the map's orthophoto)"
    )
    if len(v) >= 3 and v[2] <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive SIGMA_M, got {text!r}")
    if len(v) == 5 and v[4] <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive YAW_SIGMA_DEG, got {text!r}")
    return v


def _blackout(text: str) -> list[float]:
    v = numbers(text, 1, 2, "START_S[,LENGTH_S] (seconds after the first frame)")
    if v[0] < 0 or (len(v) == 2 and v[1] <= 0):
        raise argparse.ArgumentTypeError(f"expected START_S >= 0 and LENGTH_S > 0, got {text!r}")
    return v


def _biased(text: str) -> list[float]:
    v = numbers(text, 1, 3, "EVERY_S[,RUN_S[,OFFSET_M]] (seconds, seconds, metres)")
    if any(x <= 0 for x in v):
        raise argparse.ArgumentTypeError(
            f"expected positive EVERY_S, RUN_S and OFFSET_M, got {text!r}"
        )
    if len(v) >= 2 and v[1] > v[0]:
        raise argparse.ArgumentTypeError(f"expected RUN_S <= EVERY_S, got {text!r}")
    return v


def _fraction(text: str) -> float:
    v = numbers(text, 1, 1, "a fraction in [0, 1)")[0]
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1), got {text!r}")
    return v


def _start_keys(v: list[float]) -> dict[str, Any]:
    names = ("start_sigma_m", "start_yaw_deg", "start_yaw_sigma_deg")
    return {"start_xy": (v[0], v[1]), **dict(zip(names, v[2:], strict=False))}


def _blackout_keys(v: list[float]) -> dict[str, Any]:
    return {"faults.blackout_start_s": v[0], **({"faults.blackout_s": v[1]} if len(v) == 2 else {})}


def _biased_keys(v: list[float]) -> dict[str, Any]:
    names = ("faults.biased_every_s", "faults.biased_run_s", "faults.biased_offset_m")
    return dict(zip(names, v, strict=False))


# -- the command --------------------------------------------------------------------------------


LIVE_ONLY = ("rate", "frame_delay_ms", "mavlink_in", "frames", "mavlink_out", "json_out",
             "end_after_silence", "altitude_offset", "mavlink_message", "out_rate")  # fmt: skip


def _given(*options: tuple[str, bool]) -> list[str]:
    """The names of the options given."""
    return [name for name, given in options if given]


def _faulted(s: NavSettings) -> bool:
    return bool(s.faults != type(s.faults)())


def _cmd_nav(args: argparse.Namespace) -> None:
    s = NAV.resolve(args)
    if not args.live:
        given = [f"--{k.replace('_', '-')}" for k in LIVE_ONLY if getattr(args, k) is not None]
        if given:
            raise InputError(f"{', '.join(given)} needs --live")
    elif args.fixes is not None:
        raise InputError("--live needs --map, not --fixes")
    out = _nav_fixes(args, s) if args.fixes is not None else _nav_map(args, s)
    NAV.write(Path(out) / CONFIG_TOML, s)
    print(out)


def _nav_fixes(args: argparse.Namespace, s: NavSettings) -> Path:
    from replay.runs.nav_fixes import nav_fixes

    needs_map = _given(
        ("--rrd", args.rrd is not None),
        ("--start", s.start_xy is not None),
        ("--start-offset", s.start_offset_m is not None),
        ("--blackout/--wrong-fixes/--biased-fixes/--seed ([nav.faults])", _faulted(s)),
    )
    if needs_map:
        raise InputError(f"{', '.join(needs_map)} needs --map, not --fixes")
    return nav_fixes(
        args.flight,
        args.fixes,
        args.out,
        s.mode,
        s.navigator.fuse.keyframe_dt_s,
        config=s.navigator.fuse,
        overwrite=args.overwrite,
        tolerant=s.tolerant,
        progress=progress(args),
    )


def _nav_map(args: argparse.Namespace, s: NavSettings) -> Path:
    from geonav.localize.calibration_store import cross_date_model
    from geonav.nav.fix_model import cross_date_settings
    from geonav.nav.navigator_config import StartPose
    from geonav.refmap.store import ReferenceMap
    from replay.runs.nav import nav_flight

    cfg = s.navigator
    if s.calibration == "cross-date":
        cfg = cross_date_settings(cfg, cross_date_model(args.map))
    start = None
    if s.start_xy is not None:
        refmap = ReferenceMap.open(args.map)
        try:
            xy = refmap.ortho.world.world_from_crs([s.start_xy])[0]
        finally:
            refmap.close()
        yaw = None if s.start_yaw_deg is None else math.radians(s.start_yaw_deg)
        start = StartPose(
            (float(xy[0]), float(xy[1])),
            s.start_sigma_m,
            yaw,
            math.radians(s.start_yaw_sigma_deg),
        )
    if args.live:
        return _nav_live(args, s, cfg, start)
    rrd = args.rrd
    if rrd == "":
        rrd = args.out / "replay.rrd"
    return nav_flight(
        args.map,
        args.flight,
        args.out,
        mode=s.mode,
        rrd=rrd,
        config=cfg,
        start=start,
        faults=s.faults,
        start_offset_m=s.start_offset_m,
        threads=s.threads,
        max_frames=s.max_frames,
        tolerant=s.tolerant,
        overwrite=args.overwrite,
        progress=progress(args),
    )


def _nav_live(args: argparse.Namespace, s: NavSettings, cfg: Any, start: Any) -> Path:
    from replay.runs.live import nav_live

    not_live = _given(
        ("--mode offline", s.mode != "online"),
        ("--start-offset", s.start_offset_m is not None),
        ("--blackout/--wrong-fixes/--biased-fixes ([nav.faults])", _faulted(s)),
    )
    if not_live:
        raise InputError(f"--live runs online, without {', '.join(not_live)}")
    if (args.mavlink_in is None) != (args.frames is None):
        raise InputError("--mavlink-in and --frames go together")
    if args.mavlink_in is not None and args.rate is not None:
        raise InputError("--rate plays a logged flight; a --mavlink-in source runs at its own")
    rrd = args.rrd
    if rrd == "":
        rrd = args.out / "replay.rrd"
    return nav_live(
        args.map,
        args.flight,
        args.out,
        rate=1.0 if args.rate is None else args.rate,
        frame_delay_ms=0.0 if args.frame_delay_ms is None else args.frame_delay_ms,
        mavlink_in=args.mavlink_in,
        frames=args.frames,
        altitude_offset_m=0.0 if args.altitude_offset is None else args.altitude_offset,
        end_after_silence_s=args.end_after_silence,
        mavlink_out=args.mavlink_out,
        mavlink_message=args.mavlink_message or "gps_input",
        json_out=args.json_out,
        out_rate_hz=10.0 if args.out_rate is None else args.out_rate,
        rrd=rrd,
        config=cfg,
        start=start,
        threads=s.threads,
        max_frames=s.max_frames,
        overwrite=args.overwrite,
    )


# -- the parser ---------------------------------------------------------------------------------


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `nav` to the `geonav` subcommands."""
    nav = sub.add_parser(
        "nav",
        parents=[common],
        help="navigate a flight: localizer + IMU + odometry in a factor graph (GTSAM)",
        description="With --map: every camera frame is localized in the window the graph "
        "predicts (wider while the prediction is uncertain) and fused with the IMU "
        "(CombinedImuFactor), altitude and the visual odometry "
        "between consecutive frames ([nav.navigator] vo = false in --config turns it off); "
        "online = fixed-lag "
        "smoother, causal, what an onboard computer runs; offline = batch smoothing of the "
        "whole log. "
        "With --fixes FIXES.csv (t_ns,x_m,y_m,std_x_m,std_y_m[,yaw_rad,std_yaw_rad,z_m,"
        "std_z_m,cov_xy_m2], world ENU): fuse fixes from any source with the IMU. Writes "
        "RUN/trajectory.tum, frames.jsonl, track.geojson (--map), config.toml (the settings: "
        "--config RUN/config.toml runs it again) and, with ground truth, metrics.json.",
    )
    inputs = nav.add_argument_group("inputs")
    source = inputs.add_mutually_exclusive_group(required=True)
    source.add_argument("--map", type=Path, help="map folder with codes (geonav map train)")
    source.add_argument(
        "--fixes", type=Path, help="fixes CSV in the flight's world frame and clock"
    )
    inputs.add_argument("--flight", type=Path, required=True, help="flight folder (holds mav0/)")
    NAV.option(
        inputs,
        "--tolerant",
        key="tolerant",
        action="store_true",
        help="accept a flight with bad rows or unreadable images (those frames fall back "
        "to the IMU; metrics.json counts them)",
    )

    algo = nav.add_argument_group("algorithm")
    NAV.add_config_option(algo)
    NAV.option(
        algo,
        "--mode",
        key="mode",
        choices=["online", "offline"],
        help="online: fixed-lag smoother, causal; offline: batch smoothing (default: %(default)s)",
    )
    NAV.option(
        algo,
        "--start",
        to=_start_keys,
        type=_start,
        metavar="X,Y[,SIGMA_M[,YAW_DEG[,YAW_SIGMA_DEG]]]",
        help="search for the first fix around this position (the orthophoto's CRS units; "
        "sigma default 10 m); with a heading (deg counter-clockwise from east, sigma default "
        "10 deg) the navigator starts there at the first frame on the IMU, at rest or "
        "hovering; default: search the whole map",
    )
    NAV.option(
        algo,
        "--keyframe-dt",
        key="navigator.fuse.keyframe_dt_s",
        type=positive("seconds"),
        help="longest time between keyframes, s (default: %(default)s)",
    )
    NAV.option(
        algo,
        "--heading-angles",
        key="navigator.localizer.heading_angles_deg",
        type=angles,
        metavar="DEG,...",
        help="rotations tried by the heading search, deg (default: the paper's -5,-4,...,5, "
        "as the map's heading covariance was calibrated; -4,-2,0,2,4 is about 30%% faster but "
        "mostly returns the predicted heading)",
    )
    NAV.option(
        algo,
        "--calibration",
        key="calibration",
        choices=("same-date", "cross-date"),
        help="fix error model: the map's own (relit views of its orthophoto), or the "
        "cross-date one `geonav eval --pairs` stored with it (its covariance scale, the "
        "correlation of fix errors along the flight and the map's registration error, "
        "fitted on other places), for imagery years older than the flight (default: "
        "%(default)s)",
    )
    NAV.option(
        algo,
        "--max-frames",
        key="max_frames",
        type=positive_int,
        help="stop after this many frames",
    )
    NAV.option(
        algo,
        "--threads",
        key="threads",
        type=positive_int,
        help="encoder threads (default: %(default)s)",
    )

    faults = nav.add_argument_group("faults", "fault injection, to test recovery (needs --map)")
    NAV.option(
        faults,
        "--blackout",
        to=_blackout_keys,
        type=_blackout,
        metavar="START_S[,LENGTH_S]",
        help="drop the camera images from START_S after the first frame for LENGTH_S "
        "(default 30 s)",
    )
    NAV.option(
        faults,
        "--wrong-fixes",
        key="faults.wrong_fix_fraction",
        type=_fraction,
        metavar="FRACTION",
        help="localize this fraction of the frames in a window 40 m away from the prediction",
    )
    NAV.option(
        faults,
        "--biased-fixes",
        to=_biased_keys,
        type=_biased,
        metavar="EVERY_S[,RUN_S[,OFFSET_M]]",
        help="every EVERY_S after the first frame, move the fixes of the next RUN_S "
        "(default 5 s) by OFFSET_M (default 3 m), in one direction per run drawn from --seed",
    )
    NAV.option(
        faults,
        "--start-offset",
        key="start_offset_m",
        type=positive("metres"),
        metavar="M",
        help="start the search M metres to the left of the true start (needs ground truth; "
        "claimed sigma 5 m)",
    )
    NAV.option(
        faults,
        "--seed",
        key="faults.seed",
        type=int,
        help="seed of the wrong-fix choice and the biased runs' directions (default: %(default)s)",
    )

    live = nav.add_argument_group(
        "live",
        "--live: navigate streams as they arrive, in wall-clock time, and send the state "
        "to an autopilot at a steady rate (the IMU's prediction from the newest solved "
        "frame); RUN also gets outputs.jsonl, every state sent",
    )
    live.add_argument("--live", action="store_true", help="run on live streams (needs --map)")
    live.add_argument(
        "--rate",
        type=positive("rate"),
        metavar="X",
        help="source: FLIGHT played at X times real time (default 1)",
    )
    live.add_argument(
        "--frame-delay-ms",
        type=float,
        metavar="MS",
        help="a played flight's camera frames arrive MS after their exposure (default 0)",
    )
    live.add_argument(
        "--mavlink-in",
        metavar="CONN",
        help="source: IMU (HIGHRES_IMU or SCALED_IMU, body FRD) and barometer "
        "(HIGHRES_IMU's pressure_alt or SCALED_PRESSURE) from a pymavlink connection string "
        "(udpin:0.0.0.0:14550, tcp:HOST:PORT, /dev/ttyACM0,921600); FLIGHT then gives only "
        "the sensors' calibration (mav0/*/sensor.yaml)",
    )
    live.add_argument(
        "--frames",
        metavar="SOURCE",
        help="with --mavlink-in: camera frames from a folder being written (<t_ns>.png, "
        "the IMU's clock or UNIX time, mapped by SYSTEM_TIME), a video file (at its frame "
        "rate), a camera index or an OpenCV-readable stream (stamped on arrival)",
    )
    live.add_argument(
        "--altitude-offset",
        type=float,
        metavar="M",
        help="with --mavlink-in: the barometer's altitude minus the map's world z (default 0)",
    )
    live.add_argument(
        "--end-after-silence",
        type=positive("number of seconds"),
        metavar="S",
        help="with --mavlink-in: end the run once the link has been silent S seconds "
        "(default: wait; Ctrl-C or SIGTERM ends a live run, keeping what it has)",
    )
    live.add_argument(
        "--mavlink-out",
        metavar="CONN",
        help="send the state to an autopilot over this pymavlink connection string "
        "(udpout:127.0.0.1:14550, tcp:HOST:PORT, a serial device)",
    )
    live.add_argument(
        "--mavlink-message",
        choices=("gps_input", "odometry"),
        help="GPS_INPUT (WGS84 for the autopilot's MAVLink GPS driver) or ODOMETRY (PX4's "
        "external vision, local NED) (default gps_input)",
    )
    live.add_argument(
        "--out-rate",
        type=positive("rate in Hz"),
        metavar="HZ",
        help="states sent per second of sensor time (default 10)",
    )
    live.add_argument(
        "--json-out",
        metavar="HOST:PORT",
        help="also send each state as a JSON object over UDP",
    )

    output = nav.add_argument_group("output")
    output.add_argument("--out", type=Path, required=True, help="run folder to write")
    output.add_argument(
        "--rrd",
        nargs="?",
        const="",
        default=None,
        metavar="FILE",
        help="write a Rerun recording (FILE, or RUN/replay.rrd without one; open it with "
        "geonav replay RUN); with --live also a viewer's address "
        "(rerun+http://HOST:9876/proxy) to watch the run as it flies",
    )
    output.add_argument("--overwrite", action="store_true", help="replace an existing RUN")
    nav.set_defaults(func=_cmd_nav)
