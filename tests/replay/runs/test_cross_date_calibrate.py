"""`geonav map calibrate MAP --pairs DIR`: a map's cross-date model from other places."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geonav.errors import InputError
from geonav.evaluate import truth_at
from geonav.imaging.camera import NadirCamera
from geonav.localize.calibration_store import cross_date_model
from geonav.localize.fixes import read_fixes_jsonl
from geonav.map_train import train_map
from geonav.refmap.store import ReferenceMap, build_map
from replay.flight.reader import Flight
from replay.runs.cross_date_calibrate import fit_pooled_model
from replay.runs.image_pairs import local_ortho, pair_path
from tests.replay.runs.test_cross_date import _pair


def _geonav(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "replay.cli", *args], capture_output=True, text=True, check=False
    )


def _home_map(tmp_path: Path, train: bool = True) -> Path:
    """A map of a place of its own (not one of the pairs), PCA on edges."""
    _pair(tmp_path / "home", "home", 7)
    a, size_m = local_ortho(tmp_path / "home" / "A" / "home.png", tmp_path / "home.png", 0.5)
    ends = pair_path(size_m, NadirCamera().footprint_m(40.0), 5.0)
    path = tmp_path / "home_path.csv"
    path.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in ends.tolist()))
    root = build_map(a, path, tmp_path / "map", 40.0)
    if train:
        train_map(root, encoder_kind="pca", calibration_views=0, input_norm="grad", code_dim=48)
    return root


def test_the_pooled_scale_by_hand() -> None:
    run = (np.zeros((20, 2)), np.ones((20, 2)))
    model = fit_pooled_model(
        [(run, 0.5), (run, 0.5), (run, 0.5)],
        [0.2, 0.6, math.nan],
        [10, 30, 0],
        ["a", "b", "c"],
        40.0,
        0.5,
    )
    assert model.cov_scale == pytest.approx((10 * 0.2 + 30 * 0.6) / 40 / 2)
    assert model.places == ("a", "b")  # c had no accepted fix
    with pytest.raises(InputError, match="no accepted fix"):
        fit_pooled_model([(run, 0.5)], [0.3], [0], ["a"], 40.0, 0.5)


def test_a_map_calibrated_across_dates_on_other_places(tmp_path: Path) -> None:
    root = _home_map(tmp_path)
    pairs = tmp_path / "pairs"
    _pair(pairs, "north", 1)
    _pair(pairs, "south", 2, shift_px=(4, -2))  # B misregistered by 2 m east, 1 m north
    work = tmp_path / "work"
    r = _geonav("map", "calibrate", str(root), "--pairs", str(pairs), "--work", str(work))
    assert r.returncode == 0, r.stderr
    assert "cross-date model from 2 places" in r.stdout and "from 2 places" in r.stderr
    model = cross_date_model(root)
    assert model.places == ("north", "south") and model.correlated
    assert math.isnan(model.null_margin)  # not fitted here: the map's own stands
    # The scale makes the places' pooled NEES 2: recomputed from their fixes and the truth.
    nees = []
    for name in ("north", "south"):
        gt = Flight.open(work / name / "flight").read_ground_truth()
        assert gt is not None
        frames = work / name / "localize" / "frames.jsonl"
        fixes = [f for f in read_fixes_jsonl(frames) if f.accepted]
        truth = truth_at(gt, np.array([f.t_ns for f in fixes])).world_xy
        assert len(fixes) > 100
        for f, t in zip(fixes, truth, strict=True):
            e = np.asarray(f.world_xy) - t
            nees.append(float(e @ np.linalg.solve(np.asarray(f.cov_xy_m2), e)))
        # South's B was co-registered onto its A: its fixes err well under its 2.2 m shift.
        errs = np.hypot(*(np.array([f.world_xy for f in fixes]) - truth).T)
        assert float(np.sqrt(np.mean(errs**2))) < 1.0
    assert model.cov_scale == pytest.approx(np.mean(nees) / 2, rel=1e-3)
    # Each place's encoder is fitted on it as the map's was: PCA on edges, D = 48.
    place = ReferenceMap.open(work / "north" / "map")
    try:
        enc = place.manifest["encoder"]
        assert (enc["kind"], enc["input_norm"], enc["code_dim"]) == ("pca", "grad", 48)
    finally:
        place.close()
    assert "calibration" not in json.loads((work / "north" / "map" / "manifest.json").read_text())
    # The same-date calibration is left as it was (none here).
    assert "cov_scale" not in json.loads((root / "manifest.json").read_text())["calibration"]


def test_map_calibrate_pairs_bad_input(tmp_path: Path) -> None:
    untrained = _home_map(tmp_path, train=False)
    pairs = tmp_path / "pairs"
    _pair(pairs, "north", 1)
    for args, needle in (
        ([str(untrained), "--pairs", str(tmp_path / "nope")], "nope"),
        ([str(untrained), "--pairs", str(pairs)], "no codes"),
        ([str(untrained), "--pairs", str(pairs), "--gsd", "-1"], "--gsd"),
    ):
        r = _geonav("map", "calibrate", *args)
        assert r.returncode == 2 and needle in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
