"""Error metrics against ground truth, with answers worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geonav.evaluate import (
    chi2_band_95,
    effective_sample_size,
    error_metrics,
    json_safe,
    nees_values,
    timing_metrics,
    truth_at,
    wrap,
)
from geonav.records import GroundTruth


def _north_flight(n: int = 101) -> GroundTruth:
    """Flying north at 2 m/s, body yaw 90 deg, for n samples at 10 Hz."""
    t = np.arange(n, dtype=np.int64) * 100_000_000
    pos = np.column_stack([np.zeros(n), 0.2 * np.arange(n), np.full(n, 40.0)])
    q = np.tile([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], (n, 1))
    vel = np.tile([0.0, 2.0, 0.0], (n, 1))
    z = np.zeros((n, 3))
    return GroundTruth(t, pos, q, vel, z, z)


def test_along_and_cross_follow_the_direction_of_travel() -> None:
    gt = _north_flight()
    t = gt.t_ns[::10] + 50_000_000  # between samples: interpolated
    tr = truth_at(gt, t)
    assert np.allclose(tr.world_xy[:-1, 1], 0.2 * np.arange(0, 100, 10) + 0.1)
    assert np.allclose(tr.track_yaw, math.pi / 2) and np.allclose(tr.yaw, math.pi / 2)
    # 1 m east = 1 m to the right of a northbound track: cross = -1; 2 m north = along +2.
    est = tr.world_xy + np.array([1.0, 2.0])
    m = error_metrics(tr, est, yaw=tr.yaw + math.radians(3.0))
    assert m["count"] == int(tr.valid.sum()) == len(t) - 1  # the last is past the truth's end
    assert m["rmse_east_m"] == pytest.approx(1.0) and m["rmse_north_m"] == pytest.approx(2.0)
    assert m["rmse_along_m"] == pytest.approx(2.0) and m["rmse_cross_m"] == pytest.approx(1.0)
    assert m["rmse_horizontal_m"] == pytest.approx(math.sqrt(5.0))
    assert m["max_horizontal_error_m"] == pytest.approx(math.sqrt(5.0))
    assert m["rmse_yaw_deg"] == pytest.approx(3.0)


def test_yaw_errors_wrap_and_masks_and_prefixes_apply() -> None:
    gt = _north_flight()
    tr = truth_at(gt, gt.t_ns)
    yaw = np.full(len(gt), math.radians(90.0 - 359.0))  # 1 deg off, across the wrap
    err = np.zeros((len(gt), 2))
    err[::2, 0] = 10.0  # every other estimate far off, masked out below
    m = error_metrics(tr, tr.world_xy + err, yaw=yaw, mask=np.arange(len(gt)) % 2 == 1, prefix="x_")
    assert m["x_rmse_yaw_deg"] == pytest.approx(1.0)
    assert m["x_rmse_horizontal_m"] == pytest.approx(0.0) and m["x_count"] == 50
    assert np.allclose(wrap([3 * math.pi, -math.pi]), [math.pi, math.pi])


def test_nees_of_a_consistent_estimate_is_inside_the_chi2_band() -> None:
    gt = _north_flight(2001)
    tr = truth_at(gt, gt.t_ns)
    rng = np.random.default_rng(0)
    cov = np.array([[4.0, 1.0], [1.0, 1.0]])
    d = rng.multivariate_normal([0, 0], cov, size=len(gt))
    m = error_metrics(tr, tr.world_xy + d, cov_xy_m2=np.tile(cov, (len(gt), 1, 1)))
    lo, hi = chi2_band_95(2, len(gt))
    assert lo < m["nees_mean"] < hi, (m["nees_mean"], lo, hi)
    over = error_metrics(tr, tr.world_xy + d, cov_xy_m2=np.tile(cov / 4, (len(gt), 1, 1)))
    assert over["nees_mean"] > hi  # an overconfident covariance falls outside the band
    # Nothing counts (no accepted fix): NaN, not a crash.
    none = np.zeros(len(gt), bool)
    empty = error_metrics(tr, tr.world_xy + d, cov_xy_m2=np.tile(cov, (len(gt), 1, 1)), mask=none)
    assert empty["count"] == 0 and math.isnan(empty["nees_mean"])


def test_timing_and_json_safety() -> None:
    t = timing_metrics([1.0, 2.0, 3.0, float("nan")] + [10.0] * 0)
    assert t["per_frame_ms_median"] == 2.0
    assert json_safe({"a": float("nan"), "b": np.float32(1.5), "c": [np.int64(3)]}) == {
        "a": None,
        "b": 1.5,
        "c": [3],
    }


def test_chi2_band_matches_the_exact_quantiles() -> None:
    # chi-square(20) 2.5% / 97.5% quantiles 9.591 / 34.170 (tables), over n = 10.
    lo, hi = chi2_band_95(2, 10)
    assert lo == pytest.approx(0.9591, rel=0.01) and hi == pytest.approx(3.4170, rel=0.01)
    # Many frames: the normal band 2 +- 1.96 sqrt(4 / n).
    lo, hi = chi2_band_95(2, 425)
    assert lo == pytest.approx(2 - 1.96 * math.sqrt(4 / 425), abs=0.01)
    assert hi == pytest.approx(2 + 1.96 * math.sqrt(4 / 425), abs=0.01)
    assert all(math.isnan(v) for v in chi2_band_95(2, 0.5))


def test_effective_sample_size_of_correlated_series() -> None:
    """White noise is worth its length; an AR(1) series with correlation rho is worth
    N (1 - rho) / (1 + rho), as the variance of its mean says; and the NEES of a
    correlated 2-D error is worth fewer frames than it has."""
    rng = np.random.default_rng(3)
    n = 20_000
    assert effective_sample_size(rng.normal(size=n)) == pytest.approx(n, rel=0.1)
    rho = 0.9
    x = np.zeros(n)
    for i in range(1, n):
        x[i] = rho * x[i - 1] + math.sqrt(1 - rho**2) * rng.normal()
    assert effective_sample_size(x) == pytest.approx(n * (1 - rho) / (1 + rho), rel=0.25)
    d = np.column_stack([x, np.roll(x, 5000)])
    z = nees_values(d, np.tile(np.eye(2), (n, 1, 1)))
    assert z == pytest.approx(np.sum(d * d, axis=1))
    assert effective_sample_size(z) < n / 5
    assert effective_sample_size([1.0, 2.0]) == 2.0  # too short to tell
    assert effective_sample_size(np.full(100, 2.0)) == 100.0  # no spread, nothing to correct
    # A singular covariance gives NaN, not a crash.
    assert math.isnan(nees_values(np.ones((1, 2)), np.zeros((1, 2, 2)))[0])
