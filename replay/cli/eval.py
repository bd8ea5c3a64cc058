"""`geonav eval`: metrics, reports and plots of runs; ``--pairs``: across dates."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from replay.cli.args import add_gsd_option, positive, positive_int, progress


def _cmd_eval(args: argparse.Namespace) -> None:
    from geonav.errors import InputError
    from replay.runs.report import METRICS, REPORT, evaluate_run, evaluate_runs

    if args.pairs is not None:
        if args.runs:
            raise InputError("geonav eval: give RUN folders or --pairs DIR, not both")
        if args.out is None:
            raise InputError("geonav eval --pairs: --out OUT is required")
        _cmd_eval_pairs(args)
        return
    if not args.runs:
        raise InputError("geonav eval: expected RUN folders, or --pairs DIR")
    if len(args.runs) == 1 and args.out is None:
        evaluate_run(args.runs[0], args.flight)
        print(args.runs[0] / METRICS)
        print(args.runs[0] / REPORT)
        return
    evaluate_runs(args.runs, args.out, args.flight)
    out = args.out if args.out is not None else args.runs[0].parent
    print(out / REPORT)


def _cmd_eval_pairs(args: argparse.Namespace) -> None:
    from replay.runs.cross_date import REPORT, RESULTS, evaluate_pairs

    kinds = tuple(k.strip().replace("-", "_") for k in args.nav.split(",") if k.strip())
    result = evaluate_pairs(
        args.pairs,
        args.out,
        encoders=tuple(e.strip() for e in args.encoders.split(",") if e.strip()),
        preset=args.preset,
        epochs=args.epochs,
        gsd_m=args.gsd,
        seed=args.seed,
        input_norm=args.input_norm,
        code_dim=args.code_dim,
        navigate=() if args.no_nav else kinds,
        altitude_m=args.altitude,
        spacing_m=args.spacing,
        lateral_m=args.lateral,
        progress=progress(args),
    )
    for enc, o in result["overall"].items():
        c, s, r = o["cross_date"], o["same_date"], o["cross_date_as_shipped"]
        print(
            f"{enc}: across dates {100 * c['success_rate']:.1f}% accepted, RMSE "
            f"{c['rmse_m']:.2f} m (B as shipped, unregistered: {100 * r['success_rate']:.1f}%, "
            f"{r['rmse_m']:.2f} m); same date {100 * s['success_rate']:.1f}%, {s['rmse_m']:.2f} m"
        )
        for key, label in (
            ("nav_cross_date", "across dates, no start"),
            ("nav_cross_date_start", "across dates, start +-10 m"),
            ("nav_wrong_map", "over the wrong map"),
            ("nav_same_date", "same date"),
        ):
            if key in o:
                n = o[key]
                print(
                    f"{enc}: navigation online {label}: {n['rmse_m']:.2f} m "
                    f"(NEES {n['nees_mean']:.2f}, {n['fixes_used']} of {n['frames']} fixes used)"
                )
    print(args.out / RESULTS)
    print(args.out / REPORT)


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `eval` to the `geonav` subcommands."""
    ev = sub.add_parser(
        "eval",
        parents=[common],
        help="metrics.json, report.md and plots of runs",
        description="Evaluate runs against the flight's ground truth: RUN/metrics.json, "
        "RUN/report.md with the paper's Tables I and II recomputed beside the published "
        "numbers, and PNG plots. Several runs (one per lighting condition, say) make one "
        "table in OUT/report.md. With --pairs DIR (A/ and B/ holding images of the same "
        "places on two dates, as LEVIR-CD): for every pair, a map from A, each encoder "
        "trained on it, flights from B (co-registered onto A by phase correlation, and as "
        "it ships) and from A, the localizer alone on each and the navigator online on B "
        "(co-registered; without and with a start pose, and over the wrong map: --nav) and "
        "A unless --no-nav; "
        "OUT/report.md and OUT/cross_date.json hold success and RMSE per place and "
        "overall, across dates beside the same date, and the fixes' NEES.",
    )
    inputs = ev.add_argument_group("inputs")
    inputs.add_argument("runs", type=Path, nargs="*", metavar="RUN", help="run folders")
    inputs.add_argument(
        "--flight", type=Path, default=None, help="flight folder (default: the run's own)"
    )
    inputs.add_argument(
        "--pairs",
        type=Path,
        default=None,
        metavar="DIR",
        help="evaluate across dates on the image pairs DIR/A/NAME, DIR/B/NAME (or "
        "DIR/PLACE/im1.png, im2.png, the older date first)",
    )
    add_gsd_option(inputs)
    flight = ev.add_argument_group("flight geometry (with --pairs)")
    flight.add_argument(
        "--altitude",
        type=positive("altitude in metres"),
        default=40.0,
        help="with --pairs: altitude of the maps and flights, m (default: %(default)s)",
    )
    flight.add_argument(
        "--spacing",
        type=positive("grid step in metres"),
        default=0.5,
        help="with --pairs: reference grid step along and across the path, m "
        "(default: %(default)s)",
    )
    flight.add_argument(
        "--lateral",
        type=positive("lateral extent in metres"),
        default=5.0,
        help="with --pairs: reference grid's lateral extent either side of the path, m "
        "(default: %(default)s)",
    )
    algo = ev.add_argument_group("algorithm (with --pairs)")
    algo.add_argument(
        "--encoders",
        default="ae,pca",
        help="with --pairs: encoders to train and compare (default: %(default)s)",
    )
    algo.add_argument(
        "--preset",
        default="cpu",
        metavar="PRESET",
        help="with --pairs: autoencoder preset, a name in geonav.codes.autoencoder.PRESETS "
        "(default: %(default)s)",
    )
    algo.add_argument(
        "--epochs",
        type=positive_int,
        default=None,
        help="with --pairs: override the preset's epochs",
    )
    algo.add_argument("--seed", type=int, default=0, help="with --pairs: flight seed")
    algo.add_argument(
        "--input-norm",
        choices=["unit", "lcn", "grad"],
        default=None,
        help="with --pairs: every encoder's input preprocessing (default: each one's own)",
    )
    algo.add_argument(
        "--code-dim",
        type=positive_int,
        default=None,
        help="with --pairs: every encoder's code length (default: each one's own)",
    )
    algo.add_argument(
        "--nav",
        default="none,start",
        metavar="KINDS",
        help="with --pairs: navigations of the flights across dates, some of none (no "
        "start pose), start (a start pose +-10 m), wrong-map (the next place's B over "
        "this place's map); the flight over A is navigated with them (default: %(default)s)",
    )
    algo.add_argument(
        "--no-nav",
        action="store_true",
        help="with --pairs: the localizer alone only, without navigating the flights",
    )
    output = ev.add_argument_group("output")
    output.add_argument(
        "--out", type=Path, default=None, help="folder of the combined report (several runs)"
    )
    ev.set_defaults(func=_cmd_eval)
