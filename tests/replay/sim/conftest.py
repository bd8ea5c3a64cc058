"""A two-minute flight along a path with two corners, shared by the simulator's tests."""

from __future__ import annotations

import pytest

from geonav.geo.path import PathPolyline
from replay.sim.trajectory import Trajectory, TrajectoryConfig

CORNERS_XY = [[0.0, 0.0], [300.0, 0.0], [300.0, 200.0], [100.0, 250.0]]
"""Vertices of the path [m]: a 90 deg and a 76 deg corner."""


@pytest.fixture(scope="module")
def path() -> PathPolyline:
    return PathPolyline.from_world_xy(CORNERS_XY)


@pytest.fixture(scope="module")
def flight(path: PathPolyline) -> Trajectory:
    """Two minutes along a path with a 90 deg and a 76 deg corner, both flown through."""
    return Trajectory.along(path, TrajectoryConfig(cruise_speed_mps=5.0, duration_s=120.0))
