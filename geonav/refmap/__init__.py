"""The reference grid, the map folder and its code store."""

from __future__ import annotations
