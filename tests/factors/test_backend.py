"""factors.backend: three back ends that agree, stay bounded, and survive indeterminate systems."""

from __future__ import annotations

import math
from collections.abc import Iterator

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from factors.backend import (
    BatchBackend,
    BatchConfig,
    FixedLagBackend,
    FixedLagConfig,
    Isam2Backend,
    IsamConfig,
)
from factors.errors import IndeterminateSystemError
from factors.imu import ImuNoise, preintegration_params
from factors.recovery import RecoveryConfig

DT = 0.1  # keyframe interval [s]
RATE = 200.0


Step = tuple[gtsam.NonlinearFactorGraph, gtsam.Values, dict[int, float]]


def imu_chain(
    n: int, integration_sigma: float = 1e-3, start_sigma_m: float = 1.0, fix_every: int = 1
) -> Iterator[Step]:
    """A 5 m/s turn from ConstantTwistScenario: priors, then IMU factors and xy(z) fixes."""
    scenario = gtsam.ConstantTwistScenario(np.array([0, 0, 0.1]), np.array([5.0, 0, 0]))
    params = preintegration_params(ImuNoise(integration_sigma=integration_sigma))
    runner = gtsam.ScenarioRunner(scenario, params, 1 / RATE, gtsam.imuBias.ConstantBias())
    nav0 = scenario.navState(0)
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(
        gtsam.PriorFactorPose3(
            X(0),
            nav0.pose(),
            gtsam.noiseModel.Diagonal.Sigmas(np.r_[[0.1] * 3, [start_sigma_m] * 3]),
        )
    )
    g.add(gtsam.PriorFactorVector(V(0), nav0.velocity(), gtsam.noiseModel.Isotropic.Sigma(3, 0.5)))
    g.add(
        gtsam.PriorFactorConstantBias(
            B(0),
            gtsam.imuBias.ConstantBias(),
            gtsam.noiseModel.Diagonal.Sigmas(np.r_[[0.03] * 3, [1e-3] * 3]),
        )
    )
    v.insert(X(0), nav0.pose())
    v.insert(V(0), nav0.velocity())
    v.insert(B(0), gtsam.imuBias.ConstantBias())
    yield g, v, {X(0): 0.0, V(0): 0.0, B(0): 0.0}
    steps = round(DT * RATE)
    for k in range(1, n):
        pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
        for j in range(steps):
            t = (k - 1) * DT + j / RATE
            pim.integrateMeasurement(runner.actualSpecificForce(t), scenario.omega_b(t), 1 / RATE)
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        g.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        nav = scenario.navState(k * DT)
        if k % fix_every == 0:
            fix = gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0, 1.0, 0.5]))
            g.add(gtsam.PoseTranslationPrior3D(X(k), nav.pose(), fix))
        v.insert(X(k), nav.pose())
        v.insert(V(k), nav.velocity())
        v.insert(B(k), gtsam.imuBias.ConstantBias())
        t_k = k * DT
        yield g, v, {X(k): t_k, V(k): t_k, B(k): t_k}


def run(backend: Isam2Backend | FixedLagBackend | BatchBackend, steps: Iterator[Step]) -> int:
    n = 0
    for g, v, stamps in steps:
        backend.add(g, v, stamps)
        if not isinstance(backend, BatchBackend):
            backend.update()
        n += 1
    if isinstance(backend, BatchBackend):
        backend.update()
    return n


def provoke(backend: Isam2Backend | FixedLagBackend | BatchBackend, step: int = 1) -> None:
    """Add a pose at `step` that only an xyz prior constrains: rotation is indeterminate."""
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(
        gtsam.PoseTranslationPrior3D(X(1000), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(3, 1))
    )
    v.insert(X(1000), gtsam.Pose3(gtsam.Rot3.Yaw(0.5), np.array([1.0, 2.0, 3.0])))
    backend.add(g, v, {X(1000): step * DT})


def test_the_three_back_ends_agree() -> None:
    n = 60
    isam, lag, batch = Isam2Backend(), FixedLagBackend(FixedLagConfig(lag_s=2.0)), BatchBackend()
    for backend in (isam, lag, batch):
        assert run(backend, imu_chain(n)) == n
    last = X(n - 1)
    ref = batch.estimate().atPose3(last)
    for backend in (isam, lag):
        est = backend.estimate().atPose3(last)
        assert np.linalg.norm(est.translation() - ref.translation()) < 1e-3
        assert np.allclose(
            backend.marginal_covariance(last), batch.marginal_covariance(last), rtol=0.02, atol=1e-9
        )
    # Joint marginals: the batch's against gtsam.Marginals on its graph; the others' against
    # the batch's; the diagonal blocks are the single marginals.
    keys = [X(n - 2), V(n - 1), X(n - 1)]
    ref_joint = gtsam.Marginals(batch.graph, batch.estimate()).jointMarginalCovariance(keys)
    ref_joint = ref_joint.fullMatrix()
    assert ref_joint.shape == (15, 15)
    for backend in (isam, lag, batch):
        joint = backend.joint_marginal_covariance(keys)
        assert np.allclose(joint, ref_joint, rtol=0.02, atol=1e-9)
        assert np.allclose(joint[9:, 9:], backend.marginal_covariance(X(n - 1)), rtol=1e-6)
        assert abs(joint[0, 9]) > 1e-3 * math.sqrt(joint[0, 0] * joint[9, 9])  # coupled
    # The fixed-lag smoother keeps a bounded window: lag 2 s + up to 1 s batching.
    assert lag.estimate().size() <= 3 * (3.0 / DT + 2)
    assert isam.estimate().size() == 3 * n


def test_estimate_of_chosen_keys() -> None:
    lag, isam = FixedLagBackend(), Isam2Backend()
    for backend in (lag, isam):
        run(backend, imu_chain(10))
        some = backend.estimate([X(9), V(9), B(9)])
        assert some.size() == 3 and np.allclose(
            some.atVector(V(9)), backend.estimate().atVector(V(9))
        )


@pytest.mark.parametrize("kind", ["isam2", "fixed_lag", "batch"])
def test_a_pose_with_no_rotation_prior_is_recovered(kind: str) -> None:
    backend = {
        "isam2": lambda: Isam2Backend(),
        "fixed_lag": lambda: FixedLagBackend(FixedLagConfig(lag_s=1.0)),
        "batch": lambda: BatchBackend(),
    }[kind]()
    steps = list(imu_chain(30))
    for k, (g, v, stamps) in enumerate(steps):
        backend.add(g, v, stamps)
        if k == 15:
            provoke(backend, k)
        if kind != "batch":
            backend.update()
    if kind == "batch":
        backend.update()
    cov = backend.marginal_covariance(X(1000))  # the batch notices it here, at elimination
    assert backend.recoveries == ["prior on x1000"]
    # The loose prior (1 rad, 100 m) fixed the rotation at its value; the xyz prior stands.
    assert np.allclose(np.diag(cov)[:3], 1.0, rtol=1e-3)
    assert np.allclose(np.diag(cov)[3:], 1 / (1 + 1e-4), rtol=1e-6)
    pose = backend.estimate().atPose3(X(1000))
    assert gtsam.Rot3.Logmap(pose.rotation()) == pytest.approx([0, 0, 0.5], abs=1e-9)
    # ... and the run went on: the chain is intact.
    scenario_end = 29 * DT * 5.0
    assert backend.estimate().atPose3(X(29)).translation()[0] > 0.5 * scenario_end


@pytest.mark.parametrize("kind", ["isam2", "fixed_lag"])
def test_cholesky_with_a_tiny_integration_sigma_throws_and_is_recovered(kind: str) -> None:
    # Integration covariance 1e-8 with a 1 m start prior: GTSAM's CHOLESKY throws on the
    # first update (raw, below); the back end names the key, tries a prior, then QR.
    raw = gtsam.ISAM2Params()
    raw.setFactorization("CHOLESKY")
    isam = gtsam.ISAM2(raw)
    first = list(imu_chain(3, integration_sigma=1e-4))
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for g, v, _ in first:
        graph.push_back(g)
        values.insert(v)
    with pytest.raises(RuntimeError, match="Indeterminate"):
        isam.update(graph, values)

    cholesky = IsamConfig(factorization="CHOLESKY")
    backend = (
        Isam2Backend(cholesky)
        if kind == "isam2"
        else FixedLagBackend(FixedLagConfig(isam=cholesky))
    )
    run(backend, imu_chain(40, integration_sigma=1e-4))
    assert backend.factorization == "QR"
    assert any(r.startswith("QR") for r in backend.recoveries)
    default = Isam2Backend() if kind == "isam2" else FixedLagBackend()
    run(default, imu_chain(40, integration_sigma=1e-4))  # QR, the default: nothing to recover
    assert default.recoveries == []
    a, b = (x.estimate().atPose3(X(39)).translation() for x in (backend, default))
    assert np.linalg.norm(a - b) < 1e-3


def test_unrecoverable_system_raises_with_the_key() -> None:
    backend = Isam2Backend(IsamConfig(recovery=RecoveryConfig(max_attempts=0)))
    run(backend, imu_chain(3))
    provoke(backend)
    with pytest.raises(IndeterminateSystemError, match="x1000") as info:
        backend.update()
    assert info.value.key == X(1000) and info.value.key_name == "x1000"


def test_fixed_lag_needs_timestamps() -> None:
    g, v, _ = next(imu_chain(1))
    with pytest.raises(ValueError, match="timestamp for b0, v0, x0"):
        FixedLagBackend().add(g, v, {})
    with pytest.raises(ValueError):
        FixedLagConfig(lag_s=0.0)
    with pytest.raises(ValueError):
        IsamConfig(factorization="LDL")
    with pytest.raises(ValueError):
        BatchConfig(factorization="SVD")


def test_the_default_integration_sigma_keeps_cholesky_well_posed() -> None:
    # ImuNoise's integration_sigma default (1e-3) is the floor that keeps CHOLESKY working
    # with the same 1 m start prior that makes 1e-4 throw (test above).
    backend = Isam2Backend(IsamConfig(factorization="CHOLESKY"))
    run(backend, imu_chain(40))
    assert backend.recoveries == [] and backend.factorization == "CHOLESKY"
