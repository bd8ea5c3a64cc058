"""The `geonav` command: a thin argparse layer over plain functions.

Exit codes: 0 success, 2 bad input (one line naming the file and what was
expected), 1 anything else.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from geonav.errors import GeonavError, InputError

logger = logging.getLogger("geonav")


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _positive(name: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected a number for {name}, got {text!r}"
            ) from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"expected a positive {name}, got {text!r}")
        return value

    return parse


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return value


def _at(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        x, y, yaw = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected X,Y,YAW_DEG (three numbers), got {text!r}"
        ) from None
    if not all(math.isfinite(v) for v in (x, y, yaw)):
        raise argparse.ArgumentTypeError(f"expected finite X,Y,YAW_DEG, got {text!r}")
    return x, y, yaw


def _size(text: str) -> tuple[float, float]:
    try:
        w, h = (float(p) for p in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in metres, got {text!r}") from None
    if not (math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0):
        raise argparse.ArgumentTypeError(f"expected positive WIDTHxHEIGHT, got {text!r}")
    return w, h


def _heading(text: str) -> float | None:
    if text == "tangent":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'tangent' or degrees, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected finite degrees, got {text!r}")
    return value


def _progress(args: argparse.Namespace) -> bool:
    return not args.quiet and sys.stderr.isatty()


# -- commands -----------------------------------------------------------------------------------


def _cmd_world_synth(args: argparse.Namespace) -> None:
    from geonav.world.build import write_world

    files = write_world(
        args.out, size_m=args.size_m, seed=args.seed, epoch=args.epoch, gsd_m=args.gsd
    )
    print(f"orthophoto   {files.ortho}")
    print(f"height layer {files.height}")
    print(f"planned path {files.path}")


def _cmd_render(args: argparse.Namespace) -> None:
    from geonav.imaging.render import render_view

    written = render_view(
        ortho_path=args.ortho,
        at_crs=(args.at[0], args.at[1]),
        yaw_deg=args.at[2],
        altitude_m=args.altitude,
        out=args.out,
        condition=args.condition,
        ortho_crs=args.ortho_crs,
        seed=args.seed,
    )
    print(written)


def _cmd_map_build(args: argparse.Namespace) -> None:
    from geonav.refmap.grid import GridConfig
    from geonav.refmap.store import build_map

    out = build_map(
        args.ortho,
        args.path,
        args.out,
        altitude_m=args.altitude,
        grid_config=GridConfig(
            spacing_m=args.spacing, lateral_m=args.lateral, heading_deg=args.heading
        ),
        ortho_crs=args.ortho_crs,
        cache_views=args.cache,
        overwrite=args.overwrite,
        progress=_progress(args),
    )
    print(out)


def _cmd_sim_flight(args: argparse.Namespace) -> None:
    from replay.sim.flight import SimConfig, simulate_flight
    from replay.sim.trajectory import TrajectoryConfig

    condition = args.condition
    if condition is None and args.live_ortho is None:
        condition = "noon"
    try:
        cfg = SimConfig(
            trajectory=TrajectoryConfig(
                **({} if args.speed is None else {"cruise_speed_mps": args.speed}),
                **(
                    {}
                    if args.altitude_wobble is None
                    else {"altitude_wobble_m": args.altitude_wobble}
                ),
                duration_s=args.duration,
                start_station_m=args.start_m,
                end_station_m=args.end_m,
            ),
            imu_preset=args.imu_noise,
            condition=condition,
            sensor_effects=not args.no_sensor_effects,
            seed=args.seed,
        )
    except ValueError as exc:  # the options do not make a flight
        raise InputError(f"geonav sim flight: {exc}") from None
    try:
        out = simulate_flight(
            args.map,
            args.out,
            cfg,
            live_ortho=args.live_ortho,
            overwrite=args.overwrite,
            progress=_progress(args),
        )
    except ValueError as exc:  # stations outside the map's path
        raise InputError(f"geonav sim flight: {exc}") from None
    print(out)


def _cmd_import(args: argparse.Namespace) -> None:
    from replay.flight.import_bag import import_bag
    from replay.flight.import_ulog import import_ulog

    if args.kind == "ulog":
        out = import_ulog(args.source, args.out, overwrite=args.overwrite, progress=_progress(args))
    else:
        out = import_bag(
            args.source,
            args.out,
            imu_topic=args.imu_topic,
            image_topic=args.image_topic,
            gnss_topic=args.gnss_topic,
            pressure_topic=args.pressure_topic,
            overwrite=args.overwrite,
            progress=_progress(args),
        )
    print(out)


def _cmd_flight_info(args: argparse.Namespace) -> None:
    import json

    from replay.flight.reader import Flight

    flight = Flight.open(args.flight, tolerant=args.tolerant)
    print(json.dumps(flight.summary(), indent=2))


def _cmd_flight_tum(args: argparse.Namespace) -> None:
    from replay.flight.format import FlightLogError
    from replay.flight.reader import Flight
    from replay.flight.tum import write_tum

    flight = Flight.open(args.flight, tolerant=args.tolerant)
    gt = flight.read_ground_truth()
    if gt is None:
        raise FlightLogError(f"{args.flight}: has no ground truth (state_groundtruth_estimate0)")
    print(
        write_tum(
            args.out,
            gt.t_ns,
            gt.world_t_body,
            gt.world_quat_wxyz_body,
            comment=f"ground truth of {args.flight}",
        )
    )


def _cmd_map_train(args: argparse.Namespace) -> None:
    from geonav.localize.calibration import CALIBRATION_VIEWS
    from geonav.map_train import train_map

    print(
        train_map(
            args.map,
            encoder_kind=args.encoder,
            preset=args.preset,
            epochs=args.epochs,
            code_dtype=args.code_dtype,
            workdir=args.workdir,
            resume=args.resume,
            device=args.device,
            threads=args.threads,
            progress=_progress(args),
            input_norm=args.input_norm,
            code_dim=args.code_dim,
            calibration_views=(
                CALIBRATION_VIEWS if args.calibration_views is None else args.calibration_views
            ),
        )
    )


def _cmd_map_calibrate(args: argparse.Namespace) -> None:
    from geonav.localize.calibration import CALIBRATION_VIEWS
    from geonav.map_train import calibrate_map

    views = CALIBRATION_VIEWS if args.views is None else args.views
    cal = calibrate_map(
        args.map, views=views, altitude_spread_m=args.altitude_spread, threads=args.threads
    )
    assert cal is not None  # noqa: S101 (strict)
    view = (
        f"{cal.view_fraction:.2f} over {cal.view_length_m:.2f} m"
        if cal.view_fraction > 0
        else "none"
    )
    print(
        f"{args.map}: {cal.accepted}/{cal.views} fixes accepted, covariance scale "
        f"{cal.cov_scale:.4g}, heading variance scale {cal.yaw_var_scale:.3g} "
        f"({cal.yaw_var_scale_given_altitude:.3g} given the altitude error, "
        f"{math.degrees(cal.yaw_per_altitude_rad_per_m):.2f} deg/m); error model: "
        f"beta {cal.coloured_fraction:.2f}, decorrelation {cal.decorrelation_along_per_m:.2f} "
        f"/m along, {cal.decorrelation_cross_per_m:.1f} /m across, view part {view}"
    )


def _cmd_demo(args: argparse.Namespace) -> None:
    from geonav.localize.calibration import CALIBRATION_VIEWS
    from replay.runs.demo import run_demo

    summary = run_demo(
        args.out,
        size_m=args.size_m,
        seed=args.seed,
        progress=_progress(args),
        train_epochs=args.epochs,
        train_views=args.train_views,
        train_steps=args.train_steps,
        calibration_views=(
            CALIBRATION_VIEWS if args.calibration_views is None else args.calibration_views
        ),
        path_m=args.path_m,
    )
    print(summary)


# -- parser -------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the `geonav` command."""
    # -v/-q work before or after the command: the subcommands' copies leave the
    # top-level defaults alone (argparse.SUPPRESS) unless given.
    common = _Parser(add_help=False)
    common.add_argument(
        "-v", "--verbose", action="count", default=argparse.SUPPRESS, help="more log output"
    )
    common.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        default=argparse.SUPPRESS,
        help="no progress bars or info logs",
    )

    p = _Parser(
        prog="geonav",
        description="GPS-denied UAV navigation against a satellite orthophoto. "
        "X, Y are in the orthophoto's own CRS units; yaw in degrees, counter-clockwise "
        "from east.",
    )
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars or info logs")
    ortho_args = _Parser(add_help=False)
    ortho_args.add_argument(
        "--ortho", type=Path, required=True, help="GeoTIFF, or PNG/JPEG/BMP + world file"
    )
    ortho_args.add_argument(
        "--ortho-crs",
        default=None,
        metavar="CRS",
        help="CRS of an orthophoto whose file has none (EPSG code, WKT, PROJ)",
    )
    ortho_args.add_argument(
        "--altitude",
        type=_positive("altitude in metres"),
        default=40.0,
        help="camera height above ground, metres (default: %(default)s)",
    )

    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    world = sub.add_parser("world", help="procedural worlds", parents=[common])
    wsub = world.add_subparsers(dest="world_command", required=True, parser_class=_Parser)
    synth = wsub.add_parser(
        "synth",
        parents=[common],
        help="write a seeded procedural orthophoto (GeoTIFF), its height layer and a path",
        description="Write WORLD.tif (RGB, UTM 34N, 0.15 m/px by default), WORLD.height.tif "
        "(metres above ground, for cast shadows) and WORLD.path.csv (a planned path, x,y in "
        "the orthophoto's CRS).",
    )
    synth.add_argument("--out", type=Path, required=True, help="output GeoTIFF, e.g. world.tif")
    synth.add_argument(
        "--size-m",
        type=_size,
        default=(600.0, 400.0),
        metavar="WxH",
        help="extent east x north in metres (default: 600x400)",
    )
    synth.add_argument("--seed", type=int, default=0, help="layout seed (default: %(default)s)")
    synth.add_argument(
        "--epoch",
        type=int,
        default=0,
        help="another date of the same place: 0 is the base, 1, 2, ... change "
        "crops, cars and some buildings (default: %(default)s)",
    )
    synth.add_argument(
        "--gsd",
        type=_positive("ground sampling distance"),
        default=0.15,
        help="metres per pixel (default: %(default)s)",
    )
    synth.set_defaults(func=_cmd_world_synth)

    from geonav.imaging.appearance import CONDITIONS

    render = sub.add_parser(
        "render",
        parents=[common, ortho_args],
        help="render one nadir view (for debugging)",
        description="Render one 320x160 greyscale nadir view of the orthophoto for a camera at "
        "X, Y (orthophoto CRS units), heading YAW_DEG (counter-clockwise from east) and "
        "altitude above ground.",
    )
    render.add_argument(
        "--at",
        type=_at,
        required=True,
        metavar="X,Y,YAW_DEG",
        help="camera position in the orthophoto's CRS and heading in degrees",
    )
    render.add_argument("--out", type=Path, required=True, help="output PNG")
    render.add_argument(
        "--condition",
        choices=CONDITIONS,
        default=None,
        help="render as a live view under this lighting, with sensor effects",
    )
    render.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default: 0)")
    render.set_defaults(func=_cmd_render)

    mp = sub.add_parser("map", help="reference maps", parents=[common])
    msub = mp.add_subparsers(dest="map_command", required=True, parser_class=_Parser)
    build = msub.add_parser(
        "build",
        parents=[common, ortho_args],
        help="lay the reference grid along a path and write MAP/",
        description="Lay reference poses every SPACING metres along the path and every SPACING "
        "metres across it out to +-LATERAL (paper III-A: 0.5 m and 5 m give 42 poses per "
        "metre), check every view lies on the orthophoto, and write MAP/manifest.json with "
        "the grid. Views are rendered on demand (or cached with --cache).",
    )
    build.add_argument(
        "--path",
        type=Path,
        required=True,
        help="planned path: GeoJSON LineString (WGS84), KML, GPX, or CSV x,y / lat,lon",
    )
    build.add_argument("--out", type=Path, required=True, help="map folder to write")
    build.add_argument(
        "--spacing",
        type=_positive("spacing in metres"),
        default=0.5,
        help="grid step along and across the path, metres (default: %(default)s)",
    )
    build.add_argument(
        "--lateral",
        type=_non_negative,
        default=5.0,
        help="largest lateral offset, metres (default: %(default)s)",
    )
    build.add_argument(
        "--heading",
        type=_heading,
        default=None,
        metavar="tangent|DEG",
        help="view heading: the path tangent, or constant degrees CCW from east",
    )
    build.add_argument("--cache", action="store_true", help="also render every view to views.npy")
    build.add_argument("--overwrite", action="store_true", help="replace an existing MAP")
    build.set_defaults(func=_cmd_map_build)

    from replay.sim.trajectory import IMU_PRESETS

    sim = sub.add_parser("sim", help="simulation", parents=[common])
    ssub = sim.add_subparsers(dest="sim_command", required=True, parser_class=_Parser)
    simf = ssub.add_parser(
        "flight",
        parents=[common],
        help="simulate a flight along a map's path (EuRoC layout)",
        description="A smooth multirotor flight along the map's planned path: IMU at 200 Hz "
        "(the exact derivative of the trajectory plus noise and bias random walk of a MEMS "
        "preset), barometer at 25 Hz, gimballed nadir camera at 10 Hz rendered under a "
        "lighting condition or from another orthophoto, and ground truth.",
    )
    simf.add_argument("--map", type=Path, required=True, help="map folder (geonav map build)")
    simf.add_argument("--out", type=Path, required=True, help="flight folder to write")
    simf.add_argument(
        "--condition",
        choices=CONDITIONS,
        default=None,
        help="lighting of the live views (default: noon; none with --live-ortho)",
    )
    simf.add_argument(
        "--live-ortho",
        type=Path,
        default=None,
        metavar="ORTHO2",
        help="render the live views from this orthophoto (another date)",
    )
    simf.add_argument("--seed", type=int, default=0, help="seed (default: %(default)s)")
    simf.add_argument(
        "--imu-noise",
        choices=sorted(IMU_PRESETS),
        default="adis16448",
        help="IMU noise preset; none for a perfect IMU (default: %(default)s)",
    )
    simf.add_argument(
        "--speed",
        type=_positive("speed in m/s"),
        default=None,
        help="cruise speed, m/s (default: the simulator's, 4.6: not a whole number of grid "
        "steps per frame)",
    )
    simf.add_argument(
        "--altitude-wobble",
        type=_non_negative,
        default=None,
        help="largest smooth deviation from the map's altitude, m (default: the simulator's, 0.5)",
    )
    simf.add_argument(
        "--duration",
        type=_positive("duration in seconds"),
        default=None,
        help="stop after this many seconds (default: the whole path)",
    )
    simf.add_argument(
        "--start-m",
        type=_non_negative,
        default=0.0,
        help="station of the start hover along the path, m (default: %(default)s)",
    )
    simf.add_argument(
        "--end-m",
        type=_non_negative,
        default=None,
        help="station of the end hover, m (default: the path's end)",
    )
    simf.add_argument(
        "--no-sensor-effects", action="store_true", help="no camera noise, blur, vignetting or JPEG"
    )
    simf.add_argument("--overwrite", action="store_true", help="replace an existing FLIGHT")
    simf.set_defaults(func=_cmd_sim_flight)

    imp = sub.add_parser("import", help="bring real logs into the flight layout", parents=[common])
    isub = imp.add_subparsers(dest="kind", required=True, parser_class=_Parser)
    ulog = isub.add_parser(
        "ulog",
        parents=[common],
        help="a PX4 ULog (.ulg)",
        description="PX4 ULog -> flight folder: sensor_combined IMU (FRD -> FLU), "
        "barometric altitude, GPS as a reference track.",
    )
    bag = isub.add_parser(
        "bag",
        parents=[common],
        help="a ROS 1 bag, ROS 2 bag or MCAP",
        description="ROS bag -> flight folder: sensor_msgs/Imu, Image or CompressedImage, "
        "NavSatFix (reference track), FluidPressure (altitude). Topics are found by message "
        "type; name them when there are several (an empty name skips a stream).",
    )
    for p_ in (ulog, bag):
        p_.add_argument("source", type=Path, help="the log file (or ROS 2 bag folder)")
        p_.add_argument("--out", type=Path, required=True, help="flight folder to write")
        p_.add_argument("--overwrite", action="store_true", help="replace an existing FLIGHT")
        p_.set_defaults(func=_cmd_import)
    for topic in ("imu", "image", "gnss", "pressure"):
        bag.add_argument(
            f"--{topic}-topic",
            default=None,
            metavar="TOPIC",
            help=f"the {topic} topic (default: found by message type)",
        )

    train = msub.add_parser(
        "train",
        parents=[common],
        help="fit the encoder on the map's views and store their codes",
        description="Train the paper's autoencoder (torch) on the map's own reference views, "
        "or fit the PCA baseline; export the encoder (ONNX), encode every reference view "
        "with it and store the codes in MAP (float16, or int8 with a per-vector scale).",
    )
    train.add_argument("map", type=Path, help="map folder (geonav map build)")
    train.add_argument(
        "--preset", default="cpu", help="autoencoder preset: cpu, paper, ... (default: %(default)s)"
    )
    train.add_argument("--epochs", type=int, default=None, help="override the preset's epochs")
    train.add_argument(
        "--encoder",
        choices=["ae", "pca"],
        default="ae",
        help="the autoencoder or the PCA baseline (default: %(default)s)",
    )
    train.add_argument(
        "--input-norm",
        choices=["unit", "lcn", "grad"],
        default=None,
        help="input preprocessing: unit (v / 255), lcn (local contrast), grad (locally "
        "normalised gradient magnitude: edges, for maps years older than the flight) "
        "(default: the preset's for ae, unit for pca)",
    )
    train.add_argument(
        "--code-dim",
        type=int,
        default=None,
        help="code length (default: the preset's for ae, 256 for pca)",
    )
    train.add_argument(
        "--code-dtype",
        choices=["float16", "int8"],
        default="float16",
        help="how codes are stored (default: %(default)s)",
    )
    train.add_argument(
        "--workdir", type=Path, default=None, help="checkpoints (default: MAP.train beside the map)"
    )
    train.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    train.add_argument("--device", default=None, help="cpu or cuda (default: cuda if present)")
    train.add_argument(
        "--threads",
        type=int,
        default=2,
        help="onnxruntime threads when encoding the map (default: %(default)s)",
    )
    train.add_argument(
        "--calibration-views",
        type=_count,
        default=None,
        help="live views that calibrate the fix covariance afterwards (geonav map calibrate); "
        "0 skips it (default: 1000)",
    )
    train.set_defaults(func=_cmd_map_train)

    cal = msub.add_parser(
        "calibrate",
        parents=[common],
        help="(re)calibrate a trained map's fix covariance",
        description="Render live views between the grid points of the map's held-out "
        "stations under the six lighting conditions with sensor effects, taken from up to "
        "--altitude-spread off the map's altitude; localize them as the navigator does and "
        "store in MAP's manifest the covariance scale that makes their NEES right, the "
        "heading variance scale and how the heading errs with the altitude, and the model of "
        "how consecutive fixes' errors correlate (from sequences of views as a flight sees "
        "them, and from pairs of views a few centimetres apart, as at rest). geonav map "
        "train runs this at the "
        "end; run it again after changing the map's codes or to calibrate with more views.",
    )
    cal.add_argument("map", type=Path, help="map folder with codes (geonav map train)")
    cal.add_argument(
        "--views",
        type=_count,
        default=None,
        help="live views at random poses (plus up to 900 in sequences, 300 in turns and "
        "750 in pairs) (default: 1000)",
    )
    cal.add_argument(
        "--altitude-spread",
        type=_non_negative,
        default=None,
        metavar="M",
        help="take the views up to this far above or below the map's altitude, m; 0: at "
        "the map's altitude (default: 0.5, the simulator's altitude wobble)",
    )
    cal.add_argument(
        "--threads", type=int, default=2, help="onnxruntime threads (default: %(default)s)"
    )
    cal.set_defaults(func=_cmd_map_calibrate)

    fl = sub.add_parser("flight", help="flight folders (EuRoC layout)", parents=[common])
    fsub = fl.add_subparsers(dest="flight_command", required=True, parser_class=_Parser)
    tolerant = _Parser(add_help=False)
    tolerant.add_argument(
        "--tolerant",
        action="store_true",
        help="mark bad rows and frames and skip them instead of refusing",
    )
    info = fsub.add_parser(
        "info", parents=[common, tolerant], help="validate a flight and print its streams as JSON"
    )
    info.add_argument("flight", type=Path, help="flight folder (holds mav0/)")
    info.set_defaults(func=_cmd_flight_info)
    tum = fsub.add_parser(
        "tum",
        parents=[common, tolerant],
        help="export the ground truth as a TUM trajectory (what evo reads)",
    )
    tum.add_argument("flight", type=Path, help="flight folder (holds mav0/)")
    tum.add_argument("--out", type=Path, required=True, help="output .tum file")
    tum.set_defaults(func=_cmd_flight_tum)

    demo = sub.add_parser(
        "demo",
        parents=[common],
        help="run the pipeline end to end on the procedural world",
        description="Procedural world -> reference map -> autoencoder (cpu preset) -> "
        "flights at noon and in the evening -> the localizer alone and navigation online "
        "and offline -> report, headline table and Rerun recordings; prints where "
        "everything is.",
    )
    demo.add_argument(
        "--out", type=Path, default=Path("demo_out"), help="output folder (default: %(default)s)"
    )
    demo.add_argument(
        "--size-m",
        type=_size,
        default=(600.0, 400.0),
        metavar="WxH",
        help="world extent in metres (default: 600x400)",
    )
    demo.add_argument("--seed", type=int, default=0, help="world seed (default: %(default)s)")
    demo.add_argument(
        "--epochs", type=int, default=2, help="autoencoder epochs (default: %(default)s)"
    )
    demo.add_argument(
        "--train-views",
        type=int,
        default=6000,
        help="views the autoencoder is fitted on (default: %(default)s)",
    )
    demo.add_argument(
        "--path-m",
        type=_positive("metres"),
        default=330.0,
        help="length of the planned path the map covers, m (default: %(default)s)",
    )
    demo.add_argument(
        "--train-steps",
        type=int,
        default=25,
        help="most autoencoder steps; the held-out score picks the best (default: %(default)s)",
    )
    demo.add_argument(
        "--calibration-views",
        type=_count,
        default=None,
        help="live views that calibrate the fix covariance; 0 skips it (default: 1000)",
    )
    demo.set_defaults(func=_cmd_demo)
    from replay.cli.nav import add_nav_command

    add_nav_command(sub, common)

    from replay.cli.eval import add_commands
    from replay.cli.replay import add_replay_command

    add_commands(sub, common)
    add_replay_command(sub, common)
    return p


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    for name in ("geonav", "factors", "replay"):
        log = logging.getLogger(name)
        log.setLevel(level)
        log.addHandler(handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `geonav` command; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose, args.quiet)
    try:
        args.func(args)
    except InputError as exc:
        sys.stderr.write(f"geonav: error: {exc}\n")
        return 2
    except GeonavError as exc:
        sys.stderr.write(f"geonav: error: {exc}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("geonav: interrupted\n")
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
