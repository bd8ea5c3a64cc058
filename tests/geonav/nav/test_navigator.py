"""Pieces of the navigator that need no map: the growing fix table, records, settings.

The navigator itself runs end to end, fed event by event, in tests/replay/runs/test_nav.py
and tests/geonav/nav/test_streaming.py.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from geonav.evaluate import json_safe
from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.nav.fix_table import GrowingFixes
from geonav.nav.nav_frame import NavFrame
from geonav.nav.navigator_config import NavigatorConfig, StartPose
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


def test_growing_fixes_forget_old_rows_and_keep_row_numbers() -> None:
    g = GrowingFixes(capacity=2)
    for i in range(10):
        g.append(100 * i, [float(i), -float(i)], np.diag([i + 1.0, 2.0 * (i + 1)]))
    g.drop_before(6)
    assert len(g) == 10 and g.first_row == 6
    assert g.x_m[7] == 7.0 and g.y_m[9] == -9.0 and g.t_ns[6] == 600
    assert np.allclose(g.cov_xy(8), np.diag([9.0, 18.0]))
    with pytest.raises(IndexError, match="forgotten"):
        _ = g.x_m[5]
    assert g.append(1000, [10.0, 0.0], np.eye(2)) == 10 and g.x_m[10] == 10.0
    assert np.array_equal(np.asarray(g.t_ns), [600, 700, 800, 900, 1000])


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
                  cov_enu_m2=np.eye(3) * 0.01, timings_ms={"total": 3.0},
                  recovery="restarted from x3", tilt_up_body=np.array([0.01, -0.02, 1.0]),
                  tilt_sigma_rad=4e-4)  # fmt: skip
    back = NavFrame.from_json(json.loads(json.dumps(json_safe(nf.to_json()))))
    assert np.allclose(back.tilt_up_body, [0.01, -0.02, 1.0]) and back.tilt_sigma_rad == 4e-4
    assert back.frame_index == 7 and back.fix_used and back.search == "coarse"
    assert back.recovery == "restarted from x3"
    # a recovery in run.json and metrics.json names its camera frame by the keyframe's time
    from geonav.records import SolverRecovery
    from replay.runs.nav import recoveries_json

    recs = [SolverRecovery(5, 4, "x4", "boom", "restarted from x3"), SolverRecovery(6, 5, *"abc")]
    (a, b) = recoveries_json(recs, [NavFrame(0, 1), nf])
    assert a == {"t_ns": 5, "keyframe": 4, "key": "x4", "cause": "boom",
                 "action": "restarted from x3", "frame": 7} and b["frame"] is None  # fmt: skip
    assert back.fix is not None and back.fix.search_window == (0, 20)
    assert np.allclose(back.world_T_body, T) and back.timings_ms == {"total": 3.0}
    assert math.isnan(back.yaw_sigma_rad)
    empty = NavFrame.from_json(json_safe(NavFrame(0, 1, image="blackout").to_json()))
    assert not empty.has_pose and empty.fix is None and empty.image == "blackout"
    assert empty.tilt_up_body is None and math.isnan(empty.tilt_sigma_rad)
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
        StartPose((0.0, math.nan))
