"""The flight simulator: trajectories, IMU and rendered camera frames."""

from __future__ import annotations
