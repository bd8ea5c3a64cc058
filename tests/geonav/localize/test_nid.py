"""The NID baseline: the distance itself, the alignment, and the localizer on rendered views."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from geonav.geo.ortho import write_geotiff
from geonav.geo.path import PathPolyline
from geonav.localize.fixes import FixStatus
from geonav.localize.nid import (
    NidConfig,
    NidLocalizer,
    nid,
    nid_from_joint,
    nid_many,
    refine_alignment,
    soft_nid,
    warp_live,
)
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from tests.conftest import textured


def _noise(seed: int, shape: tuple[int, int] = (160, 320)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_nid_of_an_image_with_itself_is_zero_and_with_noise_near_one() -> None:
    a = textured(160, 320, seed=1)[..., 0]
    assert nid(a, a) == pytest.approx(0.0, abs=1e-12)
    # Any one-to-one remapping of intensities carries the same information.
    assert nid(a, 255 - a) == pytest.approx(0.0, abs=1e-12)
    # 51,200 samples in 32 x 32 bins: the plug-in estimate of I is biased up by about
    # (bins - 1)^2 / (2 N) nats, so NID sits a little below 1.
    assert nid(_noise(1), _noise(2)) == pytest.approx(1.0, abs=0.01)
    assert nid(a, _noise(3)) == pytest.approx(1.0, abs=0.01)
    b = np.clip(a.astype(int) + _noise(4) // 16, 0, 255).astype(np.uint8)  # partly related
    assert 0.1 < nid(a, b) < 0.9
    assert nid(a, b) == pytest.approx(nid(b, a), abs=1e-12)
    # H(A, B) = 0 (constant images): defined as 1, no information.
    assert nid(np.zeros_like(a), np.zeros_like(a)) == 1.0


def test_nid_by_hand() -> None:
    # Joint counts [[2, 0], [1, 1]]: H(A,B) = 1.5 bits, H(A) = 1, H(B) = 0.811 bits.
    joint = np.array([[2.0, 0.0], [1.0, 1.0]])
    h_a, h_b, h_ab = 1.0, -(0.75 * math.log2(0.75) + 0.25 * math.log2(0.25)), 1.5
    assert float(nid_from_joint(joint)) == pytest.approx(2 - (h_a + h_b) / h_ab)


def test_mask_and_batch() -> None:
    a = textured(160, 320, seed=1)[..., 0]
    b = a.copy()
    b[:, :100] = _noise(5)[:, :100]  # corrupt the left part
    mask = np.zeros(a.shape, bool)
    mask[:, 100:] = True
    assert nid(a, b, mask=mask) == pytest.approx(0.0, abs=1e-12)
    assert nid(a, b) > 0.2
    refs = np.stack([a, b, _noise(6), 255 - a])
    many = nid_many(a, refs, bins=16, chunk=3)
    assert many == pytest.approx([nid(a, r, bins=16) for r in refs], abs=1e-12)
    with pytest.raises(ValueError, match="refs must be"):
        nid_many(a, refs[:, :10])


def test_soft_nid_and_warp() -> None:
    a = textured(160, 320, seed=1)[..., 0]
    warped, valid = warp_live(a, 0.0, 0.0, 0.0)
    assert valid.all() and np.array_equal(warped, a.astype(np.float32))
    # Partial-volume binning spreads each live value over two bins, so even an image with
    # itself is not at 0; what matters is that the minimum stays at the alignment.
    at = soft_nid(warped, a, valid)
    for du, dv in ((0.25, 0.0), (0.0, -0.25), (1.0, 1.0)):
        moved, cover = warp_live(a, du, dv, 0.0)
        assert soft_nid(moved, a, cover) > at
    # A shift of (+3, -2) px moves live pixel (u, v) to (u + 3, v - 2).
    w2, v2 = warp_live(a, 3.0, -2.0, 0.0)
    assert np.array_equal(w2[10:100, 40:200], a[12:102, 37:197].astype(np.float32))
    assert not v2[:, :3].any() and not v2[-2:].any() and v2[:-2, 3:].all()
    # Refinement recovers a known warp of the same image.
    shifted, _ = warp_live(a, -0.6, 0.4, 0.0)
    truth = np.clip(np.rint(shifted), 0, 255).astype(np.uint8)
    al = refine_alignment(a, truth, NidConfig(coarse_angle_deg=(0.0,)))
    assert al.du_px == pytest.approx(-0.6, abs=0.1) and al.dv_px == pytest.approx(0.4, abs=0.1)
    assert abs(al.angle_deg) < 0.1 and al.evals <= NidConfig().max_evals


@pytest.fixture(scope="module")
def nid_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("nmap")
    ortho = tmp / "tex.tif"
    x0, y0 = 580000.0, 6697000.0
    write_geotiff(ortho, textured(800, 1000, seed=3), "EPSG:32634", (0.15, 0, x0, 0, -0.15, y0))
    path = tmp / "path.csv"
    path.write_text(f"x,y\n{x0 + 55},{y0 - 60}\n{x0 + 75},{y0 - 60}\n")
    return build_map(ortho, path, tmp / "map", grid_config=GridConfig(0.5, 2.0))


@pytest.fixture
def refmap(nid_map: Path) -> Iterator[ReferenceMap]:
    m = ReferenceMap.open(nid_map)
    yield m
    m.close()


def test_nid_localizer_finds_the_reference_and_refines_a_sub_grid_shift(
    refmap: ReferenceMap,
) -> None:
    loc = NidLocalizer(refmap)
    path = PathPolyline.from_world_xy(refmap.manifest["path"]["world_xy"])
    g = refmap.grid
    for s_true, lat, dyaw_deg in ((9.2, 0.35, 0.0), (11.6, -0.85, 1.7)):
        c, t = path.point_at([s_true])[0], float(path.tangent_yaw_at([s_true])[0])
        pose = np.array(
            [c[0] - math.sin(t) * lat, c[1] + math.cos(t) * lat, t + math.radians(dyaw_deg)]
        )
        fix = loc.localize(refmap.renderer.render(pose), station_m=10.0, t_ns=7)
        assert fix.status is FixStatus.OK and fix.method == "nid"
        nearest = int(np.argmin(np.linalg.norm(g.world_xyyaw[:, :2] - pose[:2], axis=1)))
        assert fix.best_index == nearest
        # The nearest reference is 0.2-0.25 m away; the alignment does better.
        assert np.linalg.norm(fix.world_xy - pose[:2]) < 0.1
        assert abs(math.degrees(math.remainder(fix.yaw_rad - pose[2], math.tau))) < 0.3
        assert fix.cov_xy_m2 == pytest.approx(np.eye(2))
        assert fix.top_weight[0] == pytest.approx(fix.top_weight.max())
        assert set(fix.timings_ms) >= {"views", "search", "refine", "total"}
    unrefined = NidLocalizer(refmap, NidConfig(refine=False)).localize(
        refmap.renderer.render(pose), 10.0
    )
    assert np.allclose(unrefined.world_xy, g.world_xyyaw[unrefined.best_index, :2])


def test_nid_localizer_off_map(refmap: ReferenceMap) -> None:
    fix = NidLocalizer(refmap).localize(refmap.view(0), station_m=-20.0)
    assert fix.status is FixStatus.OFF_MAP and np.all(np.isnan(fix.world_xy))
    with pytest.raises(ValueError, match="uint8"):
        NidLocalizer(refmap).localize(refmap.view(0)[:20], 1.0)
