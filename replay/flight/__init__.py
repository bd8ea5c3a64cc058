"""The EuRoC-layout flight folder: format, reader, importers and TUM trajectories."""

from __future__ import annotations
