"""Exceptions of the factors package.

`FactorsError` is the base of every error this package raises on bad data; the
narrower classes say which kind. Bad arguments (wrong shapes, unknown names)
raise `ValueError` as usual.
"""

from __future__ import annotations


class FactorsError(Exception):
    """Base class of every error the factors package raises on bad data."""


class DegenerateCovarianceError(FactorsError):
    """A covariance that is not finite, not symmetric or not positive definite."""


class IndeterminateSystemError(FactorsError):
    """GTSAM found the linear system indeterminate and recovery did not help.

    Attributes:
        key: The variable GTSAM named (None when the message did not name one).
        key_name: The key as GTSAM's default formatter writes it (``x12``), or "".
    """

    def __init__(self, message: str, key: int | None = None, key_name: str = "") -> None:
        super().__init__(message)
        self.key = key
        self.key_name = key_name
