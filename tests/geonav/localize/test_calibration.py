"""The fix covariance calibrated from rendered live views, stored with the map."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geonav.localize.calibration import calibrate_fix_covariance
from geonav.localize.calibration_store import stored_calibration
from geonav.map_train import train_map
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from geonav.world.build import write_world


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


def test_calibration_is_stored_and_brings_the_nees_of_fresh_views_within_0_8_to_5(
    pca_map: Path,
) -> None:
    m = ReferenceMap.open(pca_map)
    try:
        cal = stored_calibration(m)
        assert cal is not None and cal.views == 60 and cal.accepted >= 30
        # The paper's covariance spans the window: far larger than the errors.
        assert cal.nees_raw < 1.0 and 0 < cal.cov_scale < 0.5
        # On fresh views (another seed, the whole path), the scaled covariance is about right.
        fresh = calibrate_fix_covariance(m, n=60, seed=99, sequence_views=0, turn_views=0)
    finally:
        m.close()
    scaled_nees = fresh.nees_raw / cal.cov_scale
    assert 0.8 < scaled_nees < 5.0, (fresh.nees_raw, cal.cov_scale)
    manifest = json.loads((pca_map / "manifest.json").read_text())
    assert manifest["calibration"]["cov_scale"] == pytest.approx(cal.cov_scale)
    assert np.isfinite(manifest["calibration"]["rmse_m"])


def test_stored_calibration_has_the_correlation_model(pca_map: Path) -> None:
    m = ReferenceMap.open(pca_map)
    try:
        cal = stored_calibration(m)
    finally:
        m.close()
    assert cal is not None and cal.sequence_views == 180  # 3 n
    # Taken as the navigator does: off the map's altitude and magnified back, with the
    # heading search geonav nav uses by default.
    assert cal.altitude_spread_m == pytest.approx(0.5)
    assert cal.heading_angles_deg == tuple(float(a) for a in range(-5, 6))
    assert len(cal.sequence_kappa) == 3 and all(np.isfinite(cal.sequence_kappa))
    # The constant-offset set moves 0 sideways, the fast one the most.
    assert cal.sequence_cross_step_m[0] < 1e-9 < cal.sequence_cross_step_m[1]
    assert cal.sequence_cross_step_m[1] < cal.sequence_cross_step_m[2]
    assert cal.sequence_step_m == pytest.approx((0.465,) * 3)
    assert cal.decorrelation_along_per_m >= 0 and cal.decorrelation_cross_per_m >= 0
    assert 0 < cal.coloured_fraction <= 0.95 and len(cal.sequence_rho1) == 3
    # The de-rotation growth was measured (PCA codes lose accuracy in turns).
    assert 0 < cal.turn_scale_rad
    # and the heading's altitude coefficient, with the variance it leaves
    assert np.isfinite(cal.yaw_per_altitude_rad_per_m)
    assert 0 < cal.yaw_var_scale_given_altitude <= cal.yaw_var_scale
    # and the view pairs, one correlation per distance, with the part they leave
    assert len(cal.view_pair_corr) == 5 and all(np.isfinite(cal.view_pair_corr))
    assert 0 <= cal.view_fraction <= 1 - cal.coloured_fraction


def test_an_altitude_spread_of_the_whole_altitude_is_refused(pca_map: Path) -> None:
    m = ReferenceMap.open(pca_map)
    try:
        with pytest.raises(ValueError, match="altitude_spread_m"):
            calibrate_fix_covariance(m, n=5, altitude_spread_m=m.altitude_m)
    finally:
        m.close()
