"""geonav.nav.solver_restart: GTSAM failing in the middle of a flight does not end the run.

Each test provokes one real GTSAM failure at one keyframe of the simulated flight of
test_fuser.py (fixes at 10 Hz, sigma 1 m) by handing the online back end, once, a graph
GTSAM cannot take: a rank-deficient one, a factor on a key that has no value, a keyframe's
values without its factors (the Bayes tree then has no clique for them), a timestamp
for a key with no value. The run must go on to the IMU's end with a pose at every
keyframe, record the failure at that keyframe, and stay as accurate and consistent as
the undisturbed run.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import Q, W, X

from factors.backend import FixedLagBackend, FixedLagConfig, IsamConfig
from factors.recovery import RecoveryConfig
from geonav.nav.config import FuseConfig
from geonav.nav.fix_stream import fuse_fixes
from geonav.records import FusionResult
from tests.geonav.nav.test_fuser import CHI2_2DOF_3SIGMA, SimFlight, horizontal_errors, sim

__all__ = ["sim"]  # the fixture

logger = logging.getLogger(__name__)

AT_KEYFRAME = 300
"""The keyframe whose update is broken (30 s into the flight, cruising)."""


def _broken(kind: str, graph: Any, values: Any, stamps: dict[int, float]) -> tuple[Any, Any, Any]:
    graph, values, stamps = gtsam.NonlinearFactorGraph(graph), gtsam.Values(values), dict(stamps)
    t = stamps[X(AT_KEYFRAME)]
    unit = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    if kind == "indeterminate":  # two new variables tied only to each other
        graph.add(gtsam.BetweenFactorVector(W(90_001), W(90_002), np.zeros(2), unit))
        values.insert(W(90_001), np.zeros(2))
        values.insert(W(90_002), np.zeros(2))
        stamps.update({W(90_001): t, W(90_002): t})
    elif kind == "missing_key":  # a factor on a key nothing gave a value
        graph.add(gtsam.PriorFactorVector(Q(3), np.zeros(2), unit))
    elif kind == "bayes_tree":  # the keyframe's values without its factors
        graph = gtsam.NonlinearFactorGraph()
    elif kind == "timestamp":  # the fixed-lag smoother's bookkeeping
        stamps[Q(4)] = t
    return graph, values, stamps


@pytest.fixture
def break_once(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """Break the online update of keyframe `AT_KEYFRAME` once, the way kind[0] names."""
    kind: list[str] = []
    add = FixedLagBackend.add

    def broken_add(self: FixedLagBackend, graph: Any, values: Any, stamps: Any) -> None:
        if kind and X(AT_KEYFRAME) in stamps and values.exists(X(AT_KEYFRAME)):
            graph, values, stamps = _broken(kind.pop(), graph, values, stamps)
        add(self, graph, values, stamps)

    monkeypatch.setattr(FixedLagBackend, "add", broken_add)
    yield kind


def _run(sim: SimFlight, cfg: FuseConfig | None = None) -> tuple[FusionResult, float, float]:
    res = fuse_fixes(sim.imu, sim.fixes, sim.altitude, sim.noise, mode="online", config=cfg)
    err, nees = horizontal_errors(sim, res)
    rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    return res, rmse, float(np.mean(nees <= CHI2_2DOF_3SIGMA))


@pytest.fixture(scope="module")
def undisturbed(sim: SimFlight) -> tuple[FusionResult, float, float]:
    return _run(sim)


@pytest.mark.parametrize(
    ("kind", "key", "backend_cures"),
    [
        ("indeterminate", "w90001", False),
        ("missing_key", "q3", False),
        ("bayes_tree", "", False),
        ("timestamp", "q4", False),
        ("indeterminate", "w90001", True),
    ],
)
def test_a_solver_failure_mid_flight_restarts_the_smoother(
    sim: SimFlight,
    undisturbed: tuple[FusionResult, float, float],
    break_once: list[str],
    kind: str,
    key: str,
    backend_cures: bool,
) -> None:
    # With the back end's own recovery off, the indeterminate system reaches the fuser as
    # IndeterminateSystemError; with it on (the default) a loose prior on w90001 cures it.
    cfg = FuseConfig()
    if not backend_cures:
        recovery = RecoveryConfig(max_attempts=0)
        cfg = replace(cfg, fixed_lag=FixedLagConfig(isam=IsamConfig(recovery=recovery)))
    base, base_rmse, base_inside = undisturbed
    break_once.append(kind)
    res, rmse, inside = _run(sim, cfg)
    assert not break_once  # the failure was provoked
    # a pose at every keyframe, to the IMU's end
    assert res.t_ns.tolist() == base.t_ns.tolist()
    assert np.all(np.isfinite(res.world_T_body)) and np.all(np.isfinite(res.cov_enu_m2))
    t_at = int(base.t_ns[AT_KEYFRAME])
    assert [r.keyframe for r in res.recoveries] == [AT_KEYFRAME]
    rec = res.recoveries[0]
    assert rec.t_ns == t_at and rec.key == key and rec.cause
    if backend_cures:
        assert rec.action == "prior on w90001"
    else:
        assert rec.action == f"restarted from x{AT_KEYFRAME - 1}"
    logger.info(
        "%s: %.3f m, %.3f inside 3 sigma (undisturbed %.3f m, %.3f)",
        kind,
        rmse,
        inside,
        base_rmse,
        base_inside,
    )
    assert rmse < 1.1 * base_rmse and inside >= base_inside - 0.01


def test_a_keyframe_that_fails_again_is_solved_without_its_fix(
    sim: SimFlight, undisturbed: tuple[FusionResult, float, float], break_once: list[str]
) -> None:
    base, base_rmse, _ = undisturbed
    break_once += ["missing_key", "missing_key"]
    res, rmse, inside = _run(sim)
    assert not break_once
    assert res.t_ns.tolist() == base.t_ns.tolist()
    assert [r.action for r in res.recoveries] == [
        f"restarted from x{AT_KEYFRAME - 1}",
        f"restarted from x{AT_KEYFRAME - 1} without its fix",
    ]
    assert base.fix_accepted[AT_KEYFRAME] and not res.fix_accepted[AT_KEYFRAME]
    assert rmse < 1.1 * base_rmse and inside > 0.99


def test_offline_smoothing_that_fails_keeps_the_online_states(
    sim: SimFlight, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The graph kept for the offline batch gets a factor on a key with no value at
    # keyframe 300 (the online smoother never sees it): the batch fails, the run keeps
    # the online states and says so.
    from geonav.nav.fuser import Fuser

    keep = Fuser.keep

    def broken_keep(self: Fuser, k: int, kf: Any, g: Any, alt: Any) -> None:
        keep(self, k, kf, g, alt)
        if k == AT_KEYFRAME:
            unit = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
            self.graph.add(gtsam.PriorFactorVector(Q(3), np.zeros(2), unit))

    online = fuse_fixes(sim.imu, sim.fixes, sim.altitude, sim.noise, mode="online")
    monkeypatch.setattr(Fuser, "keep", broken_keep)
    res = fuse_fixes(sim.imu, sim.fixes, sim.altitude, sim.noise, mode="offline")
    (rec,) = res.recoveries
    assert rec.action == "online states kept" and rec.keyframe == -1 and rec.key == "q3"
    assert np.allclose(res.world_T_body, online.world_T_body)
    assert np.allclose(res.cov_enu_m2, online.cov_enu_m2)
