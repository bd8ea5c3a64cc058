"""The heading stage: rotated and magnified views against the renderer's truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geonav.codes.encoder import Encoder, PcaEncoder
from geonav.localize.config import LocalizerConfig
from geonav.localize.heading import HeadingFix, heading_from_codes, rotate_images
from geonav.refmap.store import ReferenceMap


def _centre_ncc(a: np.ndarray, b: np.ndarray) -> float:
    x, y = a[40:120, 80:240].astype(float), b[40:120, 80:240].astype(float)
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))


def test_ccw_image_rotation_undoes_a_ccw_yaw(refmap: ReferenceMap) -> None:
    # Independent of any encoder: the view at yaw beta + 3 deg, rotated +3 deg with cv2
    # (CCW on the screen), is the view at beta; rotated -3 deg it is not.
    pose = refmap.grid.world_xyyaw[15 * 9 + 4].copy()
    ref = refmap.renderer.render(pose)
    turned = refmap.renderer.render(pose + [0.0, 0.0, math.radians(3.0)])
    plus, minus = rotate_images(turned, [3.0, -3.0])
    assert _centre_ncc(plus, ref) > 0.97
    assert _centre_ncc(minus, ref) < _centre_ncc(turned, ref) < _centre_ncc(plus, ref)
    assert np.array_equal(rotate_images(turned, [0.0])[0], turned)


def test_magnifying_by_the_altitude_ratio_undoes_a_higher_view(refmap: ReferenceMap) -> None:
    # The renderer is the truth: the view from 10% higher, magnified 1.1x about the centre,
    # is the view from the map's altitude; shrunk instead, it is further from it.
    pose = refmap.grid.world_xyyaw[15 * 9 + 4].copy()
    h0 = refmap.altitude_m
    ref = refmap.renderer.render(pose)
    high = refmap.renderer.render(pose, altitude_m=1.1 * h0)
    (up,) = rotate_images(high, [0.0], scale=1.1)
    (down,) = rotate_images(high, [0.0], scale=1 / 1.1)
    assert _centre_ncc(up, ref) > 0.97
    assert _centre_ncc(down, ref) < _centre_ncc(high, ref) < _centre_ncc(up, ref)
    # Turned and lower at once: one warp undoes both.
    low_turned = refmap.renderer.render(pose + [0.0, 0.0, math.radians(2.0)], altitude_m=0.9 * h0)
    assert _centre_ncc(rotate_images(low_turned, [2.0], scale=0.9)[0], ref) > 0.97
    with pytest.raises(ValueError, match="scale"):
        rotate_images(high, [0.0], scale=0.0)


OFFSETS_DEG = (-4.0, -2.5, -1.3, 0.0, 0.7, 2.0, 3.0, 4.4)


def estimate_heading(
    encoder: Encoder,
    live_u8: np.ndarray,
    best_code: np.ndarray,
    beta_rad: float,
    config: LocalizerConfig,
) -> HeadingFix:
    """The heading search on its own: the live image rotated by every angle, encoded as one
    batch, against one reference's code (what `Localizer` does after the position stage)."""
    angles_deg = np.asarray(config.heading_angles_deg, dtype=np.float64)
    codes = encoder.encode(rotate_images(live_u8, angles_deg, config.heading_border))
    return heading_from_codes(
        codes, np.radians(angles_deg), best_code, beta_rad, config.heading_estimator
    )


@pytest.mark.parametrize(("estimator", "tol_deg"), [("parabola", 0.3), ("paper", 0.6)])
def test_heading_recovered_from_a_rotated_view(
    refmap: ReferenceMap, estimator: str, tol_deg: float
) -> None:
    i = 15 * 9 + 4  # station 7.5 m, on the path
    enc = refmap.encoder()
    beta = float(refmap.grid.world_xyyaw[i, 2])
    cfg = LocalizerConfig(heading_estimator=estimator)
    offsets = OFFSETS_DEG if estimator == "parabola" else OFFSETS_DEG[1:-1]
    for d in offsets:
        pose = refmap.grid.world_xyyaw[i] + [0.0, 0.0, math.radians(d)]
        hf = estimate_heading(enc, refmap.renderer.render(pose), refmap.codes([i])[0], beta, cfg)
        err = math.degrees(math.remainder(hf.yaw_rad - pose[2], math.tau))
        assert abs(err) < tol_deg, (d, err)
        assert hf.std_yaw_rad >= math.radians(1.0) / math.sqrt(12.0)


@pytest.mark.parametrize("norm", ["lcn", "grad"])
def test_heading_recovered_from_the_normalised_image_turned(
    refmap: ReferenceMap, norm: str
) -> None:
    # What the localizer does: normalise the live image once, turn the normalised image.
    # The renderer's rotated views are the truth; an encoder on edges or local contrast
    # finds their heading as the plain one does from the turned grey image.
    i = 15 * 9 + 4
    enc = PcaEncoder.fit(
        refmap.views(np.arange(0, len(refmap), 3)), code_dim=32, small_hw=(40, 80), norm=norm
    )
    beta = float(refmap.grid.world_xyyaw[i, 2])
    best = enc.encode(refmap.view(i)[None])[0]
    angles_deg = np.asarray(LocalizerConfig().heading_angles_deg, dtype=np.float64)
    for d in OFFSETS_DEG[1:-1]:
        pose = refmap.grid.world_xyyaw[i] + [0.0, 0.0, math.radians(d)]
        live = enc.normalise(refmap.renderer.render(pose)[None])
        turned = rotate_images(live[0], angles_deg)
        assert turned.dtype == np.float32
        codes = enc.encode_normalised(turned)
        hf = heading_from_codes(codes, np.radians(angles_deg), best, beta, "parabola")
        err = math.degrees(math.remainder(hf.yaw_rad - pose[2], math.tau))
        assert abs(err) < 0.3, (d, err)
