"""factors.altitude: a prior on world z alone, exact and linear."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors.altitude import altitude_factor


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
