"""`geonav import ulog | bag | photos`: real logs and photo sets into the flight layout."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from replay.cli.args import Parser, progress


def _cmd_import(args: argparse.Namespace) -> None:
    from replay.flight.import_bag import import_bag
    from replay.flight.import_ulog import import_ulog
    from replay.flight.photos import import_photos

    if args.kind == "photos":
        out = import_photos(
            args.source,
            args.out,
            camera_yaml=args.camera,
            metadata_csv=args.metadata,
            gnss_sigma_m=args.gnss_sigma,
            overwrite=args.overwrite,
            progress=progress(args),
        )
    elif args.kind == "ulog":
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
    """Add `import ulog`, `import bag` and `import photos` to the `geonav` subcommands."""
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
    photos = isub.add_parser(
        "photos",
        parents=[common],
        help="a folder of geotagged nadir photos (no IMU)",
        description="Photos -> flight folder for geonav localize --prior gnss: cam0 (the "
        "photos in time order, copied), gnss0 (their EXIF GPS), cam0/photos.csv (DJI XMP "
        "height above take-off, gimbal and flight attitude), and no IMU. The intrinsics come "
        "from the EXIF 35 mm equivalent focal length unless --camera is given.",
    )
    for p in (ulog, bag, photos):
        inputs = p.add_argument_group("inputs")
        if p is photos:
            inputs.add_argument("source", type=Path, help="folder of photos (JPEG, PNG, TIFF)")
            inputs.add_argument(
                "--metadata",
                type=Path,
                metavar="CSV",
                help="per-photo metadata for photos without EXIF (columns file, lat, lon and "
                "optionally datetime_original, exif_gps_alt_m, xmp_RelativeAltitude, "
                "xmp_Gimbal{Yaw,Pitch,Roll}Degree, xmp_Flight{Yaw,Pitch,Roll}Degree, width, "
                "height, focal_mm, focal_35mm, model); it wins over the EXIF",
            )
            inputs.add_argument(
                "--camera",
                type=Path,
                metavar="CALIB.yaml",
                help="the camera's calibration (cam0/sensor.yaml's keys), instead of the EXIF "
                "focal length",
            )
            inputs.add_argument(
                "--gnss-sigma",
                type=float,
                default=2.0,
                metavar="M",
                help="horizontal standard deviation written for the photos' GPS, m (default: "
                "%(default)s, consumer GPS)",
            )
        else:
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
