"""The procedural world: the embedded default orthophoto, heights and path."""

from __future__ import annotations
