"""Shared fixtures: real data beside the repository, and small synthetic orthophotos."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    """The real data folder (../shared/data); skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA}")
    return SHARED_DATA


def textured(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A seeded multi-scale texture, uint8 (H, W, 3), for rendering tests."""
    import cv2

    rng = np.random.default_rng(seed)
    acc = np.zeros((height, width), np.float32)
    for scale in (4, 16, 64):
        small = rng.normal(size=(height // scale + 2, width // scale + 2)).astype(np.float32)
        acc += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    acc = (acc - acc.mean()) / acc.std()
    grey = np.clip(128 + 35 * acc, 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)
