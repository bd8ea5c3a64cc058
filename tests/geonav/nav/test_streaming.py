"""The streaming core fed event by event: what it holds stays bounded over a simulated hour."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from factors.imu import ImuNoise
from geonav.nav.config import FuseConfig
from geonav.nav.events import Event, ImuSample, PositionFix, merge_events
from geonav.nav.fix_stream import FixFuser

SPEED_MPS = 5.0
RATE_RADPS = 0.05  # a circle of 100 m radius, once in about two minutes
IMU_HZ = 50
NOISE = ImuNoise(
    gyro_noise_density_radps_rthz=1e-4,
    gyro_random_walk_radps2_rthz=1e-5,
    accel_noise_density_mps2_rthz=1e-3,
    accel_random_walk_mps3_rthz=1e-4,
)


def truth_xy(t_s: float) -> tuple[float, float]:
    """The circle flown, starting at the origin heading east [m]."""
    r = SPEED_MPS / RATE_RADPS
    return r * math.sin(RATE_RADPS * t_s), r * (1.0 - math.cos(RATE_RADPS * t_s))


def circling(duration_s: float, seed: int = 0) -> Iterator[Event]:
    """Level circles at 5 m/s: a perfect IMU at 50 Hz and 1 Hz fixes (0.5 m, with yaw)."""
    rng = np.random.default_rng(seed)
    gyro = np.array([0.0, 0.0, RATE_RADPS])
    accel = np.array([0.0, SPEED_MPS * RATE_RADPS, 9.81])  # centripetal, body left
    n_imu = int(duration_s * IMU_HZ) + 1
    imu = (ImuSample(i * 1_000_000_000 // IMU_HZ, gyro, accel) for i in range(n_imu))
    cov = np.eye(2) * 0.25

    def fixes() -> Iterator[PositionFix]:
        for s in range(1, int(duration_s)):
            x, y = truth_xy(s)
            xy = (x + rng.normal(0, 0.5), y + rng.normal(0, 0.5))
            yaw = math.remainder(RATE_RADPS * s + rng.normal(0, 0.01), 2 * math.pi)
            yield PositionFix(s * 1_000_000_000, xy, cov, yaw, 0.01)

    return merge_events(imu, fixes())


def test_online_fix_fuser_holds_bounded_state_over_a_simulated_hour() -> None:
    # 3,600 keyframes and 180,000 IMU samples fed one at a time: the samples, fixes and
    # error states it holds stay those of the smoother's lag, and the estimate stays on
    # the truth (the fixes keep it there).
    stream = FixFuser(NOISE, FuseConfig(keyframe_dt_s=1.0), keep_graph=False)
    fuser = stream.fuser
    held: list[tuple[int, int, int]] = []
    last_error_m = math.nan
    n_keyframes = 0
    for e in circling(3600.0):
        for kf in stream.feed(e):
            n_keyframes += 1
            assert kf.state is not None
            x, y = kf.state.pose().x(), kf.state.pose().y()
            tx, ty = truth_xy(kf.t_ns * 1e-9)
            last_error_m = math.hypot(x - tx, y - ty)
        if isinstance(e, PositionFix) and e.t_ns % 600_000_000_000 == 0:
            fixes_held = len(fuser.fixes) - fuser.fixes.first_row
            held.append((len(fuser.stream), fixes_held, len(fuser.factors.e_keys)))
    stream.finish()
    assert n_keyframes >= 3598
    assert last_error_m < 1.5
    assert len(held) == 5  # at 10, 20, ..., 50 min
    # At most the samples since the last keyframe (1 s at 50 Hz), one fix row, no keys.
    assert all(n_imu <= IMU_HZ + 2 and n_fix <= 1 and n_keys == 0 for n_imu, n_fix, n_keys in held)
    assert fuser.graph.size() == 0  # nothing kept for smoothing
