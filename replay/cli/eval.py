"""CLI of `geonav localize` and `geonav eval` (registered by `replay.cli.main.build_parser`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def _cmd_localize(args: argparse.Namespace) -> None:
    from geonav.localize.localizer import LocalizerConfig
    from replay.runs.localize import localize_flight

    try:
        angles = tuple(float(a) for a in args.heading_angles.split(","))
        cfg = LocalizerConfig(
            window_half_m=args.window,
            reject_sigma_m=args.reject_sigma,
            heading=not args.no_heading,
            heading_angles_deg=angles,
        )
    except ValueError as exc:
        from geonav.errors import InputError

        raise InputError(f"geonav localize: {exc}") from None
    out = localize_flight(
        args.map,
        args.flight,
        args.out,
        method=args.method,
        prior_tum=args.prior,
        config=cfg,
        threads=args.threads,
        every=args.every,
        max_frames=args.max_frames,
        tolerant=args.tolerant,
        overwrite=args.overwrite,
        progress=not getattr(args, "quiet", False),
    )
    print(out)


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
        navigate=not args.no_nav,
        progress=not getattr(args, "quiet", False),
    )
    for enc, o in result["overall"].items():
        c, s, r = o["cross_date"], o["same_date"], o["cross_date_as_shipped"]
        print(
            f"{enc}: across dates {100 * c['success_rate']:.1f}% accepted, RMSE "
            f"{c['rmse_m']:.2f} m (B as shipped, unregistered: {100 * r['success_rate']:.1f}%, "
            f"{r['rmse_m']:.2f} m); same date {100 * s['success_rate']:.1f}%, {s['rmse_m']:.2f} m"
        )
        if "nav_cross_date" in o:
            nc, ns = o["nav_cross_date"], o["nav_same_date"]
            print(
                f"{enc}: navigation online across dates {nc['rmse_m']:.2f} m (NEES "
                f"{nc['nees_mean']:.2f}); same date {ns['rmse_m']:.2f} m "
                f"(NEES {ns['nees_mean']:.2f})"
            )
    print(args.out / RESULTS)
    print(args.out / REPORT)


def add_commands(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `localize` and `eval` to the `geonav` subcommands."""
    loc = sub.add_parser(
        "localize",
        parents=[common],
        help="the localizer alone on a flight's camera frames",
        description="Localize every camera frame against the map on its own (paper "
        "section V): the window is centred on the true station, or on a prior track. "
        "Writes RUN/frames.jsonl, fixes.csv, trajectory.tum, run.json and, with ground "
        "truth, metrics.json.",
    )
    loc.add_argument("--map", type=Path, required=True, help="reference map with codes")
    loc.add_argument("--flight", type=Path, required=True, help="flight folder (holds mav0/)")
    loc.add_argument("--out", type=Path, required=True, help="run folder to write")
    loc.add_argument(
        "--method",
        choices=("kernel", "nid"),
        default="kernel",
        help="kernel (the paper's) or nid (MI baseline) (default: %(default)s)",
    )
    loc.add_argument(
        "--prior", type=Path, default=None, help="centre windows on this TUM track, not the truth"
    )
    loc.add_argument(
        "--window", type=float, default=4.0, help="window half length, m (default: %(default)s)"
    )
    loc.add_argument(
        "--reject-sigma",
        type=float,
        default=5.0,
        help="reject when sigma_x or sigma_y exceeds this, m (default: %(default)s)",
    )
    loc.add_argument("--no-heading", action="store_true", help="skip the heading search")
    loc.add_argument(
        "--heading-angles",
        default="-5,-4,-3,-2,-1,0,1,2,3,4,5",
        metavar="DEG,...",
        help="rotations of the live image tried by the heading search, deg (default: the "
        "paper's -5..5 in 1 deg steps; -4,-2,0,2,4 halves the time)",
    )
    loc.add_argument("--threads", type=int, default=2, help="encoder threads (default: 2)")
    loc.add_argument("--every", type=int, default=1, help="localize every n-th frame")
    loc.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    loc.add_argument("--tolerant", action="store_true", help="skip unreadable frames")
    loc.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    loc.set_defaults(func=_cmd_localize)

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
        "(co-registered) and A unless --no-nav; "
        "OUT/report.md and OUT/cross_date.json hold success and RMSE per place and "
        "overall, across dates beside the same date, and the fixes' NEES.",
    )
    ev.add_argument("runs", type=Path, nargs="*", metavar="RUN", help="run folders")
    ev.add_argument(
        "--pairs",
        type=Path,
        default=None,
        metavar="DIR",
        help="evaluate across dates on the image pairs DIR/A/NAME, DIR/B/NAME",
    )
    ev.add_argument(
        "--encoders",
        default="ae,pca",
        help="with --pairs: encoders to train and compare (default: %(default)s)",
    )
    ev.add_argument(
        "--preset", default="cpu", help="with --pairs: autoencoder preset (default: %(default)s)"
    )
    ev.add_argument(
        "--epochs", type=int, default=None, help="with --pairs: override the preset's epochs"
    )
    ev.add_argument(
        "--gsd",
        type=float,
        default=0.5,
        help="with --pairs: pixel size of images without a world file, m (default: "
        "%(default)s, LEVIR-CD's)",
    )
    ev.add_argument("--seed", type=int, default=0, help="with --pairs: flight seed")
    ev.add_argument(
        "--input-norm",
        choices=["unit", "lcn", "grad"],
        default=None,
        help="with --pairs: every encoder's input preprocessing (default: each one's own)",
    )
    ev.add_argument(
        "--code-dim",
        type=int,
        default=None,
        help="with --pairs: every encoder's code length (default: each one's own)",
    )
    ev.add_argument(
        "--no-nav",
        action="store_true",
        help="with --pairs: the localizer alone only, without navigating the flights",
    )
    ev.add_argument(
        "--flight", type=Path, default=None, help="flight folder (default: the run's own)"
    )
    ev.add_argument(
        "--out", type=Path, default=None, help="folder of the combined report (several runs)"
    )
    ev.set_defaults(func=_cmd_eval)
