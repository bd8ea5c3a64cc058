from __future__ import annotations

import math
from itertools import pairwise

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from geonav.world.synth import SynthWorld, _flight_path, synth_world

SIZE = (200.0, 150.0)  # [m]
GSD = 0.15  # [m/px]


@pytest.fixture(scope="module")
def world() -> SynthWorld:
    return synth_world(SIZE, seed=3)


@pytest.fixture(scope="module")
def world_e1() -> SynthWorld:
    return synth_world(SIZE, seed=3, epoch=1)


def _grey(w: SynthWorld) -> npt.NDArray[np.float64]:
    return cv2.cvtColor(w.rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)


def _building_mask(w: SynthWorld) -> npt.NDArray[np.bool_]:
    """Raised pixels that are not green (roofs; crowns are green, cars are under 2 m)."""
    rgb = w.rgb.astype(np.int16)
    not_green = rgb[..., 1] <= np.maximum(rgb[..., 0], rgb[..., 2]) + 2
    return (w.height_m >= 2.5) & not_green


def _path_samples_m(w: SynthWorld, step_m: float = 1.0) -> npt.NDArray[np.float64]:
    pts = (w.path_px + 0.5) * w.gsd_m
    out = [
        a + (b - a) * t
        for a, b in pairwise(pts)
        for t in np.linspace(0, 1, max(2, int(np.linalg.norm(b - a) / step_m)), endpoint=False)
    ]
    return np.array(out)


def test_shapes_dtypes_and_gsd(world: SynthWorld) -> None:
    assert world.rgb.shape == (1000, 1333, 3) and world.rgb.dtype == np.uint8
    assert world.height_m.shape == (1000, 1333) and world.height_m.dtype == np.float32
    assert world.path_px.dtype == np.float64 and world.path_px.shape[1] == 2
    assert world.gsd_m == GSD


def test_other_gsd_rounds_size() -> None:
    w = synth_world((150.0, 130.0), seed=1, gsd_m=0.4, path_margin_m=40.0)
    assert w.rgb.shape == (325, 375, 3) and w.height_m.shape == (325, 375) and w.gsd_m == 0.4


def test_same_arguments_give_identical_arrays(world: SynthWorld) -> None:
    again = synth_world(SIZE, seed=3)
    assert np.array_equal(again.rgb, world.rgb)
    assert np.array_equal(again.height_m, world.height_m)
    assert np.array_equal(again.path_px, world.path_px)


def test_other_seed_gives_other_world(world: SynthWorld) -> None:
    other = synth_world(SIZE, seed=4)
    assert np.mean(np.any(other.rgb != world.rgb, axis=2)) > 0.9
    assert not np.array_equal(other.height_m, world.height_m)
    assert not np.array_equal(other.path_px, world.path_px)


def test_heights_are_plausible(world: SynthWorld) -> None:
    h = world.height_m
    assert np.all(np.isfinite(h)) and h.min() == 0.0 and h.max() <= 15.5
    assert 0.02 < np.mean(h > 0) < 0.4  # houses, trees and cars over mostly open ground
    roofs = _building_mask(world)
    assert 0.005 < roofs.mean() < 0.2
    _, _, stats, _ = cv2.connectedComponentsWithStats(roofs.astype(np.uint8))
    house_px = 40.0 / GSD**2  # a building covers at least ~40 m²
    assert np.sum(stats[1:, cv2.CC_STAT_AREA] > house_px) >= 4
    assert np.all((h[roofs] >= 2.5) & (h[roofs] <= 15.5))
    cars = (h > 0.9) & (h < 1.6)  # nothing else sits at car height
    assert 0.5 * 4.5 * 1.8 / GSD**2 < cars.sum()


def test_texture_everywhere(world: SynthWorld) -> None:
    grey = _grey(world)
    for block_m, least_std in ((10.0, 3.0), (2.5, 2.0)):  # sensor grain alone gives ~1.6
        b = round(block_m / GSD)
        hh, ww = (s // b * b for s in grey.shape)
        blocks = grey[:hh, :ww].reshape(hh // b, b, ww // b, b).std(axis=(1, 3))
        assert blocks.min() > least_std, (block_m, blocks.min())


def test_texture_at_every_scale(world: SynthWorld) -> None:
    """Band-pass energy over the whole image at 0.3 m, 1.2 m, 5 m and 20 m wavelengths."""
    grey = _grey(world)
    for sigma_m in (0.15, 0.6, 2.5, 10.0):
        f = max(1, int(sigma_m / GSD / 2))  # blur a downsampled copy for the coarse bands
        img = cv2.resize(grey, None, fx=1 / f, fy=1 / f, interpolation=cv2.INTER_AREA)
        s = sigma_m / GSD / f
        band = cv2.GaussianBlur(img, (0, 0), s) - cv2.GaussianBlur(img, (0, 0), 2 * s)
        assert band.std() > 2.0, (sigma_m, band.std())


def test_path_in_margin_and_long_enough(world: SynthWorld) -> None:
    w_m, h_m = SIZE
    pts = (world.path_px + 0.5) * world.gsd_m
    assert 4 <= len(pts) <= 8
    assert np.all((pts >= 50.0 - 1e-9) & (pts <= (w_m - 50.0 + 1e-9, h_m - 50.0 + 1e-9)))
    length = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    assert 1.2 * w_m <= length <= 2.0 * w_m


@pytest.mark.parametrize("size", [(600.0, 400.0), (200.0, 150.0), (120.0, 120.0), (140.0, 500.0)])
def test_flight_path_for_many_seeds(size: tuple[float, float]) -> None:
    for seed in range(40):
        pts = _flight_path(size, 50.0, np.random.default_rng(seed))
        assert 4 <= len(pts) <= 8
        assert np.all((pts >= 50.0 - 1e-9) & (pts <= np.subtract(size, 50.0) + 1e-9))
        length = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
        assert 1.15 * size[0] <= length <= 2.0 * size[0], (seed, length)


def test_path_crosses_varied_terrain(world: SynthWorld) -> None:
    samples = np.round(_path_samples_m(world) / GSD - 0.5).astype(int)
    grey = _grey(world)[samples[:, 1], samples[:, 0]]
    assert grey.std() > 12.0
    far = cv2.distanceTransform((~_building_mask(world)).astype(np.uint8), cv2.DIST_L2, 5) * GSD
    assert far[samples[:, 1], samples[:, 0]].min() < 20.0  # flies past buildings


def test_epoch_changes_details_not_layout(world: SynthWorld, world_e1: SynthWorld) -> None:
    def small(w: SynthWorld) -> npt.NDArray[np.float64]:
        img = cv2.resize(_grey(w), None, fx=1 / 8, fy=1 / 8, interpolation=cv2.INTER_AREA)
        return np.asarray(img, np.float64).ravel()

    corr = np.corrcoef(small(world), small(world_e1))[0, 1]
    assert 0.5 < corr < 0.999
    assert np.mean(np.any(world.rgb != world_e1.rgb, axis=2)) > 0.5
    assert np.array_equal(world.path_px, world_e1.path_px)
    a, b = _building_mask(world), _building_mask(world_e1)
    assert np.sum(a & b) / np.sum(a | b) > 0.7  # most buildings stay
    assert not np.array_equal(world.height_m, world_e1.height_m)  # cars, trees, a few houses
    assert np.array_equal(synth_world(SIZE, seed=3, epoch=1).rgb, world_e1.rgb)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"size_m": (0.0, 150.0)}, "size_m"),
        ({"size_m": (-200.0, 150.0)}, "size_m"),
        ({"size_m": (math.inf, 150.0)}, "size_m"),
        ({"size_m": (200.0, math.nan)}, "size_m"),
        ({"size_m": (200.0,)}, "size_m"),
        ({"gsd_m": 0.0}, "gsd_m"),
        ({"gsd_m": -0.15}, "gsd_m"),
        ({"gsd_m": math.nan}, "gsd_m"),
        ({"epoch": -1}, "epoch"),
        ({"path_margin_m": -1.0}, "path_margin_m"),
        ({"size_m": (119.0, 150.0)}, "too small"),
        ({"size_m": (300.0, 100.0)}, "too small"),
        ({"size_m": (200.0, 150.0), "path_margin_m": 70.0}, "too small"),
    ],
)
def test_bad_arguments_raise(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"size_m": SIZE} | kwargs
    with pytest.raises(ValueError, match=match):
        synth_world(**args)  # type: ignore[arg-type]


def test_record_checks_its_fields(world: SynthWorld) -> None:
    with pytest.raises(ValueError, match="rgb"):
        SynthWorld(world.rgb.astype(np.float32), world.height_m, GSD, world.path_px)
    with pytest.raises(ValueError, match="path_px"):
        SynthWorld(world.rgb, world.height_m, GSD, world.path_px[:, 0])
    with pytest.raises(ValueError, match="gsd_m"):
        SynthWorld(world.rgb, world.height_m, 0.0, world.path_px)
