"""Opening a run's recording: a copy saved, or the missing file named."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from geonav.errors import InputError
from replay.cli.replay import add_replay_command
from replay.viz.rerun_log import RerunRecorder
from replay.viz.rerun_viewer import REPLAY_RRD, open_replay


def test_open_replay_saves_a_copy_or_names_the_missing_file(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(InputError, match=r"replay\.rrd"):
        open_replay(run, save=tmp_path / "x.rrd")
    with RerunRecorder(run / REPLAY_RRD) as rec:
        rec.log_frame(0, 0, np.eye(4), None, None, {})
    saved = open_replay(run, save=tmp_path / "copy.rrd")
    assert saved.read_bytes() == (run / REPLAY_RRD).read_bytes()

    parser = argparse.ArgumentParser(prog="geonav")
    sub = parser.add_subparsers(dest="cmd")
    add_replay_command(sub, argparse.ArgumentParser(add_help=False))
    args = parser.parse_args(["replay", str(run), "--save", str(tmp_path / "cli.rrd")])
    args.func(args)
    assert (tmp_path / "cli.rrd").stat().st_size == (run / REPLAY_RRD).stat().st_size
