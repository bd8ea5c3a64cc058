"""`geonav render`: one nadir view of an orthophoto, for debugging."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from replay.cli.args import at, positive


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


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `render` to the `geonav` subcommands."""
    from geonav.imaging.lighting import CONDITIONS

    render = sub.add_parser(
        "render",
        parents=[common],
        help="render one nadir view (for debugging)",
        description="Render one 320x160 greyscale nadir view of the orthophoto for a camera at "
        "X, Y (orthophoto CRS units), heading YAW_DEG (counter-clockwise from east) and "
        "altitude above ground. A view wholly off the orthophoto is refused.",
    )
    inputs = render.add_argument_group("inputs")
    inputs.add_argument(
        "--ortho", type=Path, required=True, help="GeoTIFF, or PNG/JPEG/BMP + world file"
    )
    inputs.add_argument(
        "--ortho-crs",
        default=None,
        metavar="CRS",
        help="CRS of an orthophoto whose file has none (EPSG code, WKT, PROJ)",
    )
    algo = render.add_argument_group("algorithm")
    algo.add_argument(
        "--at",
        type=at,
        required=True,
        metavar="X,Y,YAW_DEG",
        help="camera position in the orthophoto's CRS and heading in degrees",
    )
    algo.add_argument(
        "--altitude",
        type=positive("altitude in metres"),
        default=40.0,
        help="camera height above ground, metres (default: %(default)s)",
    )
    algo.add_argument(
        "--condition",
        choices=CONDITIONS,
        default=None,
        help="render as a live view under this lighting, with sensor effects",
    )
    algo.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default: 0)")
    output = render.add_argument_group("output")
    output.add_argument("--out", type=Path, required=True, help="output PNG")
    render.set_defaults(func=_cmd_render)
