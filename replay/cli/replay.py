"""`geonav replay RUN`: open (or save) a run's Rerun recording.

``geonav replay RUN`` opens RUN/replay.rrd in the Rerun viewer where there is a display;
``--save FILE`` copies it instead, ``--spawn`` starts the viewer even without one.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def _cmd_replay(args: argparse.Namespace) -> None:
    from replay.viz.rerun_viewer import open_replay

    print(open_replay(args.run, save=args.save, spawn=args.spawn))


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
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
    inputs = rp.add_argument_group("inputs")
    inputs.add_argument("run", type=Path, metavar="RUN", help="run folder (or an .rrd file)")
    output = rp.add_argument_group("output")
    output.add_argument(
        "--save", type=Path, default=None, metavar="FILE", help="copy the recording to FILE.rrd"
    )
    output.add_argument(
        "--spawn", action="store_true", help="start the viewer even when no display is found"
    )
    rp.set_defaults(func=_cmd_replay)


add_replay_command = add_command
"""The name tests/replay/viz/test_rerun_log.py registers the command by."""
