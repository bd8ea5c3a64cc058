"""factors.recovery: the key GTSAM names, and the loose prior put on it."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from factors.recovery import RecoveryConfig, key_name, parse_indeterminate_key, recovery_prior


def test_parse_the_key_gtsam_names() -> None:
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PoseTranslationPrior3D(X(12), gtsam.Pose3(), gtsam.noiseModel.Unit.Create(3)))
    values = gtsam.Values()
    values.insert(X(12), gtsam.Pose3())
    with pytest.raises(RuntimeError) as info:
        gtsam.ISAM2().update(graph, values)
    assert parse_indeterminate_key(str(info.value)) == X(12)
    assert key_name(X(12)) == "x12"
    old = "Indeterminant linear system detected while working near variable 7 (Symbol: ...)."
    assert parse_indeterminate_key(old) == 7
    assert parse_indeterminate_key("some other error near variable 7") is None


def test_recovery_prior_for_each_value_type() -> None:
    v = gtsam.Values()
    pose = gtsam.Pose3(gtsam.Rot3.Yaw(0.3), np.array([1.0, 2.0, 3.0]))
    v.insert(X(1), pose)
    v.insert(V(1), np.array([1.0, 0.0, 0.0]))
    v.insert(B(1), gtsam.imuBias.ConstantBias())
    v.insert(gtsam.symbol("p", 1), gtsam.Rot3())
    v.insert(gtsam.symbol("s", 1), 2.5)
    cfg = RecoveryConfig()
    for key in (X(1), V(1), B(1), gtsam.symbol("p", 1), gtsam.symbol("s", 1)):
        prior = recovery_prior(key, v, cfg)
        assert prior is not None and prior.error(v) == pytest.approx(0.0, abs=1e-12)
    # Loose: 1 m off costs (1 / 100 m)^2 / 2.
    moved = gtsam.Values()
    moved.insert(X(1), gtsam.Pose3(pose.rotation(), pose.translation() + [1.0, 0, 0]))
    prior = recovery_prior(X(1), v, cfg)
    assert prior is not None and 2 * prior.error(moved) == pytest.approx(1e-4, rel=1e-6)
    assert recovery_prior(X(9), v, cfg) is None
