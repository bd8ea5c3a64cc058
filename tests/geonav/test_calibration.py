"""The fix covariance calibrated from rendered live views, stored with the map."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from geonav.calibration import (
    calibrate_fix_covariance,
    fit_error_model,
    fix_kappa,
    stored_calibration,
    turn_factor,
)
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


def test_stored_calibration_has_the_correlation_model(pca_map: Path) -> None:
    m = ReferenceMap.open(pca_map)
    try:
        cal = stored_calibration(m)
    finally:
        m.close()
    assert cal is not None and cal.sequence_views == 60
    assert len(cal.sequence_kappa) == 3 and all(np.isfinite(cal.sequence_kappa))
    # The constant-offset set moves 0 sideways, the fast one the most.
    assert cal.sequence_cross_step_m[0] < 1e-9 < cal.sequence_cross_step_m[1]
    assert cal.sequence_cross_step_m[1] < cal.sequence_cross_step_m[2]
    assert cal.sequence_step_m == pytest.approx((0.465,) * 3)
    assert cal.decorrelation_along_per_m >= 0 and cal.decorrelation_cross_per_m >= 0
    assert 0 < cal.coloured_fraction <= 0.95 and len(cal.sequence_rho1) == 3
    # The de-rotation growth was measured (PCA codes lose accuracy in turns).
    assert 0 < cal.turn_scale_rad


def test_error_model_fit_recovers_beta_and_the_rates() -> None:
    """Sequences of white + AR(1) errors with known (beta, a, c): the fit finds them
    again from each set's lag-one correlation and kappa, as the calibration measures."""
    rng = np.random.default_rng(0)
    beta_true, a_true, c_true, step, lags = 0.7, 1.5, 12.0, 0.465, 8
    rho1, kappas, cross, steps = [], [], [], []
    for st, dc in ((step, 0.0), (step, 0.02), (step, 0.08), (0.4 * step, 0.02)):
        rho = math.exp(-(a_true * st + c_true * dc))
        n = 400_000
        w = rng.normal(size=n) * math.sqrt(1 - rho**2)
        col = np.zeros(n)
        for i in range(1, n):
            col[i] = rho * col[i - 1] + w[i]
        e = math.sqrt(beta_true) * col + math.sqrt(1 - beta_true) * rng.normal(size=n)
        r = [float(np.mean(e[:-k] * e[k:]) / np.mean(e * e)) for k in range(1, lags + 1)]
        rho1.append(r[0])
        kappas.append(1 + 2 * sum(r))
        cross.append(dc)
        steps.append(st)
    beta, a, c = fit_error_model(rho1, kappas, steps, cross, [lags] * 4)
    assert beta == pytest.approx(beta_true, abs=0.05)
    assert a == pytest.approx(a_true, rel=0.15)
    assert c == pytest.approx(c_true, rel=0.15)
    # The sum over all predecessors: coth(x / 2) when everything is correlated.
    assert fix_kappa(0.8, 1.0) == pytest.approx(1 / math.tanh(0.4))
    assert fix_kappa(0.8, 0.0) == 1.0
    assert fix_kappa(0.0, 0.5) == math.inf  # hovering: the same error again
    assert turn_factor(0.5, 0.5) == pytest.approx(2.0)
    assert turn_factor(0.5, math.inf) == turn_factor(0.5, math.nan) == 1.0
