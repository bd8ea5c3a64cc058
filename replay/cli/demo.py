"""`geonav demo`: the whole pipeline end to end on the procedural world."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from replay.cli.args import count, positive, progress, size


def _cmd_demo(args: argparse.Namespace) -> None:
    from geonav.localize.calibration import CALIBRATION_VIEWS
    from replay.runs.demo import run_demo

    summary = run_demo(
        args.out,
        size_m=args.size_m,
        seed=args.seed,
        progress=progress(args),
        encoder=args.encoder,
        train_epochs=args.epochs,
        train_views=args.train_views,
        train_steps=args.train_steps,
        calibration_views=(
            CALIBRATION_VIEWS if args.calibration_views is None else args.calibration_views
        ),
        path_m=args.path_m,
    )
    print(summary)


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `demo` to the `geonav` subcommands."""
    demo = sub.add_parser(
        "demo",
        parents=[common],
        help="run the pipeline end to end on the procedural world",
        description="Procedural world -> reference map -> its encoder (the cpu autoencoder, "
        "or --encoder pca) -> its cross-date fix error model, fitted on two procedural "
        "worlds of other seeds -> flights at noon and in the evening, and at noon over "
        "the world's other date (navigated under that model) -> the localizer alone and "
        "navigation online and offline -> report, headline table and Rerun recordings; "
        "prints where everything is.",
    )
    algo = demo.add_argument_group("algorithm")
    algo.add_argument(
        "--size-m",
        type=size,
        default=(600.0, 400.0),
        metavar="WxH",
        help="world extent in metres (default: 600x400)",
    )
    algo.add_argument("--seed", type=int, default=0, help="world seed (default: %(default)s)")
    algo.add_argument(
        "--path-m",
        type=positive("metres"),
        default=330.0,
        help="length of the planned path the map covers, m (default: %(default)s)",
    )
    algo.add_argument(
        "--encoder",
        choices=["ae", "pca"],
        default="ae",
        help="the map's encoder: the cpu autoencoder (better than PCA on this procedural "
        "world) or PCA on edges (geonav map train's default on a corridor map) (default: "
        "%(default)s)",
    )
    algo.add_argument(
        "--epochs", type=int, default=2, help="with --encoder ae: epochs (default: %(default)s)"
    )
    algo.add_argument(
        "--train-views",
        type=int,
        default=6000,
        help="with --encoder ae: views it is fitted on (default: %(default)s)",
    )
    algo.add_argument(
        "--train-steps",
        type=int,
        default=25,
        help="with --encoder ae: most steps; the held-out score picks the best "
        "(default: %(default)s)",
    )
    algo.add_argument(
        "--calibration-views",
        type=count,
        default=None,
        help="live views that calibrate the fix covariance; 0 skips it (default: 1000)",
    )
    output = demo.add_argument_group("output")
    output.add_argument(
        "--out", type=Path, default=Path("demo_out"), help="output folder (default: %(default)s)"
    )
    demo.set_defaults(func=_cmd_demo)
