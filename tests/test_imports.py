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
        "geonav.geo.frames",
        "geonav.geo.ortho",
        "geonav.imaging.render",
        "geonav.refmap.store",
        "geonav.imaging.appearance",
        "geonav.world.synth",
        "geonav.world.build",
        "geonav.refmap.grid",
        "geonav.geo.path",
        "geonav.localize.localizer",
        "geonav.localize.nid",
        "geonav.localize.fixes",
        "geonav.refmap.retrieval",
        "geonav.evaluate",
        "geonav.map_train",
        "geonav.localize.calibration",
        "geonav.nav.visual_odometry",
        "geonav.nav.fuser",
        "geonav.nav.navigator",
    ],
)
def test_online_path_does_not_import_torch_or_rerun(module: str) -> None:
    mods = _modules_after(f"import {module}")
    assert "torch" not in mods and "rerun" not in mods and "replay" not in mods


def test_onnx_encoder_runs_without_torch(tmp_path: object) -> None:
    # Opening a map's encoder and encoding must not pull torch in.
    code = (
        "import numpy as np, sys\n"
        "from geonav.codes.encoder import PcaEncoder, l2_normalise, preprocess\n"
        "x = np.zeros((2, 160, 320), np.uint8)\n"
        "preprocess(x); PcaEncoder.fit(np.random.default_rng(0).integers(0, 255, (8, 160, 320),"
        " dtype=np.uint8), code_dim=4).encode(x)\n"
        "import geonav.codes.encoder as e; e.OnnxEncoder\n"
        "assert 'torch' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_geonav_never_imports_replay_and_cli_loads() -> None:
    mods = _modules_after("import geonav.refmap.store, geonav.imaging.render")
    assert "replay" not in mods
    mods = _modules_after("import replay.cli.main; replay.cli.main.build_parser()")
    assert "torch" not in mods  # --help must not pay for torch
    mods = _modules_after("import replay.runs.nav")  # flying runs without torch
    assert "torch" not in mods
