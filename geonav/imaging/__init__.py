"""Cameras, the renderer of reference and live views, lighting, sensor effects, augmentation."""

from __future__ import annotations
