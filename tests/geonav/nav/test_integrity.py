"""Fix integrity: consensus at start-up, agreement of innovations, the start-up check."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geonav.nav.integrity import (
    Innovation,
    Innovations,
    IntegrityConfig,
    kinematic_consensus,
    reach_m,
    startup_consistent,
)

CFG = IntegrityConfig()


def _turning_path(t_s: np.ndarray) -> np.ndarray:
    """A vehicle at 8 m/s on a 60 m radius turn."""
    w = 8.0 / 60.0
    return np.column_stack([60.0 * np.sin(w * t_s), 60.0 * (1.0 - np.cos(w * t_s))])


def test_a_turning_path_is_a_consensus_and_scattered_wrong_fixes_are_left_out() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 3.01, 0.1)
    sigma = 0.4
    xy = _turning_path(t) + rng.normal(0.0, sigma, (len(t), 2))
    wrong = np.array([3, 8, 9, 15, 22])
    xy[wrong] += rng.uniform(8.0, 40.0, (len(wrong), 2)) * rng.choice([-1, 1], (len(wrong), 2))
    cov = np.tile(np.eye(2) * sigma**2, (len(t), 1, 1))
    inl = kinematic_consensus(t, xy, cov, CFG, max_speed_mps=25.0)
    assert inl is not None
    assert set(wrong).isdisjoint(inl)
    assert len(inl) >= len(t) - len(wrong) - 2  # the truth's fixes, but for rare outliers


def test_fixes_scattered_over_a_map_are_no_consensus() -> None:
    # a localizer that finds nothing: fixes anywhere along 300 m of path, 10 per second
    rng = np.random.default_rng(2)
    for _ in range(50):
        t = np.sort(rng.uniform(0.0, 4.0, 24))
        xy = np.column_stack([rng.uniform(0, 300, 24), rng.uniform(-5, 5, 24)])
        cov = np.tile(np.eye(2) * 0.5**2, (24, 1, 1))
        assert kinematic_consensus(t, xy, cov, CFG, max_speed_mps=25.0) is None


def test_a_consensus_needs_enough_fixes_spread_over_time_and_a_plausible_speed() -> None:
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    xy = np.column_stack([5.0 * t, np.zeros(5)])
    cov = np.tile(np.eye(2) * 0.01, (5, 1, 1))
    assert kinematic_consensus(t, xy, cov, CFG, 25.0) is None  # 0.4 s < consensus_span_s
    t2 = t * 5.0
    assert kinematic_consensus(t2, xy, cov, CFG, 25.0) is not None
    assert kinematic_consensus(t2[:4], xy[:4], cov[:4], CFG, 25.0) is None  # 4 < 5 fixes
    fast = np.column_stack([60.0 * t2, np.zeros(5)])  # 60 m/s
    assert kinematic_consensus(t2, fast, cov, CFG, 25.0) is None
    jerky = np.column_stack([0.5 * 20.0 * t2**2, np.zeros(5)])  # 20 m/s^2
    assert kinematic_consensus(t2, jerky, cov, CFG, 25.0) is None


def _inn(t_s: float, r: tuple[float, float], s_fix: float = 0.5, s_pred: float = 2.0) -> Innovation:
    return Innovation(
        round(t_s * 1e9), np.array(r, dtype=np.float64), np.eye(2) * s_fix**2, np.eye(2) * s_pred**2
    )


def test_innovations_agree_whatever_the_prediction_error_and_scatter_does_not() -> None:
    # The prediction is 6 m off: every true fix's innovation is about (6, 0).
    inns = Innovations(CFG)
    for k in range(5):
        inns.add(_inn(0.2 * k, (6.0 + 0.1 * k, -0.1 * k)))
    assert len(inns.agreeing(_inn(1.0, (6.2, 0.3)), 3.0)) == 5
    assert inns.consensus(_inn(1.0, (6.2, 0.3)))
    assert inns.agreeing(_inn(1.0, (-9.0, 2.0)), 3.0) == []
    assert not inns.consensus(_inn(1.0, (-9.0, 2.0)))
    # only the last window_s counts
    assert len(inns.agreeing(_inn(1.0, (6.2, 0.3)), 0.5)) == 2


def test_a_correction_moves_the_kept_innovations() -> None:
    inns = Innovations(CFG)
    inns.add(_inn(0.0, (6.0, 0.0)))
    inns.shift([6.0, 0.0])  # the state was moved onto the fixes
    assert inns.agreeing(_inn(0.2, (0.1, 0.0)), 3.0)
    assert not inns.agreeing(_inn(0.2, (6.0, 0.0)), 3.0)
    inns.drop_before(round(0.1e9))
    assert len(inns) == 0


def test_the_growth_of_the_prediction_between_two_fixes_widens_their_agreement() -> None:
    inns = Innovations(CFG)
    inns.add(_inn(0.0, (0.0, 0.0), s_pred=0.1))
    assert not inns.agreeing(_inn(2.0, (4.0, 0.0), s_pred=0.1), 3.0)
    assert inns.agreeing(_inn(2.0, (4.0, 0.0), s_pred=3.0), 3.0)


def test_startup_check_refuses_a_solution_a_fix_disagrees_with() -> None:
    fix = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    cov = np.tile(np.eye(2) * 0.25, (3, 1, 1))
    assert startup_consistent(fix, cov, fix + 0.3, 0.9999)
    moved = fix.copy()
    moved[1, 1] += 3.0  # 6 sigma
    assert not startup_consistent(fix, cov, moved, 0.9999)
    assert not startup_consistent(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2)), 0.9999)


def test_reach_is_three_sigma_of_the_major_axis() -> None:
    assert reach_m(np.diag([4.0, 1.0])) == pytest.approx(6.0)
    assert reach_m(np.diag([4.0, 1.0, 100.0])) == pytest.approx(6.0)


def test_settings_refuse_nonsense() -> None:
    with pytest.raises(ValueError, match="consensus_fixes"):
        IntegrityConfig(consensus_fixes=1)
    with pytest.raises(ValueError, match="coast_after_s"):
        IntegrityConfig(coast_after_s=0.0)
    with pytest.raises(ValueError, match="consensus_probability"):
        IntegrityConfig(consensus_probability=1.0)


def test_two_innovations_agree_within_the_growth_of_the_prediction_between_them() -> None:
    # The bound: the two fixes' covariances plus the part of the newer prediction's
    # covariance the older one lacks (a shrunken prediction adds nothing). Worked by hand
    # with diagonal covariances: the bound at 2 dof is -2 ln(1 - p).
    bound = -2.0 * math.log(1.0 - CFG.consensus_probability)
    var_fix = 0.5**2
    older = [
        Innovation(0, np.zeros(2), np.eye(2) * var_fix, np.diag([1.0, 9.0])),  # pred grows in x
        Innovation(1, np.zeros(2), np.eye(2) * var_fix, np.diag([16.0, 16.0])),  # shrinks
    ]
    inns = Innovations(CFG)
    for it in older:
        inns.add(it)
    new_pred = np.diag([9.0, 4.0])  # against the first: +8 in x, -5 in y (dropped)
    var_x = [2 * var_fix + 8.0, 2 * var_fix]  # the variance along x each pair is judged by
    for k, var in enumerate(var_x):
        edge = math.sqrt(bound * var)
        inside = Innovation(5, np.array([0.99 * edge, 0.0]), np.eye(2) * var_fix, new_pred)
        outside = Innovation(5, np.array([1.01 * edge, 0.0]), np.eye(2) * var_fix, new_pred)
        assert any(it is older[k] for it in inns.agreeing(inside, 1.0))
        assert not any(it is older[k] for it in inns.agreeing(outside, 1.0))
