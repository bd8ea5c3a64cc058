"""Importers into the flight folder layout: PX4 ULog files and ROS 1 / ROS 2 bags.

The stages live in their own modules: `replay.import_ulog` (PX4 ULog via pyulog),
`replay.import_bag` (ROS bags via rosbags), and `replay.import_common` (the cleaning of
streams and the writing through `replay.flight_format.FlightWriter` that both share).
This module re-exports the public entry points.
"""

from __future__ import annotations

from replay.import_bag import import_bag
from replay.import_common import pressure_altitude_m
from replay.import_ulog import import_ulog

__all__ = ["import_bag", "import_ulog", "pressure_altitude_m"]
