"""Opening a run's Rerun recording: `open_replay` for `geonav replay`, and the viewer command."""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

from geonav.errors import InputError

logger = logging.getLogger(__name__)

REPLAY_RRD = "replay.rrd"
"""The recording inside a run folder, written by the navigator."""


def rerun_command() -> list[str]:
    """The command that starts the Rerun viewer of this environment."""
    exe = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if exe.is_file():
        return [str(exe)]
    found = shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun"]


def has_display() -> bool:
    """True where a viewer window can open (a desktop OS, or X11 / Wayland)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_replay(run_dir: Path | str, save: Path | str | None = None, spawn: bool = False) -> Path:
    """Open a run's Rerun recording in the viewer, or save a copy of it.

    Args:
        run_dir: A run folder holding ``replay.rrd`` (or the .rrd file itself).
        save: Copy the recording to this file instead of opening a viewer.
        spawn: Start the viewer even when no display is detected.

    Returns:
        The file saved, or the recording opened (or found, when there is no display).

    Raises:
        InputError: No recording in the run folder (the message names the file).
    """
    run = Path(run_dir)
    rrd = run if run.suffix == ".rrd" and not run.is_dir() else run / REPLAY_RRD
    if not rrd.is_file():
        raise InputError(
            f"{rrd}: no Rerun recording (expected the run folder of `geonav nav ... --out RUN`, "
            "which writes RUN/replay.rrd)"
        )
    if save is not None:
        out = Path(save)
        if out.suffix != ".rrd":
            raise InputError(f"{out}: expected a file name ending in .rrd")
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.resolve() != rrd.resolve():
            shutil.copyfile(rrd, out)
        return out
    if spawn or has_display():
        cmd = [*rerun_command(), str(rrd)]
        logger.info("starting %s", " ".join(cmd))
        subprocess.Popen(cmd, start_new_session=True)  # noqa: S603 - our own viewer binary
    else:
        logger.warning(
            "no display: open %s with `rerun %s`, or pass --save FILE / --spawn", rrd, rrd
        )
    return rrd
