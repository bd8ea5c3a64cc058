"""Image pairs of a place on two dates: found, co-registered, given a world file and a path."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from geonav.errors import InputError
from replay.runs.image_pairs import (
    coregister,
    find_pairs,
    foreign_ortho,
    local_ortho,
    pair_path,
)
from tests.conftest import textured


def _pair(root: Path, name: str, seed: int, shift_px: tuple[int, int] = (0, 0)) -> None:
    """A 100 x 80 m place (0.5 m pixels) and its 'later' image: lower contrast, blurred,
    with a new 'building' on it, and its content moved by `shift_px` (columns, rows)."""
    a = textured(160, 200, seed=seed)[..., 0]
    b = cv2.GaussianBlur((40 + 0.6 * a).astype(np.uint8), (0, 0), 1.5)
    b = np.roll(b, (shift_px[1], shift_px[0]), axis=(0, 1))
    b[20:50, 30:70] = 200
    for side, img in (("A", a), ("B", b)):
        (root / side).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / side / f"{name}.png"), img)


def test_pairs_are_found_and_bad_folders_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="A/ and B/"):
        find_pairs(tmp_path)
    _pair(tmp_path, "p1", 1)
    (tmp_path / "A" / "p2.png").write_bytes((tmp_path / "A" / "p1.png").read_bytes())
    with pytest.raises(InputError, match=r"p2\.png"):
        find_pairs(tmp_path)
    (tmp_path / "A" / "p2.png").unlink()
    (pair,) = find_pairs(tmp_path)
    assert pair.name == "p1" and pair.b == tmp_path / "B" / "p1.png"
    # LEVIR-CD's 128 m tiles get the path of BASELINES.md under a 80 x 40 m footprint.
    assert np.allclose(pair_path((128.0, 128.0), (80.0, 40.0)), [[64, 28], [64, 100]])
    with pytest.raises(InputError, match="too small"):
        pair_path((60.0, 128.0), (80.0, 40.0))


def test_sztaki_layout_is_found_and_a_missing_date_named(tmp_path: Path) -> None:
    # SZTAKI AirChange: one folder per place, im1 the older date (A), im2 the newer (B);
    # gt.png and stray files beside the folders are ignored.
    img = textured(12, 16, seed=1)[..., 0]
    for place in ("Tiszadob_2", "Szada_3"):
        (tmp_path / place).mkdir()
        for name in ("im1.png", "im2.png", "gt.png"):
            cv2.imwrite(str(tmp_path / place / name), img)
    cv2.imwrite(str(tmp_path / "stray.png"), img)
    (tmp_path / "notes").mkdir()
    pairs = find_pairs(tmp_path)
    assert [p.name for p in pairs] == ["Szada_3", "Tiszadob_2"]
    assert pairs[0].a == tmp_path / "Szada_3" / "im1.png"
    assert pairs[0].b == tmp_path / "Szada_3" / "im2.png"
    (tmp_path / "Szada_3" / "im2.png").unlink()
    with pytest.raises(InputError, match=r"Szada_3/im2\.png: missing"):
        find_pairs(tmp_path)
    with pytest.raises(InputError, match=r"im1\.png and im2\.png"):
        find_pairs(tmp_path / "notes")
    # LEVIR-CD's A/ and B/ take precedence over place folders (its label/ is ignored).
    (tmp_path / "Szada_3" / "im2.png").write_bytes((tmp_path / "Szada_3" / "im1.png").read_bytes())
    for side in ("A", "B", "label"):
        (tmp_path / side).mkdir()
        cv2.imwrite(str(tmp_path / side / "t1.png"), img)
    assert [p.name for p in find_pairs(tmp_path)] == ["t1"]


def test_the_path_runs_along_the_longer_axis_that_fits(tmp_path: Path) -> None:
    # A wide image: east is longer (1428 m under a 300 m along-track footprint, 8 m margins),
    # and 960 m across holds the 600 m footprint and +-10 m of grid.
    ends = pair_path((1428.0, 960.0), (600.0, 300.0), lateral_m=10.0)
    assert np.allclose(ends, [[158, 480], [1270, 480]])
    # A tall one: north, as for a square one (the tie).
    assert np.allclose(pair_path((960.0, 1428.0), (600.0, 300.0), 10.0), [[480, 158], [480, 1270]])
    # Wider than the footprint but too narrow for a wider grid: the other way, or refused.
    assert np.allclose(pair_path((95.0, 128.0), (80.0, 40.0), 7.0), [[47.5, 28], [47.5, 100]])
    assert np.allclose(pair_path((92.0, 128.0), (80.0, 40.0), 7.0), [[28, 64], [64, 64]])
    with pytest.raises(InputError, match=r"im1\.png: an image of 60 x 128 m is too small"):
        pair_path((60.0, 128.0), (80.0, 40.0), source=tmp_path / "im1.png")


def test_a_shift_moves_the_world_file_and_a_bad_one_is_refused(tmp_path: Path) -> None:
    _pair(tmp_path, "p", 1)
    src = tmp_path / "B" / "p.png"
    # Its own world file (0.25 m pixels, top-left pixel centre at 1000, 2000), shifted by
    # (+4, -2) px: the copy's pixel (c + 4, r - 2) lies where the original's (c, r) does.
    src.with_suffix(".pgw").write_text("0.25\n0\n0\n-0.25\n1000.0\n2000.0\n")
    dst, size_m = local_ortho(src, tmp_path / "o" / "B.png", 0.5, (4.0, -2.0))
    vals = [float(v) for v in dst.with_suffix(".pgw").read_text().split()]
    assert size_m == pytest.approx((200 * 0.25, 160 * 0.25))
    c, r = 10.0, 20.0
    x_orig, y_orig = 1000.0 + 0.25 * c, 2000.0 - 0.25 * r
    assert vals[4] + vals[0] * (c + 4) == pytest.approx(x_orig)
    assert vals[5] + vals[3] * (r - 2) == pytest.approx(y_orig)
    src.with_suffix(".pgw").write_text("0.25\n0\n")
    with pytest.raises(InputError, match=r"p\.pgw: expected a world file of six numbers"):
        local_ortho(src, tmp_path / "o2" / "B.png", 0.5)


def test_coregister_finds_a_sub_pixel_shift_and_its_sign() -> None:
    a = textured(200, 240, seed=3)[..., 0]
    # B shows A's content 2.4 px to the right and 1.3 px up, under other light and noise.
    m = np.array([[1, 0, 2.4], [0, 1, -1.3]], dtype=np.float32)
    b = cv2.warpAffine(a, m, (240, 200), borderMode=cv2.BORDER_REFLECT)
    b = np.clip(30 + 0.7 * b + np.random.default_rng(0).normal(0, 4, b.shape), 0, 255)
    dx, dy, response = coregister(a, b.astype(np.uint8))
    assert (dx, dy) == pytest.approx((2.4, -1.3), abs=0.15) and response > 0.3  # 0.11 px off
    assert coregister(a, a)[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
    with pytest.raises(ValueError, match="one size"):
        coregister(a, a[:100])


def test_a_foreign_image_lies_where_this_place_lies(tmp_path: Path) -> None:
    _pair(tmp_path, "p", 1)
    here, _ = local_ortho(tmp_path / "A" / "p.png", tmp_path / "o" / "A.png", 0.5)
    other = tmp_path / "B" / "p.png"
    dst = foreign_ortho(other, here, tmp_path / "o" / "wrong.png")
    assert dst.read_bytes() == other.read_bytes()
    assert dst.with_suffix(".pgw").read_text() == here.with_suffix(".pgw").read_text()
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), textured(10, 10, seed=2)[..., 0])
    with pytest.raises(InputError, match=r"small\.png: 10 x 10 px, expected 200 x 160 px"):
        foreign_ortho(small, here, tmp_path / "o" / "wrong2.png")
