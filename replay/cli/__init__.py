"""The ``geonav`` command: one module per command, one ``main``."""

from __future__ import annotations
