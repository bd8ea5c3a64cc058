"""`geonav study`: a grid of flights simulated, navigated and evaluated, on Ray."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from replay.cli.args import positive_int, progress
from replay.runs.report import fmt


def _cmd_study(args: argparse.Namespace) -> None:
    from geonav.errors import InputError
    from replay.study.spec import describe, read_study

    study = read_study(args.study)
    if args.list:
        for run in study.runs:
            print(f"{run.index:4d}  {run.run_id}  {describe(run)}")
        print(f"{len(study.runs)} runs over {len(study.worlds)} map(s)")
        return
    if args.out is None:
        raise InputError("geonav study: --out DIR is required")
    if args.retry_failed and not args.resume:
        raise InputError("--retry-failed needs --resume")
    from replay.study.runner import run_study

    s = run_study(
        study,
        args.out,
        resume=args.resume,
        retry_failed=args.retry_failed,
        address=args.address,
        workers=args.workers,
        sequential=args.sequential,
        progress=progress(args),
    )
    print(f"{s['runs']} runs ({s['runs_failed']} failed) in {s['wall_s']:.0f} s")
    for mode in study.modes:
        m = s.get(mode)
        if m:
            print(
                f"{mode}: RMSE {fmt(m['rmse_m'], '.3g')} m pooled, "
                f"{fmt(m['rmse_median_m'], '.3g')} m median, "
                f"NEES {fmt(m['nees_mean'], '.3g')}, "
                f"3-sigma {fmt(m['coverage_3sigma'], '.3g', 100.0)}%"
            )
    print(args.out / "results.csv")
    print(args.out / "summary.json")


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `study` to the `geonav` subcommands."""
    st = sub.add_parser(
        "study",
        parents=[common],
        help="a grid of flights simulated, navigated and evaluated (on Ray)",
        description="Run a study: every combination of STUDY.toml's [grid] (worlds or "
        "existing maps, conditions, seeds, IMUs, faults, [variants] of the settings) is one "
        "flight, simulated, navigated online and offline and evaluated. Runs are Ray tasks "
        "on an embedded local Ray (one worker per core, nothing to set up) or the cluster "
        "at --address. DIR gets results.csv (one row per run), summary.json (the pooled "
        "figures, and per value of each axis), report.md, plots.png and a folder per run. "
        "A failed run is recorded with its error; an interrupted study keeps its finished "
        "runs and --resume finishes it. The file's tables: see examples/studies/small.toml.",
    )
    st.add_argument("study", type=Path, metavar="STUDY.toml", help="the study file")
    st.add_argument("--out", type=Path, default=None, metavar="DIR", help="the study folder")
    st.add_argument(
        "--resume", action="store_true", help="finish the study in DIR (its finished runs kept)"
    )
    st.add_argument(
        "--retry-failed", action="store_true", help="with --resume: run the failed runs again"
    )
    st.add_argument(
        "--address",
        default=None,
        metavar="ADDR",
        help="run on this Ray cluster: ray://HOST:PORT (Ray Client) or HOST:PORT; its nodes "
        "need geonav installed and DIR on a file system they share (default: an embedded "
        "local Ray)",
    )
    st.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="runs at once on the embedded Ray (default: one per core)",
    )
    st.add_argument(
        "--sequential",
        action="store_true",
        help="no Ray: the runs one after the other in this process",
    )
    st.add_argument("--list", action="store_true", help="list the runs and exit")
    st.set_defaults(func=_cmd_study)
