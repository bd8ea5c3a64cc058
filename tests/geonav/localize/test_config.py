"""The localizer's settings refuse what it cannot do."""

from __future__ import annotations

import pytest

from geonav.localize.config import LocalizerConfig


def test_config_refusals() -> None:
    with pytest.raises(ValueError, match="heading_angles_deg"):
        LocalizerConfig(heading_angles_deg=(1.0,))
    with pytest.raises(ValueError, match="heading_estimator"):
        LocalizerConfig(heading_estimator="median")
    with pytest.raises(ValueError, match="heading_border"):
        LocalizerConfig(heading_border="wrap")
    assert LocalizerConfig().heading_angles_deg == tuple(float(a) for a in range(-5, 6))
