"""Input preprocessing and the PCA baseline encoder (numpy only, no torch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geonav.codes.encoder import INPUT_NORMS, PcaEncoder, gradient_magnitude, preprocess
from tests.conftest import textured


def textured_views(n: int, seed: int = 0) -> np.ndarray:
    """n overlapping 160x320 crops of one texture, (n, 160, 320) uint8."""
    grey = textured(160 + 4 * n, 320 + 6 * n, seed=seed)[..., 0]
    return np.stack([grey[4 * i : 4 * i + 160, 6 * i : 6 * i + 320] for i in range(n)])


def test_gradient_magnitude_marks_edges_and_drops_tone_and_polarity() -> None:
    step = np.full((64, 96), 0.3, np.float32)
    step[:, 48:] = 0.7
    g = gradient_magnitude(step)
    # The edge lies between columns 47 and 48: the largest response is there, none far off.
    assert set(np.argmax(g, axis=1).tolist()) <= {47, 48}
    assert g[:, :30].max() < 1e-3 and g[:, 66:].max() < 1e-3 and g.max() > 0.2
    # Another date: darker, lower contrast, inverted: the same edges.
    x = textured_views(1, seed=3)[0].astype(np.float32) / 255
    other = 1.0 - (0.2 + 0.5 * x)
    assert np.abs(gradient_magnitude(other) - gradient_magnitude(x)).mean() < 0.01
    assert np.abs(preprocess((255 * other).astype(np.uint8), "grad")).max() <= 1.0


def test_pca_encoder_keeps_its_input_norm(tmp_path: Path) -> None:
    views = textured_views(40, seed=1)
    for norm in INPUT_NORMS:
        enc = PcaEncoder.fit(views, code_dim=16, small_hw=(20, 40), norm=norm)
        back = PcaEncoder.load(enc.save(tmp_path / f"{norm}.npz"))
        assert back.norm == norm
        assert np.array_equal(back.encode(views[:3]), enc.encode(views[:3]))
    # A file written before the norm was stored reads as the plain baseline.
    enc = PcaEncoder.fit(views, code_dim=16, small_hw=(20, 40))
    np.savez(tmp_path / "old.npz", mean=enc.mean, components=enc.components, small_hw=(20, 40))
    assert PcaEncoder.load(tmp_path / "old.npz").norm == "unit"
    # On edges, an inverted image (contrast reversed between dates) keeps its code.
    grad = PcaEncoder.fit(views, code_dim=16, small_hw=(20, 40), norm="grad")
    inv = 255 - views[:5]
    cos_grad = np.sum(grad.encode(views[:5]) * grad.encode(inv), axis=1)
    cos_unit = np.sum(enc.encode(views[:5]) * enc.encode(inv), axis=1)
    assert cos_grad.min() > 0.95 and cos_unit.max() < 0.0
    with pytest.raises(ValueError, match="norm"):
        PcaEncoder.fit(views, code_dim=4, norm="edges")


def test_encoding_is_normalising_then_encoding_the_normalised() -> None:
    # The localizer calls the two halves apart (normalise once, turn, encode); they must
    # give the codes `encode` gives.
    views = textured_views(12, seed=2)
    for norm in INPUT_NORMS:
        enc = PcaEncoder.fit(views, code_dim=8, small_hw=(20, 40), norm=norm)
        normed = enc.normalise(views[:4])
        assert normed.shape == (4, 160, 320) and normed.dtype == np.float32
        assert np.abs(enc.encode_normalised(normed) - enc.encode(views[:4])).max() < 1e-4
