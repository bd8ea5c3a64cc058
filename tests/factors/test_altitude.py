"""factors.altitude: a prior on world z alone, exact and linear."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from factors.altitude import (
    altitude_factor,
    altitude_offset_factor,
    offset_prior,
    offset_walk_factor,
)


def test_altitude_factor_weighs_world_z_only() -> None:
    f = altitude_factor(7, 40.0, 0.5)
    rot = gtsam.Rot3.Ypr(1.0, 0.3, -0.2)
    for xy, z, expected in (
        ((3.0, 4.0), 40.0, 0.0),
        ((-10.0, 2.0), 41.0, 4.0),
        ((0, 0), 39.5, 1.0),
    ):
        v = gtsam.Values()
        v.insert(7, gtsam.Pose3(rot, np.array([xy[0], xy[1], z])))
        assert 2 * f.error(v) == pytest.approx(expected, abs=1e-12)
    # Its Jacobian is world z's: [0, R[2, :]] / sigma, independent of roll and pitch.
    v = gtsam.Values()
    v.insert(7, gtsam.Pose3(rot, np.array([1.0, 2.0, 40.3])))
    a, b = f.linearize(v).jacobian()
    assert np.allclose(a[-1], np.r_[np.zeros(3), rot.matrix()[2]] / 0.5)
    assert np.allclose(a[:-1], 0.0)
    assert b[-1] == pytest.approx(-0.3 / 0.5)
    with pytest.raises(ValueError):
        altitude_factor(7, 40.0, 0.0)


def test_altitude_with_an_offset_is_z_plus_offset() -> None:
    """The measured altitude is z + offset (GTSAM's BarometricFactor, fed by its own
    standard atmosphere); the Jacobian matches central differences on Pose3 and offset."""
    f = altitude_offset_factor(1, 2, 40.0, 0.2)
    rot = gtsam.Rot3.Ypr(0.7, -0.2, 0.1)
    for z, offset, expected_m in ((40.0, 0.0, 0.0), (39.5, 0.5, 0.0), (40.0, 0.3, 0.3)):
        v = gtsam.Values()
        v.insert(1, gtsam.Pose3(rot, np.array([5.0, -3.0, z])))
        v.insert(2, offset)
        assert f.unwhitenedError(v)[0] == pytest.approx(expected_m, abs=1e-9)
        assert 2 * f.error(v) == pytest.approx((expected_m / 0.2) ** 2, abs=1e-9)
    v = gtsam.Values()
    pose = gtsam.Pose3(rot, np.array([1.0, 2.0, 40.4]))
    v.insert(1, pose)
    v.insert(2, -0.1)
    a, b = f.linearize(v).jacobian()
    h = 1e-6
    numeric = np.zeros(7)
    for i in range(6):
        d = np.zeros(6)
        d[i] = h
        plus, minus = gtsam.Values(), gtsam.Values()
        plus.insert(1, pose.retract(d))
        minus.insert(1, pose.retract(-d))
        plus.insert(2, -0.1)
        minus.insert(2, -0.1)
        numeric[i] = (f.unwhitenedError(plus)[0] - f.unwhitenedError(minus)[0]) / (2 * h)
    plus, minus = gtsam.Values(), gtsam.Values()
    for vals, off in ((plus, -0.1 + h), (minus, -0.1 - h)):
        vals.insert(1, pose)
        vals.insert(2, off)
    numeric[6] = (f.unwhitenedError(plus)[0] - f.unwhitenedError(minus)[0]) / (2 * h)
    assert np.allclose(a[0] * 0.2, numeric, atol=1e-6)
    assert b[0] * 0.2 == pytest.approx(-(40.4 - 0.1 - 40.0), abs=1e-9)
    with pytest.raises(ValueError):
        altitude_offset_factor(1, 2, math.nan, 0.2)


def test_the_offset_walks_with_the_square_root_of_time() -> None:
    f = offset_walk_factor(1, 2, 4.0, 0.05)  # sigma 0.05 * 2 = 0.1 m over 4 s
    v = gtsam.Values()
    v.insert(1, 0.2)
    v.insert(2, 0.5)
    assert 2 * f.error(v) == pytest.approx((0.3 / 0.1) ** 2)
    p = offset_prior(1, 0.1)
    assert 2 * p.error(v) == pytest.approx((0.2 / 0.1) ** 2)
    with pytest.raises(ValueError, match="offset"):
        offset_prior(1, 0.0)
    for dt, rw in ((0.0, 0.05), (1.0, 0.0), (-1.0, 0.05)):
        with pytest.raises(ValueError):
            offset_walk_factor(1, 2, dt, rw)
