"""Sensor effects: seeded, and the noise and vignetting the model promises."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geonav.imaging.lighting import CONDITIONS
from geonav.imaging.sensor import SensorEffects, apply_sensor, no_effects, sensor_preset


def noise_sigma_dn(effects: SensorEffects, value_dn: float) -> float:
    """Noise standard deviation of the model at a clean pixel value [DN] (`SensorEffects`)."""
    return math.sqrt(effects.noise_shot_gain * max(value_dn, 0.0) + effects.noise_read_dn**2)


def test_apply_sensor_is_seeded() -> None:
    view = np.random.default_rng(5).integers(0, 256, (48, 64), dtype=np.uint8)
    effects = SensorEffects()
    a = apply_sensor(view, effects, np.random.default_rng(42))
    b = apply_sensor(view, effects, np.random.default_rng(42))
    c = apply_sensor(view, effects, np.random.default_rng(43))
    assert a.shape == view.shape and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_no_effects_is_identity() -> None:
    view = np.random.default_rng(6).integers(0, 256, (20, 30), dtype=np.uint8)
    np.testing.assert_array_equal(apply_sensor(view, no_effects(), np.random.default_rng(0)), view)


@pytest.mark.parametrize("value_dn", [40, 128, 220])
def test_noise_std_matches_shot_plus_read_model(value_dn: int) -> None:
    effects = SensorEffects(
        noise_read_dn=2.0,
        noise_shot_gain=0.05,
        blur_sigma_px=0.0,
        vignetting=0.0,
        jpeg_quality=None,
    )
    view = np.full((256, 256), value_dn, dtype=np.uint8)
    out = apply_sensor(view, effects, np.random.default_rng(7)).astype(float)
    # Rounding to whole DN adds a uniform error of variance 1/12 to the model's.
    expected = math.sqrt(0.05 * value_dn + 2.0**2 + 1 / 12)
    assert out.std() == pytest.approx(expected, rel=0.02)  # 65,536 pixels: SE 0.3%
    assert abs(out.mean() - value_dn) < 0.1


def test_vignetting_darkens_corners() -> None:
    effects = SensorEffects(
        noise_read_dn=0.0,
        noise_shot_gain=0.0,
        blur_sigma_px=0.0,
        vignetting=0.25,
        jpeg_quality=None,
    )
    view = np.full((60, 80), 200, dtype=np.uint8)
    out = apply_sensor(view, effects, np.random.default_rng(0)).astype(float)
    centre = out[28:32, 38:42].mean()
    assert centre >= 199.0
    for corner in (out[0, 0], out[0, -1], out[-1, 0], out[-1, -1]):
        assert corner == pytest.approx(200.0 * 0.75, abs=1.0)


def test_jpeg_round_trip_changes_the_image() -> None:
    view = np.random.default_rng(8).integers(0, 256, (64, 64), dtype=np.uint8)
    base = dict(noise_read_dn=0.0, noise_shot_gain=0.0, blur_sigma_px=0.0, vignetting=0.0)
    raw = apply_sensor(view, SensorEffects(**base, jpeg_quality=None), np.random.default_rng(0))
    jpg = apply_sensor(view, SensorEffects(**base, jpeg_quality=85), np.random.default_rng(0))
    np.testing.assert_array_equal(raw, view)
    assert not np.array_equal(raw, jpg)


def test_low_light_presets_are_noisier() -> None:
    noon = sensor_preset("noon")
    for name in ("sunrise", "evening", "sunset"):
        preset = sensor_preset(name)
        assert preset.noise_read_dn > noon.noise_read_dn
        assert noise_sigma_dn(preset, 100.0) > noise_sigma_dn(noon, 100.0)
    assert all(isinstance(sensor_preset(n), SensorEffects) for n in CONDITIONS)


def test_unknown_condition_has_no_sensor_preset() -> None:
    with pytest.raises(ValueError, match="midnight"):
        sensor_preset("midnight")


def test_bad_sensor_arguments_raise() -> None:
    with pytest.raises(ValueError):
        SensorEffects(jpeg_quality=0)
    with pytest.raises(ValueError):
        SensorEffects(vignetting=1.0)
    with pytest.raises(ValueError):
        apply_sensor(np.zeros((4, 4), np.float32), SensorEffects(), np.random.default_rng(0))
