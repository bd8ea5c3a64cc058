"""`geonav world synth`: a seeded procedural world (orthophoto, height layer, path)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from replay.cli.args import Parser, positive, size


def _cmd_world_synth(args: argparse.Namespace) -> None:
    from geonav.world.build import write_world

    files = write_world(
        args.out, size_m=args.size_m, seed=args.seed, epoch=args.epoch, gsd_m=args.gsd
    )
    print(f"orthophoto   {files.ortho}")
    print(f"height layer {files.height}")
    print(f"planned path {files.path}")


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `world synth` to the `geonav` subcommands."""
    world = sub.add_parser("world", help="procedural worlds", parents=[common])
    wsub = world.add_subparsers(dest="world_command", required=True, parser_class=Parser)
    synth = wsub.add_parser(
        "synth",
        parents=[common],
        help="write a seeded procedural orthophoto (GeoTIFF), its height layer and a path",
        description="Write WORLD.tif (RGB, UTM 34N, 0.15 m/px by default), WORLD.height.tif "
        "(metres above ground, for cast shadows) and WORLD.path.csv (a planned path, x,y in "
        "the orthophoto's CRS).",
    )
    algo = synth.add_argument_group("algorithm")
    algo.add_argument(
        "--size-m",
        type=size,
        default=(600.0, 400.0),
        metavar="WxH",
        help="extent east x north in metres (default: 600x400)",
    )
    algo.add_argument("--seed", type=int, default=0, help="layout seed (default: %(default)s)")
    algo.add_argument(
        "--epoch",
        type=int,
        default=0,
        help="another date of the same place: 0 is the base, 1, 2, ... change "
        "crops, cars and some buildings (default: %(default)s)",
    )
    algo.add_argument(
        "--gsd",
        type=positive("ground sampling distance"),
        default=0.15,
        help="metres per pixel (default: %(default)s)",
    )
    output = synth.add_argument_group("output")
    output.add_argument("--out", type=Path, required=True, help="output GeoTIFF, e.g. world.tif")
    synth.set_defaults(func=_cmd_world_synth)
