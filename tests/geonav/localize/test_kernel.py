"""The position stage: hand-made weights against worked-out truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geonav.localize.config import LocalizerConfig
from geonav.localize.fixes import FixStatus
from geonav.localize.kernel import (
    kernel_weights,
    localize_weights,
    null_peak_weight,
    threshold_weights,
    turned_null_peaks,
)

SPACING = 0.5


def _grid(half_along: float = 4.0, half_lat: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Reference poses of a window on a path heading east: (K, 3) poses, (K,) stations."""
    s = np.arange(-half_along, half_along + 1e-9, SPACING)
    lat = np.arange(-half_lat, half_lat + 1e-9, SPACING)
    ss, ll = np.meshgrid(s, lat, indexing="ij")
    poses = np.column_stack([ss.ravel(), ll.ravel(), np.zeros(ss.size)])
    return poses, ss.ravel().copy()


def _bump(
    poses: np.ndarray, at: tuple[float, float], sigma: float, height: float = 1.0
) -> np.ndarray:
    d2 = (poses[:, 0] - at[0]) ** 2 + (poses[:, 1] - at[1]) ** 2
    out: np.ndarray = height * np.exp(-d2 / (2 * sigma**2))
    return out


def test_threshold_reading_by_hand() -> None:
    # max - std = 4 - sqrt(1.25) = 2.882: 1 and 2 are zeroed, 3 and 4 kept as they are.
    assert np.array_equal(threshold_weights([1.0, 2.0, 3.0, 4.0]), [0.0, 0.0, 3.0, 4.0])
    # [0, 0, 0, 1]: std = sqrt(3)/4 = 0.433, cut 0.567: only the 1 survives.
    assert np.array_equal(threshold_weights([0.0, 0.0, 0.0, 1.0]), [0.0, 0.0, 0.0, 1.0])
    # Exactly at the cut is kept: [0, 2] has std 1, cut 1; [0, 1, 2] std 0.816, cut 1.18.
    assert np.array_equal(threshold_weights([1.0, 0.0, 2.0]), [0.0, 0.0, 2.0])
    assert np.array_equal(threshold_weights([3.0, 3.0, 3.0]), [3.0, 3.0, 3.0])
    # std 2.55 > max 0.1: the cut (-2.45) keeps -5's neighbour... a negative kept weight is 0.
    assert np.array_equal(threshold_weights([0.1, -5.0, -1.0]), [0.1, 0.0, 0.0])
    with pytest.raises(ValueError, match="at least one"):
        threshold_weights([])


def test_kernel_is_the_inner_product() -> None:
    rng = np.random.default_rng(0)
    Y, y = rng.normal(size=(7, 5)), rng.normal(size=5)
    assert np.allclose(kernel_weights(Y, y), [float(np.dot(r, y)) for r in Y], atol=1e-5)
    with pytest.raises(ValueError, match="codes must be"):
        kernel_weights(Y, y[:4])


def test_one_sharp_peak_gives_its_position_and_a_small_covariance() -> None:
    poses, station = _grid()
    w = _bump(poses, (1.0, -1.5), sigma=0.4)  # centred on a grid point: symmetric kept set
    fix = localize_weights(w, poses, ref_station_m=station)
    assert fix.status is FixStatus.OK
    assert fix.world_xy == pytest.approx([1.0, -1.5], abs=1e-9)
    assert np.sqrt(np.diag(fix.cov_xy_m2)).max() < 0.5
    assert fix.cov_xy_m2 == pytest.approx(fix.cov_xy_m2.T)
    # Independent truth for P: the normalised weights' second moment about the peak.
    p = w / w.sum()
    assert fix.cov_xy_m2[0, 0] == pytest.approx(float(p @ (poses[:, 0] - 1.0) ** 2))
    assert fix.cov_xy_m2[1, 1] == pytest.approx(float(p @ (poses[:, 1] + 1.5) ** 2))
    # A broader peak off the grid: the thresholded mean interpolates between references
    # (a peak as sharp as the one above keeps one reference and snaps to it).
    off = localize_weights(_bump(poses, (1.2, -1.35), 1.0), poses, ref_station_m=station)
    assert off.status is FixStatus.OK
    assert np.abs(off.world_xy - [1.2, -1.35]).max() < 0.12


def test_along_cross_covariance_follows_the_tangent() -> None:
    poses, _ = _grid()
    w = _bump(poses, (0.0, 0.0), sigma=0.5) + _bump(poses, (0.0, 0.0), sigma=1.5, height=0.2) * (
        np.abs(poses[:, 1]) < 0.3
    )
    east = localize_weights(w, poses, tangent_yaw_rad=0.0)
    assert east.cov_along_cross_m2 == pytest.approx(east.cov_xy_m2)
    # The same weights seen from a path heading north: along = y, cross-left = -x.
    north = localize_weights(w, poses, tangent_yaw_rad=math.pi / 2)
    c = east.cov_xy_m2
    assert north.cov_along_cross_m2 == pytest.approx(
        np.array([[c[1, 1], -c[0, 1]], [-c[0, 1], c[0, 0]]])
    )
    # 30 deg: R cov R^T with R rows = (along, cross) unit vectors.
    t = math.radians(30.0)
    R = np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])
    assert localize_weights(w, poses, tangent_yaw_rad=t).cov_along_cross_m2 == pytest.approx(
        R @ c @ R.T
    )


def test_two_separated_peaks_give_a_large_covariance_and_rejection() -> None:
    poses, station = _grid()
    # A sharp peak at lateral +4.5 and a broad, lower one at -4.5 holding most of the mass:
    # the thresholded mean sits on the sharp peak and the covariance reaches across.
    w = _bump(poses, (0.0, 4.5), 0.4) + _bump(poses, (0.0, -4.5), 1.5, height=0.6)
    fix = localize_weights(w, poses, ref_station_m=station)
    assert fix.world_xy[1] > 4.0
    assert math.sqrt(fix.cov_xy_m2[1, 1]) > 5.0
    assert fix.status is FixStatus.REJECTED_SIGMA
    # Two equal sharp peaks: the mean falls between them and sigma is half their
    # separation. Bounded by the window (here 4.5 m), the paper's 5 m does not reject it;
    # a tighter limit does.
    eq = _bump(poses, (0.0, 4.5), 0.4) + _bump(poses, (0.0, -4.5), 0.4)
    fix2 = localize_weights(eq, poses, ref_station_m=station)
    assert fix2.world_xy == pytest.approx([0.0, 0.0], abs=1e-9)
    assert math.sqrt(fix2.cov_xy_m2[1, 1]) == pytest.approx(4.5, abs=0.05)
    single = localize_weights(_bump(poses, (0.0, 4.5), 0.4), poses, ref_station_m=station)
    assert fix2.cov_xy_m2[1, 1] > 50 * single.cov_xy_m2[1, 1]
    assert fix2.status is FixStatus.OK
    tight = localize_weights(eq, poses, LocalizerConfig(reject_sigma_m=3.0), ref_station_m=station)
    assert tight.status is FixStatus.REJECTED_SIGMA


def test_a_peak_at_the_window_edge_is_rejected() -> None:
    poses, station = _grid()
    base = np.full(len(poses), 0.5)
    # Lateral edge on a broad base: the covariance rule rejects it (sigma_y ~ 5.8 m).
    lat = localize_weights(base + _bump(poses, (0.0, 5.0), 0.4, 0.5), poses, ref_station_m=station)
    assert math.sqrt(lat.cov_xy_m2[1, 1]) > 5.0
    assert lat.status is FixStatus.REJECTED_SIGMA
    # Along-track edge on the same base: sigma_x = sqrt(var + 4^2) ~ 4.6 m passes the
    # paper's rule, so the explicit edge rule rejects it.
    w = base + _bump(poses, (4.0, 0.0), 0.4, 0.5)
    along = localize_weights(w, poses, ref_station_m=station)
    assert 4.0 < math.sqrt(along.cov_xy_m2[0, 0]) < 5.0
    assert along.status is FixStatus.REJECTED_EDGE
    assert localize_weights(w, poses, LocalizerConfig(reject_edge=False)).status is FixStatus.OK
    # Sharp, alone at the edge: tiny covariance, only the edge rule catches it, with or
    # without stations (then the along axis comes from the tangent).
    sharp = _bump(poses, (-4.0, 1.0), 0.4)
    assert localize_weights(sharp, poses, ref_station_m=station).status is FixStatus.REJECTED_EDGE
    assert localize_weights(sharp, poses).status is FixStatus.REJECTED_EDGE
    assert localize_weights(_bump(poses, (-3.5, 1.0), 0.4), poses).status is FixStatus.OK


def test_statuses_of_degenerate_weights() -> None:
    poses, _ = _grid()
    assert localize_weights(np.zeros(0), np.zeros((0, 3))).status is FixStatus.OFF_MAP
    w = _bump(poses, (0.0, 0.0), 0.4)
    w[3] = np.nan
    nan_fix = localize_weights(w, poses)
    assert nan_fix.status is FixStatus.DEGENERATE_COV and np.all(np.isnan(nan_fix.world_xy))
    one_hot = np.zeros(len(poses))
    one_hot[100] = 1.0  # P = 0: Cholesky fails
    assert localize_weights(one_hot, poses).status is FixStatus.DEGENERATE_COV
    assert localize_weights(-np.ones(len(poses)), poses).status is FixStatus.LOW_PEAK
    with pytest.raises(ValueError, match="weights for"):
        localize_weights(np.ones(3), poses)


def test_the_null_peak_is_the_best_weight_from_references_that_show_other_ground() -> None:
    # 200 references along 100 m: codes repeat every 50 m (the ground does), so a view's
    # best weight 30 m or more away is its twin's (1.0) for half the views ...
    rng = np.random.default_rng(0)
    base = rng.normal(size=(100, 16))
    codes = np.vstack([base, base]) / np.linalg.norm(np.vstack([base, base]), axis=1)[:, None]
    station = np.arange(200) * 0.5
    assert null_peak_weight(codes, station, 30.0, 1.0) == pytest.approx(1.0, abs=1e-6)
    # ... while for unrelated random codes the best weight elsewhere is small, far below 1
    codes = rng.normal(size=(200, 64))
    codes /= np.linalg.norm(codes, axis=1)[:, None]
    q = null_peak_weight(codes, station, 30.0, 0.999)
    w = codes @ codes.T
    far = np.abs(station[:, None] - station[None, :]) >= 30.0
    best = np.where(far, w, -np.inf).max(axis=1)
    assert q <= best.max() + 1e-6 and q >= np.quantile(best, 0.9) - 1e-6
    assert q < 0.6
    # a path shorter than the footprint has no null
    assert math.isnan(null_peak_weight(codes[:10], station[:10], 30.0, 0.999))


def test_the_null_margin_moves_the_bar_by_the_nulls_spread() -> None:
    rng = np.random.default_rng(1)
    codes = rng.normal(size=(200, 64))
    codes /= np.linalg.norm(codes, axis=1)[:, None]
    station = np.arange(200) * 0.5
    q = null_peak_weight(codes, station, 30.0, 0.999)
    med = null_peak_weight(codes, station, 30.0, 0.5)
    assert null_peak_weight(codes, station, 30.0, 0.999, margin=1.0) == pytest.approx(2 * q - med)


def test_the_turned_null_is_each_references_best_weight_from_turned_views_far_away() -> None:
    rng = np.random.default_rng(4)
    codes = rng.normal(size=(60, 8))
    codes /= np.linalg.norm(codes, axis=1, keepdims=True)
    station = np.arange(60) * 1.0
    turned = rng.normal(size=(25, 8))
    turned /= np.linalg.norm(turned, axis=1, keepdims=True)
    t_station = rng.uniform(0.0, 59.0, 25)
    peaks = turned_null_peaks(codes, station, turned, t_station, 20.0, n=60)
    # every reference sampled (n >= K), each against the turned views 20 m or more away
    brute = sorted(
        max(float(codes[i] @ turned[k]) for k in range(25) if abs(t_station[k] - i) >= 20.0)
        for i in range(60)
        if np.any(np.abs(t_station - i) >= 20.0)
    )
    assert np.allclose(sorted(peaks), brute, atol=1e-5)
    # a turned view of the reference's own ground (nearer than far_m) never counts
    same = turned_null_peaks(codes, station, codes, station, 1e6, n=60)
    assert len(same) == 0
