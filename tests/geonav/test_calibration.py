"""The fix covariance calibrated from rendered live views, stored with the map."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geonav.calibration import calibrate_fix_covariance, stored_calibration
from geonav.grid import GridConfig
from geonav.map_train import train_map
from geonav.refmap import ReferenceMap, build_map
from geonav.world import write_world


@pytest.fixture(scope="module")
def pca_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("cal")
    files = write_world(d / "w.tif", size_m=(200.0, 160.0), seed=4)
    x0, y0 = 580000.0, 6698000.0  # the procedural world's top-left corner (UTM 34N)
    path = d / "p.csv"
    path.write_text(f"x,y\n{x0 + 60},{y0 - 80}\n{x0 + 130},{y0 - 80}\n")
    root = build_map(files.ortho, path, d / "map", grid_config=GridConfig(0.5, 4.0))
    train_map(root, encoder_kind="pca", calibration_views=60)
    return root


def test_calibration_is_stored_and_makes_the_nees_right(pca_map: Path) -> None:
    m = ReferenceMap.open(pca_map)
    try:
        cal = stored_calibration(m)
        assert cal is not None and cal.views == 60 and cal.accepted >= 30
        # The paper's covariance spans the window: far larger than the errors.
        assert cal.nees_raw < 1.0 and 0 < cal.cov_scale < 0.5
        # On fresh views (another seed, the whole path), the scaled covariance is about right.
        fresh = calibrate_fix_covariance(m, n=60, seed=99)
    finally:
        m.close()
    scaled_nees = fresh.nees_raw / cal.cov_scale
    assert 0.8 < scaled_nees < 5.0, (fresh.nees_raw, cal.cov_scale)
    manifest = json.loads((pca_map / "manifest.json").read_text())
    assert manifest["calibration"]["cov_scale"] == pytest.approx(cal.cov_scale)
    assert np.isfinite(manifest["calibration"]["rmse_m"])
