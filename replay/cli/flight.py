"""`geonav flight info | tum`: check a flight folder, export its ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from replay.cli.args import Parser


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


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `flight info` and `flight tum` to the `geonav` subcommands."""
    fl = sub.add_parser("flight", help="flight folders (EuRoC layout)", parents=[common])
    fsub = fl.add_subparsers(dest="flight_command", required=True, parser_class=Parser)
    info = fsub.add_parser(
        "info", parents=[common], help="validate a flight and print its streams as JSON"
    )
    tum = fsub.add_parser(
        "tum",
        parents=[common],
        help="export the ground truth as a TUM trajectory (what evo reads)",
    )
    for p in (info, tum):
        inputs = p.add_argument_group("inputs")
        inputs.add_argument("flight", type=Path, help="flight folder (holds mav0/)")
        inputs.add_argument(
            "--tolerant",
            action="store_true",
            help="mark bad rows and frames and skip them instead of refusing",
        )
    tum.add_argument_group("output").add_argument(
        "--out", type=Path, required=True, help="output .tum file"
    )
    info.set_defaults(func=_cmd_flight_info)
    tum.set_defaults(func=_cmd_flight_tum)
