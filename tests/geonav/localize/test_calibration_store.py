"""The calibration as the map's manifest stores it: written, read back, kept apart."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import pytest

from geonav.errors import InputError
from geonav.localize.calibration_store import (
    FixCalibration,
    cross_date_model,
    store_calibration,
    store_cross_date_model,
    stored_calibration,
)
from geonav.localize.cross_date_model import CROSS_DATE_RHO_MAX, CrossDateModel
from geonav.nav.fix_model import cross_date_settings
from geonav.nav.navigator_config import NavigatorConfig
from geonav.refmap.store import MANIFEST

CAL = FixCalibration(
    cov_scale=0.2,
    yaw_var_scale=1.5,
    nees_raw=0.4,
    accepted=50,
    gross=1,
    views=60,
    rmse_m=0.3,
    derotated=True,
    coloured_fraction=0.6,
    sequence_kappa=(3.0, 2.0, 1.5),
    heading_angles_deg=(-1.0, 0.0, 1.0),
    view_pair_corr=(0.9, 0.8),
)


def _read_back(root: Path) -> FixCalibration | None:
    """What `stored_calibration` makes of the manifest (it reads nothing else of a map)."""
    manifest = json.loads((root / MANIFEST).read_text())
    return stored_calibration(cast(Any, SimpleNamespace(manifest=manifest)))


def test_calibration_round_trips_through_the_manifest(tmp_path: Path) -> None:
    (tmp_path / MANIFEST).write_text(json.dumps({"format_version": 1}))
    store_calibration(tmp_path, CAL)
    back = _read_back(tmp_path)
    assert back is not None and back.to_dict() == CAL.to_dict()
    assert math.isnan(back.turn_scale_rad)  # NaN is stored as null and read back as NaN
    assert json.loads((tmp_path / MANIFEST).read_text())["format_version"] == 1


def test_recalibration_keeps_the_cross_date_model(tmp_path: Path) -> None:
    (tmp_path / MANIFEST).write_text(json.dumps({"format_version": 1}))
    model = CrossDateModel(0.5, 0.9, 0.05, ("elsewhere",), null_margin=2.5, bias_sigma_m=0.4)
    store_cross_date_model(tmp_path, model)
    assert _read_back(tmp_path) is None  # a cross-date model alone is no calibration
    store_calibration(tmp_path, CAL)
    store_calibration(tmp_path, replace(CAL, cov_scale=0.123))
    manifest = json.loads((tmp_path / MANIFEST).read_text())
    assert manifest["calibration"]["cov_scale"] == 0.123
    assert manifest["calibration"]["cross_date"]["cov_scale"] == 0.5
    assert manifest["calibration"]["cross_date"]["places"] == ["elsewhere"]
    assert cross_date_model(tmp_path) == model


def test_a_cross_date_scale_alone_keeps_the_same_date_correlation(tmp_path: Path) -> None:
    manifest = {"calibration": {"cross_date": {"cov_scale": 0.25, "places": ["a"]}}}
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    model = cross_date_model(tmp_path)
    assert model.cov_scale == 0.25 and not model.correlated
    cfg = cross_date_settings(NavigatorConfig(), model)
    assert cfg.cov_scale == 0.25 and cfg.fix_coloured_fraction is None
    fitted = cross_date_settings(NavigatorConfig(), CrossDateModel(0.25, 0.9, 0.05))
    assert fitted.localizer.null_margin == NavigatorConfig().localizer.null_margin
    margin = cross_date_settings(NavigatorConfig(), CrossDateModel(0.25, null_margin=3.0))
    assert margin.localizer.null_margin == 3.0 and margin.fix_coloured_fraction is None
    assert fitted.fix_coloured_fraction == 0.9 and fitted.fix_decorrelation_per_m == (0.05, 0.05)
    assert fitted.fix_view_fraction == 0.0 and fitted.fix_rho_max == CROSS_DATE_RHO_MAX
    assert fitted.map_bias_sigma_m == 0.0  # not fitted: none carried
    biased = cross_date_settings(NavigatorConfig(), CrossDateModel(0.25, bias_sigma_m=0.4))
    assert biased.map_bias_sigma_m == 0.4


def test_a_missing_or_bad_cross_date_model_names_the_manifest(tmp_path: Path) -> None:
    (tmp_path / MANIFEST).write_text(json.dumps({"format_version": 1}))
    with pytest.raises(InputError, match="no cross-date calibration"):
        cross_date_model(tmp_path)
    store_cross_date_model(tmp_path, None)  # none could be fitted: stored as null
    with pytest.raises(InputError, match="no cross-date calibration"):
        cross_date_model(tmp_path)
    zero = {"calibration": {"cross_date": {"cov_scale": 0.0}}}
    (tmp_path / MANIFEST).write_text(json.dumps(zero))
    with pytest.raises(InputError, match="must be positive"):
        cross_date_model(tmp_path)
    bad = {"calibration": {"cross_date": {"cov_scale": 0.5, "coloured_fraction": 1.5}}}
    (tmp_path / MANIFEST).write_text(json.dumps(bad))
    with pytest.raises(InputError, match=r"manifest.json: .*coloured_fraction must be in"):
        cross_date_model(tmp_path)


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"bias_sigma_m": "far"}, "bias_sigma_m must be a number"),
        ({"bias_sigma_m": -0.5}, "bias_sigma_m must be >= 0"),
        ({"null_margin": -1.0}, "null_margin must be >= 0"),
        ({"coloured_fraction": [0.5]}, "coloured_fraction must be a number"),
    ],
)
def test_a_bad_cross_date_entry_is_one_error_naming_the_file_and_key(
    tmp_path: Path, entry: dict[str, Any], message: str
) -> None:
    manifest = {"calibration": {"cross_date": {"cov_scale": 0.25, **entry}}}
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(InputError, match=message) as exc:
        cross_date_model(tmp_path)
    assert str(tmp_path / MANIFEST) in str(exc.value)
