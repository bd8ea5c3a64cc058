"""Cameras, the renderer of reference and live views, and appearance (lighting, sensor)."""

from __future__ import annotations
