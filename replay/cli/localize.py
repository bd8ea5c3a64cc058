"""`geonav localize`: the localizer alone on a flight's camera frames.

Takes ``--config FILE`` (its ``[localize]`` table, `replay.cli.settings.LocalizeSettings`)
and writes the resolved settings as RUN/config.toml.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from replay.cli.args import angles, positive_int, progress
from replay.cli.configfile import CONFIG_TOML, Section

if TYPE_CHECKING:
    from replay.cli.settings import LocalizeSettings


def _settings() -> type[LocalizeSettings]:
    from replay.cli.settings import LocalizeSettings

    return LocalizeSettings


LOCALIZE = Section("localize", _settings)


def _cmd_localize(args: argparse.Namespace) -> None:
    from geonav.errors import InputError
    from replay.flight.photos import read_photo_table
    from replay.runs.localize import localize_flight
    from replay.runs.photos import localize_photos

    s = LOCALIZE.resolve(args)
    if args.prior == "gnss" and read_photo_table(args.flight) is not None:
        if s.method != "kernel":
            raise InputError(f"--method {s.method}: a photo set is localized with the kernel")
        out = localize_photos(
            args.map,
            args.flight,
            args.out,
            prior_sigma_m=3.0 if args.prior_sigma is None else args.prior_sigma,
            config=s.localizer,
            threads=s.threads,
            overwrite=args.overwrite,
            progress=progress(args),
        )
        LOCALIZE.write(Path(out) / CONFIG_TOML, s)
        print(out)
        return
    out = localize_flight(
        args.map,
        args.flight,
        args.out,
        method=s.method,
        prior_tum=args.prior,
        prior_sigma_m=args.prior_sigma,
        config=s.localizer,
        threads=s.threads,
        every=s.every,
        max_frames=s.max_frames,
        tolerant=s.tolerant,
        overwrite=args.overwrite,
        progress=progress(args),
    )
    LOCALIZE.write(Path(out) / CONFIG_TOML, s)
    print(out)


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `localize` to the `geonav` subcommands."""
    loc = sub.add_parser(
        "localize",
        parents=[common],
        help="the localizer alone on a flight's camera frames",
        description="Localize every camera frame against the map on its own (paper "
        "section V): the window is centred on the true station, or on a prior track or the "
        "GNSS. Writes RUN/frames.jsonl, fixes.csv, trajectory.tum, run.json, config.toml and, "
        "with ground truth, metrics.json.",
    )
    inputs = loc.add_argument_group("inputs")
    inputs.add_argument("--map", type=Path, required=True, help="reference map with codes")
    inputs.add_argument("--flight", type=Path, required=True, help="flight folder (holds mav0/)")
    inputs.add_argument(
        "--prior",
        default=None,
        metavar="TRACK.tum|gnss",
        help="centre windows on this TUM track, or on the flight's GNSS (gnss0), not the "
        "truth; for a photo set (geonav import photos), gnss localizes each photo around its "
        "GPS position and gimbal yaw and writes RUN/photos.csv and photos.geojson",
    )
    inputs.add_argument(
        "--prior-sigma",
        type=float,
        default=None,
        metavar="M",
        help="the prior's horizontal standard deviation, m: the search spans +-3 sigma along "
        "the path (default: the window alone; 3 for a photo set)",
    )
    LOCALIZE.option(
        inputs, "--tolerant", key="tolerant", action="store_true", help="skip unreadable frames"
    )
    algo = loc.add_argument_group("algorithm")
    LOCALIZE.add_config_option(algo)
    LOCALIZE.option(
        algo,
        "--method",
        key="method",
        choices=("kernel", "nid"),
        help="kernel (the paper's) or nid (MI baseline) (default: %(default)s)",
    )
    LOCALIZE.option(
        algo,
        "--window",
        key="localizer.window_half_m",
        type=float,
        help="window half length, m (default: %(default)s)",
    )
    LOCALIZE.option(
        algo,
        "--reject-sigma",
        key="localizer.reject_sigma_m",
        type=float,
        help="reject when sigma_x or sigma_y exceeds this, m (default: %(default)s)",
    )
    LOCALIZE.option(
        algo,
        "--no-heading",
        key="localizer.heading",
        action="store_false",
        help="skip the heading search",
    )
    LOCALIZE.option(
        algo,
        "--heading-angles",
        key="localizer.heading_angles_deg",
        type=angles,
        metavar="DEG,...",
        help="rotations of the live image tried by the heading search, deg (default: the "
        "paper's -5..5 in 1 deg steps; -4,-2,0,2,4 halves the time)",
    )
    LOCALIZE.option(
        algo, "--every", key="every", type=positive_int, help="localize every n-th frame"
    )
    LOCALIZE.option(
        algo,
        "--max-frames",
        key="max_frames",
        type=positive_int,
        help="stop after this many frames",
    )
    LOCALIZE.option(
        algo,
        "--threads",
        key="threads",
        type=positive_int,
        help="encoder threads (default: %(default)s)",
    )
    output = loc.add_argument_group("output")
    output.add_argument("--out", type=Path, required=True, help="run folder to write")
    output.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    loc.set_defaults(func=_cmd_localize)
