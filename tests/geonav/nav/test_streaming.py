"""The streaming core fed event by event: what it holds stays bounded over a simulated hour."""

from __future__ import annotations

import math

from geonav.nav.config import FuseConfig
from geonav.nav.events import PositionFix
from geonav.nav.fix_stream import FixFuser
from replay.sim.circles import NOISE, circling, truth_xy

IMU_HZ = 25


def test_online_fix_fuser_holds_bounded_state_over_a_simulated_hour() -> None:
    # 3,600 keyframes and 90,000 IMU samples fed one at a time: the samples, fixes and
    # error states it holds stay those of the smoother's lag, and the estimate stays on
    # the truth (the fixes keep it there).
    stream = FixFuser(NOISE, FuseConfig(keyframe_dt_s=1.0), keep_graph=False)
    fuser = stream.fuser
    held: list[tuple[int, int, int]] = []
    last_error_m, max_error_m = math.nan, 0.0
    n_keyframes = 0
    for e in circling(3600.0, IMU_HZ):
        for kf in stream.feed(e):
            n_keyframes += 1
            assert kf.state is not None
            x, y = kf.state.pose().x(), kf.state.pose().y()
            tx, ty = truth_xy(kf.t_ns * 1e-9)
            last_error_m = math.hypot(x - tx, y - ty)
            max_error_m = max(max_error_m, last_error_m)
        if isinstance(e, PositionFix) and e.t_ns % 600_000_000_000 == 0:
            fixes_held = len(fuser.fixes) - fuser.fixes.first_row
            held.append((len(fuser.stream), fixes_held, len(fuser.factors.e_keys)))
    stream.finish()
    assert n_keyframes >= 3598
    # All along: the 2-D fixes leave z unobserved, and a vertical channel left to run away
    # took the horizontal estimate with it after half an hour.
    assert last_error_m < 1.5 and max_error_m < 1.5
    assert len(held) == 5  # at 10, 20, ..., 50 min
    # At most the samples since the last keyframe (1 s of IMU), one fix row, no keys.
    assert all(n_imu <= IMU_HZ + 2 and n_fix <= 1 and n_keys == 0 for n_imu, n_fix, n_keys in held)
    assert fuser.graph.size() == 0  # nothing kept for smoothing
