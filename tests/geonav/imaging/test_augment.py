"""Training views augmented as a live camera sees them."""

from __future__ import annotations

import numpy as np
import pytest

from geonav.imaging.augment import augment_view, augment_views, geometric_jitter
from geonav.imaging.lighting import condition_lighting, relight


def test_augment_view_matches_a_grey_scene_relit_and_sensed() -> None:
    view = np.tile(np.linspace(20, 230, 64).astype(np.uint8), (32, 1))
    # Without sensor effects, a grey pixel relit is what relight gives its grey RGB, in luma.
    rgb = relight(np.repeat(view[:, :, None], 3, axis=2), condition_lighting("evening"))
    expected = np.rint(rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32))
    a = augment_view(view, "evening", np.random.default_rng(0))
    b = augment_view(view, "evening", np.random.default_rng(0))
    assert np.array_equal(a, b)  # seeded
    # Sensor noise, blur, vignetting and JPEG around the relit values: close, not equal.
    centre = (slice(8, 24), slice(16, 48))
    diff = a[centre].astype(float) - expected[centre]
    assert 0 < np.abs(diff).mean() < 8
    # Evening is darker than noon for the same scene.
    noon = augment_view(view, "noon", np.random.default_rng(0))
    assert a.mean() < noon.mean()
    batch = augment_views(np.stack([view] * 12), np.random.default_rng(1))
    assert batch.shape == (12, 32, 64) and len({int(x.mean()) for x in batch}) > 2


def test_geometric_jitter_is_seeded_bounded_and_off_at_zero() -> None:
    view = np.tile(np.linspace(20, 230, 320).astype(np.uint8), (160, 1))
    view[70:90, 150:170] = 255
    a = geometric_jitter(view, np.random.default_rng(0), 0.3, 0.03)
    assert np.array_equal(a, geometric_jitter(view, np.random.default_rng(0), 0.3, 0.03))
    # 0.3 deg at f = 160 px moves the centre by at most 0.9 px; 3% by at most 0.3 px there.
    ys, xs = np.nonzero(a == 255)
    assert abs(xs.mean() - 159.5) < 1.5 and abs(ys.mean() - 79.5) < 1.5
    assert not np.array_equal(a, view)
    assert np.array_equal(geometric_jitter(view, np.random.default_rng(0), 0.0, 0.0), view)
    with pytest.raises(ValueError, match="tilt_deg"):
        geometric_jitter(view, np.random.default_rng(0), -1.0, 0.0)
    batch = augment_views(np.stack([view] * 4), np.random.default_rng(1), 0.3, 0.03)
    assert batch.shape == (4, 160, 320)
