"""`geonav import ulog | bag`: real logs into the flight layout (EuRoC)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from replay.cli.args import Parser, progress


def _cmd_import(args: argparse.Namespace) -> None:
    from replay.flight.import_bag import import_bag
    from replay.flight.import_ulog import import_ulog

    if args.kind == "ulog":
        out = import_ulog(args.source, args.out, overwrite=args.overwrite, progress=progress(args))
    else:
        out = import_bag(
            args.source,
            args.out,
            imu_topic=args.imu_topic,
            image_topic=args.image_topic,
            gnss_topic=args.gnss_topic,
            pressure_topic=args.pressure_topic,
            overwrite=args.overwrite,
            progress=progress(args),
            camera=args.camera,
        )
    print(out)


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `import ulog` and `import bag` to the `geonav` subcommands."""
    imp = sub.add_parser("import", help="bring real logs into the flight layout", parents=[common])
    isub = imp.add_subparsers(dest="kind", required=True, parser_class=Parser)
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
    for p in (ulog, bag):
        inputs = p.add_argument_group("inputs")
        inputs.add_argument("source", type=Path, help="the log file (or ROS 2 bag folder)")
        if p is bag:
            for topic in ("imu", "image", "gnss", "pressure"):
                inputs.add_argument(
                    f"--{topic}-topic",
                    default=None,
                    metavar="TOPIC",
                    help=f"the {topic} topic (default: found by message type)",
                )
            inputs.add_argument(
                "--camera",
                type=Path,
                metavar="CALIB.yaml",
                help="the camera's calibration (cam0/sensor.yaml's keys, camera_mount); needed "
                "when the bag has no CameraInfo that fits its images, used instead of one",
            )
        output = p.add_argument_group("output")
        output.add_argument("--out", type=Path, required=True, help="flight folder to write")
        output.add_argument("--overwrite", action="store_true", help="replace an existing FLIGHT")
        p.set_defaults(func=_cmd_import)
