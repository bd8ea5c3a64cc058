"""How the calibration takes its views: altitudes off the map's, one offset per group."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, cast

import numpy as np

from geonav.localize.calibration_views import ALTITUDE_PREDICTION_SIGMA_M, view_altitudes


def test_altitudes_share_one_offset_per_group() -> None:
    refmap = cast(Any, SimpleNamespace(altitude_m=40.0))  # all view_altitudes reads of a map
    group = np.repeat(np.arange(5), 4)
    alt, pred = view_altitudes(refmap, group, 0.5, [3, 1])
    assert alt is not None and pred is not None
    off = alt - 40.0
    assert np.all(np.abs(off) <= 0.5) and len(np.unique(np.round(off, 9))) == 5
    assert np.all(off.reshape(5, 4) == off.reshape(5, 4)[:, :1])
    # the prediction errs by one draw per group, as the navigator's does
    err = (pred - alt).reshape(5, 4)
    assert np.all(err == err[:, :1]) and 0 < np.std(err[:, 0]) < 4 * ALTITUDE_PREDICTION_SIGMA_M
    assert view_altitudes(refmap, group, 0.0, [3, 1]) == (None, None)
