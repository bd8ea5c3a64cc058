"""Dependency direction: each package imported in a fresh interpreter pulls in only what it may."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("torch", "cv2", "rerun", "onnxruntime")


def _modules_after(stmt: str) -> set[str]:
    code = f"import sys, json\n{stmt}\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return {m.split(".")[0] for m in json.loads(out.stdout.splitlines()[-1])}


def test_factors_imports_neither_torch_cv2_nor_rerun() -> None:
    mods = _modules_after("import factors")
    assert not mods & {"torch", "cv2", "rerun", "onnxruntime", "geonav", "replay"}


@pytest.mark.parametrize(
    "module",
    [
        "geonav",
        "geonav.geo",
        "geonav.ortho",
        "geonav.render",
        "geonav.refmap",
        "geonav.appearance",
        "geonav.world_synth",
        "geonav.world",
        "geonav.grid",
        "geonav.path",
    ],
)
def test_online_path_does_not_import_torch_or_rerun(module: str) -> None:
    mods = _modules_after(f"import {module}")
    assert "torch" not in mods and "rerun" not in mods and "replay" not in mods


def test_geonav_never_imports_replay_and_cli_loads() -> None:
    mods = _modules_after("import geonav.refmap, geonav.render")
    assert "replay" not in mods
    mods = _modules_after("import replay.cli; replay.cli.build_parser()")
    assert "torch" not in mods  # --help must not pay for torch
