"""Exceptions of the geonav package.

`InputError` is a user mistake (a missing file, a malformed path, a bad
argument): the CLI prints its message on one line and exits with status 2.
Every other `GeonavError` exits with status 1, also on one line.
"""

from __future__ import annotations


class GeonavError(Exception):
    """Base class of every error geonav raises on bad data."""


class InputError(GeonavError):
    """Bad input from the user; the message names the file and what was expected."""
