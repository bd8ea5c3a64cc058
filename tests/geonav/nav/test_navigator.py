"""Pieces of the navigator that need no map: the growing fix table, records, settings.

The navigator itself runs end to end in tests/replay/test_nav_run.py.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from geonav.evaluate import json_safe
from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.nav.fuser import GrowingFixes
from geonav.nav.navigator import Faults, NavFrame, NavigatorConfig, StartPose
from geonav.records import FixTable


def test_growing_fixes_match_a_fix_table_past_their_capacity() -> None:
    rng = np.random.default_rng(0)
    n = 37
    t = np.cumsum(rng.integers(1, 100, n))
    xy = rng.normal(size=(n, 2))
    std = rng.uniform(0.1, 1.0, (n, 2))
    g = GrowingFixes(capacity=4)
    for i in range(n):
        yaw = float(i) if i % 2 else math.nan
        g.append(int(t[i]), xy[i], np.diag(std[i] ** 2), yaw, 0.1 if i % 2 else math.nan)
    table = FixTable.from_xy(t, xy, std)
    assert len(g) == n
    assert np.array_equal(g.t_ns, table.t_ns)
    assert np.allclose(g.x_m, table.x_m) and np.allclose(g.std_y_m, table.std_y_m)
    assert np.isnan(g.yaw_rad[0]) and g.yaw_rad[1] == 1.0 and np.isnan(g.z_m).all()
    for i in (0, 5, n - 1):
        assert np.allclose(g.cov_xy(i), table.cov_xy(i))
    with pytest.raises(AttributeError):
        _ = g.no_such_column


def test_nav_frame_json_round_trip() -> None:
    fix = LocalizerFix(
        t_ns=5,
        status=FixStatus.OK,
        world_xy=np.array([1.0, 2.0]),
        yaw_rad=0.3,
        cov_xy_m2=np.eye(2) * 0.04,
        std_yaw_rad=0.01,
        cov_along_cross_m2=np.eye(2) * 0.04,
        window=(3, 9),
        station_m=4.0,
        search_window=(0, 20),
    )
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 40.0]
    nf = NavFrame(7, 5, fix=fix, fix_used=True, gate_d2=1.5, search="coarse",
                  predicted_xy=np.array([1.1, 2.1]), world_T_body=T,
                  cov_enu_m2=np.eye(3) * 0.01, timings_ms={"total": 3.0})  # fmt: skip
    back = NavFrame.from_json(json.loads(json.dumps(json_safe(nf.to_json()))))
    assert back.frame_index == 7 and back.fix_used and back.search == "coarse"
    assert back.fix is not None and back.fix.search_window == (0, 20)
    assert np.allclose(back.world_T_body, T) and back.timings_ms == {"total": 3.0}
    assert math.isnan(back.yaw_sigma_rad) and back.vo_ok is None
    empty = NavFrame.from_json(json_safe(NavFrame(0, 1, image="blackout").to_json()))
    assert not empty.has_pose and empty.fix is None and empty.image == "blackout"
    with pytest.raises(ValueError, match="newer"):
        NavFrame.from_json({**nf.to_json(), "version": 99})


def test_settings_refuse_nonsense() -> None:
    with pytest.raises(ValueError):
        NavigatorConfig(search_sigmas=0.0)
    with pytest.raises(ValueError):
        NavigatorConfig(cov_scale=-1.0)
    for bad in (
        {"heading_dither_deg": -0.1},
        {"heading_dither_deg": math.nan},
        {"fix_view_length_m": 0.0},
        {"fix_view_fraction": 1.0},
        {"fix_view_rho_max": 1.0},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            NavigatorConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Faults(wrong_fix_fraction=1.0)
    with pytest.raises(ValueError):
        Faults(blackout_start_s=-1.0)
    with pytest.raises(ValueError):
        StartPose((0.0, math.nan))
    assert not Faults().any and Faults(wrong_fix_fraction=0.1).any
