"""CRS and the local ENU frame, orthophoto I/O, waypoints and paths."""

from __future__ import annotations
