"""`geonav sim flight`: a simulated flight along a map's path (EuRoC layout).

Takes ``--config FILE``: its ``[sim.flight]`` table is `replay.sim.flight.SimConfig`
(``[sim.flight.trajectory]`` its `TrajectoryConfig`; the trajectory's altitude, heading
and seed come from the map and the table's own seed).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from replay.cli.args import Parser, non_negative, positive, progress
from replay.cli.configfile import Section

if TYPE_CHECKING:
    from replay.sim.flight import SimConfig


def _sim_config() -> type[SimConfig]:
    from replay.sim.flight import SimConfig

    return SimConfig


FLIGHT = Section("sim.flight", _sim_config)


def _cmd_sim_flight(args: argparse.Namespace) -> None:
    from geonav.errors import InputError
    from replay.sim.flight import simulate_flight

    # Live views from another orthophoto are that date's own light, unless told otherwise.
    cfg = FLIGHT.resolve(args, {"condition": None} if args.live_ortho is not None else None)
    camera = None
    if args.camera is not None:
        from replay.flight.format import live_camera
        from replay.flight.reader import read_camera_yaml

        camera = live_camera(*read_camera_yaml(args.camera))
    try:
        out = simulate_flight(
            args.map,
            args.out,
            cfg,
            live_ortho=args.live_ortho,
            overwrite=args.overwrite,
            progress=progress(args),
            camera=camera,
            flight_path=args.path,
        )
    except ValueError as exc:  # stations outside the map's path
        raise InputError(f"geonav sim flight: {exc}") from None
    print(out)


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `sim flight` to the `geonav` subcommands."""
    from geonav.imaging.lighting import CONDITIONS
    from replay.sim.imu import IMU_PRESETS

    sim = sub.add_parser("sim", help="simulation", parents=[common])
    ssub = sim.add_subparsers(dest="sim_command", required=True, parser_class=Parser)
    simf = ssub.add_parser(
        "flight",
        parents=[common],
        help="simulate a flight along a map's path (EuRoC layout)",
        description="A smooth multirotor flight along the map's planned path: IMU at 200 Hz "
        "(the exact derivative of the trajectory plus noise and bias random walk of a MEMS "
        "preset), barometer at 25 Hz, gimballed nadir camera at 10 Hz rendered under a "
        "lighting condition or from another orthophoto, and ground truth.",
    )
    inputs = simf.add_argument_group("inputs")
    inputs.add_argument("--map", type=Path, required=True, help="map folder (geonav map build)")
    inputs.add_argument(
        "--live-ortho",
        type=Path,
        default=None,
        metavar="ORTHO2",
        help="render the live views from this orthophoto (another date)",
    )
    inputs.add_argument(
        "--path",
        type=Path,
        default=None,
        help="fly this planned path over the map instead of the map's own (a waypoint "
        "file as geonav map build takes): a flight off the map's path, or across an area "
        "map; stations are along it",
    )
    algo = simf.add_argument_group("algorithm")
    FLIGHT.add_config_option(algo)
    FLIGHT.option(
        algo,
        "--condition",
        key="condition",
        choices=CONDITIONS,
        help="lighting of the live views (default: noon; none with --live-ortho)",
    )
    FLIGHT.option(algo, "--seed", key="seed", type=int, help="seed (default: %(default)s)")
    FLIGHT.option(
        algo,
        "--imu-noise",
        key="imu_preset",
        choices=sorted(IMU_PRESETS),
        help="IMU noise preset; none for a perfect IMU (default: %(default)s)",
    )
    FLIGHT.option(
        algo,
        "--speed",
        key="trajectory.cruise_speed_mps",
        type=positive("speed in m/s"),
        help="cruise speed, m/s (default: the simulator's, %(default)s: not a whole number "
        "of grid steps per frame)",
    )
    FLIGHT.option(
        algo,
        "--altitude-wobble",
        key="trajectory.altitude_wobble_m",
        type=non_negative,
        help="largest smooth deviation from the map's altitude, m (default: the simulator's, "
        "%(default)s)",
    )
    FLIGHT.option(
        algo,
        "--duration",
        key="trajectory.duration_s",
        type=positive("duration in seconds"),
        help="stop after this many seconds (default: the whole path)",
    )
    FLIGHT.option(
        algo,
        "--start-m",
        key="trajectory.start_station_m",
        type=non_negative,
        help="station of the start hover along the path, m (default: %(default)s)",
    )
    FLIGHT.option(
        algo,
        "--end-m",
        key="trajectory.end_station_m",
        type=non_negative,
        help="station of the end hover, m (default: the path's end)",
    )
    FLIGHT.option(
        algo,
        "--hand-held",
        key="hand_held_s",
        type=non_negative,
        metavar="SECONDS",
        help="start with this many seconds of the vehicle carried and shaken by hand "
        "(accelerations of ~3 m/s^2, rotations up to 1 rad/s; at least 2 s; default: none)",
    )
    FLIGHT.option(
        algo,
        "--imu-mount",
        key="imu_mount",
        metavar="MOUNT",
        help="how the IMU sits in the body: flu, x-up, x-down, y-up, y-down, z-down, or "
        "ROLL,PITCH,YAW in degrees (written as imu0's T_BS; default: %(default)s)",
    )
    FLIGHT.option(
        algo,
        "--gyro-bias",
        key="gyro_bias_radps",
        type=non_negative,
        metavar="RADPS",
        help="turn-on gyro bias sigma per axis, rad/s (default: the IMU preset's)",
    )
    FLIGHT.option(
        algo,
        "--accel-bias",
        key="accel_bias_mps2",
        type=non_negative,
        metavar="MPS2",
        help="turn-on accelerometer bias sigma per axis, m/s^2 (default: the IMU preset's)",
    )
    FLIGHT.option(
        algo,
        "--no-sensor-effects",
        key="sensor_effects",
        action="store_false",
        help="no camera noise, blur, vignetting or JPEG",
    )
    simf.add_argument(
        "--camera",
        type=Path,
        metavar="CALIB.yaml",
        help="render through this camera: cam0/sensor.yaml's keys (resolution, intrinsics, "
        "distortion_model radial-tangential or equidistant, distortion_coefficients, T_BS) "
        "and camera_mount (gimbal_nadir or fixed; default: the map's camera, gimballed)",
    )
    output = simf.add_argument_group("output")
    output.add_argument("--out", type=Path, required=True, help="flight folder to write")
    output.add_argument("--overwrite", action="store_true", help="replace an existing FLIGHT")
    simf.set_defaults(func=_cmd_sim_flight)
