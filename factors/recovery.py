"""Recovering from GTSAM's "indeterminate linear system" error.

GTSAM throws a RuntimeError, "Indeterminate linear system detected while working near
variable <key> (Symbol: x12)" (older releases spell it "Indeterminant"), when the linear
system is rank deficient (a variable nothing constrains) or too poorly conditioned for
Cholesky. This module names the key from the message (rendered with GTSAM's default key
formatter), builds a loose prior on it at its current value, and decides the next step
of a recovery (`Recovery.next_step`): first that prior, then a switch from CHOLESKY to QR,
then giving up with an `IndeterminateSystemError` that names the key. The back ends
(factors.backend) apply it.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass

import gtsam
import numpy as np

from factors.errors import IndeterminateSystemError

logger = logging.getLogger(__name__)

_INDETERMINATE = re.compile(r"Indetermina(?:nt|te) linear system", re.IGNORECASE)
_NEAR_VARIABLE = re.compile(r"near\s+variable\s+(\d+)", re.IGNORECASE)
_KEY_QUOTED = re.compile(r"key\s+[\"']([^\"']+)[\"']", re.IGNORECASE)


@dataclass(frozen=True, slots=True)
class RecoveryConfig:
    """The loose prior put on a variable GTSAM named in an indeterminate-system error."""

    max_attempts: int = 6
    """Rebuilds tried for one update before giving up."""
    rotation_sigma: float = 1.0
    """Prior sigma on a Pose3's or Rot3's rotation, per axis [rad]."""
    position_sigma_m: float = 100.0
    """Prior sigma on a Pose3's or Point3's position, per axis [m]."""
    velocity_sigma_mps: float = 10.0
    """Prior sigma on a velocity (any 3-vector), per axis [m/s]."""
    accel_bias_sigma_mps2: float = 1.0
    """Prior sigma on an accelerometer bias, per axis [m/s^2]."""
    gyro_bias_sigma_radps: float = 0.1
    """Prior sigma on a gyroscope bias, per axis [rad/s]."""
    vector_sigma: float = 100.0
    """Prior sigma on any other vector or scalar, per element [its units]."""


def key_name(key: int) -> str:
    """A key as GTSAM's default formatter writes it: ``x12`` for Symbol('x', 12)."""
    return str(gtsam.DefaultKeyFormatter(key))


def parse_indeterminate_key(message: str) -> int | None:
    """The key GTSAM named in an indeterminate-system message, or None.

    Returns None also for messages that are not about an indeterminate system.
    """
    if not _INDETERMINATE.search(message):
        return None
    m = _NEAR_VARIABLE.search(message)
    return int(m.group(1)) if m else None


def named_key(message: str) -> str:
    r"""The variable a GTSAM error message names, as its formatter writes it (``x12``), or "".

    Indeterminate systems name it by number ("near variable 8646911284551352332"); missing
    keys quote it ("the key \"x7\"", "for key 'x7'").
    """
    key = parse_indeterminate_key(message)
    if key is not None:
        return key_name(key)
    m = _KEY_QUOTED.search(message)
    return m.group(1) if m else ""


def is_indeterminate(exc: BaseException) -> bool:
    """True for GTSAM's indeterminate-linear-system RuntimeError."""
    return isinstance(exc, RuntimeError) and bool(_INDETERMINATE.search(str(exc)))


def recovery_prior(
    key: int, values: gtsam.Values, config: RecoveryConfig
) -> gtsam.NonlinearFactor | None:
    """A loose prior on `key` at its value in `values`; None if the type is not handled."""
    if not values.exists(key):
        return None
    rot, pos = config.rotation_sigma, config.position_sigma_m
    attempts = (
        (
            values.atPose3,
            lambda v: gtsam.PriorFactorPose3(
                key, v, gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [pos] * 3))
            ),
        ),
        (
            values.atConstantBias,
            lambda v: gtsam.PriorFactorConstantBias(
                key,
                v,
                gtsam.noiseModel.Diagonal.Sigmas(
                    np.array(
                        [config.accel_bias_sigma_mps2] * 3 + [config.gyro_bias_sigma_radps] * 3
                    )
                ),
            ),
        ),
        (
            values.atRot3,
            lambda v: gtsam.PriorFactorRot3(key, v, gtsam.noiseModel.Isotropic.Sigma(3, rot)),
        ),
        (
            values.atVector,
            lambda v: gtsam.PriorFactorVector(
                key,
                v,
                gtsam.noiseModel.Isotropic.Sigma(
                    len(v), config.velocity_sigma_mps if len(v) == 3 else config.vector_sigma
                ),
            ),
        ),
        (
            values.atPoint3,
            lambda v: gtsam.PriorFactorPoint3(key, v, gtsam.noiseModel.Isotropic.Sigma(3, pos)),
        ),
        (
            values.atDouble,
            lambda v: gtsam.PriorFactorDouble(
                key, v, gtsam.noiseModel.Isotropic.Sigma(1, config.vector_sigma)
            ),
        ),
    )
    for getter, make in attempts:
        try:
            value = getter(key)
        except RuntimeError:
            continue
        factor: gtsam.NonlinearFactor = make(value)
        return factor
    return None


class Recovery:
    """Shared bookkeeping: which keys got a prior, the current factorization, the log."""

    def __init__(self, factorization: str, config: RecoveryConfig) -> None:
        self.factorization = factorization
        self.config = config
        self.prior_keys: set[int] = set()
        self.log: list[str] = []

    def next_step(
        self, exc: RuntimeError, values: gtsam.Values, what: str
    ) -> gtsam.NonlinearFactor | None:
        """Decide how to recover from `exc`: a prior to add (returned) or a switch to QR.

        Raises:
            IndeterminateSystemError: Nothing is left to try.
        """
        key = parse_indeterminate_key(str(exc))
        name = key_name(key) if key is not None else ""
        if key is not None and key not in self.prior_keys:
            prior = recovery_prior(key, values, self.config)
            if prior is not None:
                self.prior_keys.add(key)
                self.log.append(f"prior on {name}")
                logger.warning(
                    "%s: indeterminate system near %s; adding a loose prior at its current "
                    "value and retrying",
                    what,
                    name,
                )
                return prior
        if self.factorization == "CHOLESKY":
            self.factorization = "QR"
            self.log.append(f"QR (near {name or 'unnamed key'})")
            logger.warning(
                "%s: indeterminate system near %s under CHOLESKY; switching to QR",
                what,
                name or "an unnamed key",
            )
            return None
        raise self.give_up(exc, what)

    def give_up(self, exc: RuntimeError | None, what: str) -> IndeterminateSystemError:
        """The error to raise when nothing is left to try, naming GTSAM's key."""
        key = parse_indeterminate_key(str(exc)) if exc is not None else None
        name = key_name(key) if key is not None else ""
        return IndeterminateSystemError(
            f"{what}: indeterminate linear system near {name or 'an unnamed key'} "
            f"(recoveries tried: {', '.join(self.log) or 'none'})",
            key,
            name,
        )


_VALUE_TYPES = ("Pose3", "Vector", "ConstantBias", "Rot3", "Point3", "Double", "NavState")


def value_type(values: gtsam.Values, key: int) -> str | None:
    """The type of `key` in `values` among the common ones ("Pose3", "Vector", ...), or None."""
    for name in _VALUE_TYPES:
        try:
            getattr(values, "at" + name)(key)
        except RuntimeError:
            continue
        return name
    return None
