"""replay.flight.kitti: GTSAM's KITTI log as fixes, with gaps and per-fix sigmas."""

from __future__ import annotations

import numpy as np
import pytest

from replay.flight.kitti import KITTI_GPS_SIGMA_M, kitti_fixes, load_kitti


def test_fixes_skip_the_first_row_and_the_gaps_and_carry_their_own_sigma() -> None:
    try:
        kitti = load_kitti(max_s=60.0)
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    n = len(kitti.gps_t_s)
    t = kitti.gps_t_s - kitti.gps_t_s[1]
    gap = (kitti.gps_t_s[1] + 20.0, kitti.gps_t_s[1] + 30.0)
    std = np.where((t > 40.0) & (t < 50.0), 0.8, KITTI_GPS_SIGMA_M)
    fixes, held = kitti_fixes(kitti, gaps=[gap], std_m=std)
    used = np.flatnonzero(~held)
    assert held[0] and not held[1]  # the lone first row is never a fix
    assert held[(kitti.gps_t_s > gap[0]) & (kitti.gps_t_s < gap[1])].all()
    assert len(fixes) == n - int(held.sum())
    np.testing.assert_array_equal(fixes.x_m, kitti.gps_xyz[used, 0])
    np.testing.assert_array_equal(fixes.z_m, kitti.gps_xyz[used, 2])
    np.testing.assert_array_equal(fixes.std_x_m, std[used])
    np.testing.assert_array_equal(fixes.std_y_m, std[used])
    np.testing.assert_array_equal(fixes.std_z_m, std[used])
    assert (fixes.std_x_m == 0.8).sum() == int(((t > 40.0) & (t < 50.0)).sum())
    # One sigma for all, as GTSAM's example states it.
    plain, _ = kitti_fixes(kitti)
    assert np.all(plain.std_x_m == KITTI_GPS_SIGMA_M)
