"""CLI of `geonav replay` (to be registered by `replay.cli.main.build_parser`).

``geonav replay RUN`` opens RUN/replay.rrd in the Rerun viewer where there is a display;
``--save FILE`` copies it instead, ``--spawn`` starts the viewer even without one.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def _cmd_replay(args: argparse.Namespace) -> None:
    from replay.viz.rerun_log import open_replay

    print(open_replay(args.run, save=args.save, spawn=args.spawn))


def add_replay_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `replay` to the `geonav` subcommands."""
    rp = sub.add_parser(
        "replay",
        parents=[common],
        help="open (or save) the Rerun recording of a run",
        description="Open RUN/replay.rrd (written by `geonav nav ... --out RUN`) in the "
        "Rerun viewer: the map, reference grid, path, truth, fixes with 3-sigma ellipses, "
        "the fused track, the live image beside its best reference, the kernel weights "
        "and the timings. Without a display, --save FILE writes a copy to open elsewhere "
        "with `rerun FILE`.",
    )
    rp.add_argument("run", type=Path, metavar="RUN", help="run folder (or an .rrd file)")
    rp.add_argument(
        "--save", type=Path, default=None, metavar="FILE", help="copy the recording to FILE.rrd"
    )
    rp.add_argument(
        "--spawn", action="store_true", help="start the viewer even when no display is found"
    )
    rp.set_defaults(func=_cmd_replay)
