"""Settings of the back ends (`factors.backend`): iSAM2, fixed-lag smoother, batch LM."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from factors.recovery import RecoveryConfig

FACTORIZATIONS = ("QR", "CHOLESKY")
"""Factorizations the incremental back ends accept."""
RELINEARIZED_SYMBOLS = {"v": 3, "b": 6, "e": 2, "w": 2, "a": 1}
"""Variables (symbol: dimension) the per-type relinearization thresholds cover, besides
the poses "x" (`IsamConfig.rotation_relinearize_threshold`)."""


@dataclass(frozen=True, slots=True)
class IsamConfig:
    """iSAM2 settings, for `Isam2Backend` and inside `FixedLagBackend`.

    Defaults measured (tests/factors/test_backend.py, bench/backend.py, the simulated and
    KITTI flights of tests/geonav/test_fuse.py): QR never threw where CHOLESKY did
    (integration sigma 1e-4 with a 1 m start prior; GTSAM's own KITTI example) and costs
    about the same per update at this size. A relinearization threshold of 0.5 instead of
    GTSAM's 0.1 halves the median update of the fixed-lag smoother and cuts its p95 by
    2-3x (noisy fixes keep moving positions and velocities by more than 0.1), for
    position errors within 4% on the simulated flight and equal on KITTI; large rotation
    corrections happen at start-up, which geonav.nav.fuser solves in batch first.
    """

    factorization: str = "QR"
    """"QR" (robust) or "CHOLESKY" (GTSAM's default)."""
    relinearize_threshold: float = 0.5
    """Relinearize a variable whose delta exceeds this [tangent units: rad, m, m/s]."""
    rotation_relinearize_threshold: float | None = 0.05
    """... but a pose whose rotation delta exceeds this [rad] (None: as the rest): an
    attitude corrected by a few degrees (a gyro bias found) changes its IMU factors' linear
    model by more than a metre-sized position delta does."""
    relinearize_skip: int = 1
    """Check for relinearization every this many updates."""
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    """How to recover from an indeterminate system."""

    def __post_init__(self) -> None:
        if self.factorization not in FACTORIZATIONS:
            raise ValueError(
                f"factorization must be one of {FACTORIZATIONS}, got {self.factorization!r}"
            )
        if not (math.isfinite(self.relinearize_threshold) and self.relinearize_threshold > 0):
            raise ValueError(f"relinearize_threshold must be > 0, got {self.relinearize_threshold}")
        if self.relinearize_skip < 1:
            raise ValueError(f"relinearize_skip must be >= 1, got {self.relinearize_skip}")


@dataclass(frozen=True, slots=True)
class FixedLagConfig:
    """Fixed-lag smoother settings."""

    lag_s: float = 10.0
    """Variables older than this (behind the newest timestamp) are marginalized [s]."""
    marginalize_every_s: float = 5.0
    """Timestamps are rounded down to this step, so old variables leave in batches [s];
    0 marginalizes at every update. A batch costs about as much however many keyframes
    it holds (the affected part of the window is relinearized and eliminated again),
    so rarer batches make rarer slow steps."""
    isam: IsamConfig = field(default_factory=IsamConfig)
    """The smoother's iSAM2 settings."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lag_s) and self.lag_s > 0):
            raise ValueError(f"lag_s must be > 0, got {self.lag_s!r}")
        if not (math.isfinite(self.marginalize_every_s) and self.marginalize_every_s >= 0):
            raise ValueError(f"marginalize_every_s must be >= 0, got {self.marginalize_every_s}")


@dataclass(frozen=True, slots=True)
class BatchConfig:
    """Levenberg-Marquardt settings for `BatchBackend`."""

    max_iterations: int = 100
    """Iteration cap."""
    relative_error_tol: float = 1e-7
    """Stop when the error falls by less than this fraction."""
    absolute_error_tol: float = 1e-7
    """Stop when the error falls by less than this."""
    factorization: str = "QR"
    """Linear solver: "QR" (multifrontal QR) or "CHOLESKY" (multifrontal Cholesky)."""
    diagonal_damping: bool = True
    """Damp each variable by its own curvature (Marquardt) rather than all alike: with the
    latter, weakly determined directions (a heading, a bias) crawl to the optimum."""
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    """How to recover from an indeterminate system."""

    def __post_init__(self) -> None:
        if self.factorization not in FACTORIZATIONS:
            raise ValueError(
                f"factorization must be one of {FACTORIZATIONS}, got {self.factorization!r}"
            )
