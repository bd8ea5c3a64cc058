"""Fault injection on the sensor stream and the localizer, outside the navigation core."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.nav.events import ImuSample, merge_events
from geonav.records import CameraFrame
from replay.runs.faults import BLACKOUT, BiasedFixLocalizer, Faults, WrongFixLocalizer, blackout


def test_faults_refuse_nonsense_and_say_whether_any_is_injected() -> None:
    with pytest.raises(ValueError):
        Faults(wrong_fix_fraction=1.0)
    with pytest.raises(ValueError):
        Faults(blackout_start_s=-1.0)
    with pytest.raises(ValueError):
        Faults(wrong_fix_offset_m=0.0)
    assert not Faults().any and Faults(wrong_fix_fraction=0.1).any
    assert Faults(blackout_start_s=0.0).any


@pytest.mark.parametrize(
    ("kw", "says"),
    [
        ({"biased_every_s": 0.0}, "biased_every_s must be > 0"),
        ({"biased_every_s": -5.0}, "biased_every_s must be > 0"),
        ({"biased_every_s": float("nan")}, "biased_every_s must be > 0"),
        ({"biased_run_s": 0.0}, "biased_run_s must be > 0"),
        ({"biased_every_s": 4.0, "biased_run_s": 5.0}, "biased_run_s must be <= biased_every_s"),
        ({"biased_offset_m": 0.0}, "biased_offset_m must be > 0"),
        ({"biased_offset_m": float("inf")}, "biased_offset_m must be > 0"),
    ],
)
def test_faults_refuse_bad_biased_runs(kw: dict[str, float], says: str) -> None:
    with pytest.raises(ValueError, match=says):
        Faults(**kw)  # type: ignore[arg-type]


def test_biased_fixes_count_as_a_fault() -> None:
    assert Faults(biased_every_s=20.0).any
    assert not Faults(biased_run_s=8.0, biased_offset_m=1.0).any  # no runs without every_s


def test_blackout_drops_the_images_of_its_span_after_the_first_frame_only() -> None:
    image = np.zeros((4, 8), np.uint8)
    t0 = 5_000_000_000  # the first frame, not the clock's zero, starts the blackout
    frames = [CameraFrame(t0 + i * 100_000_000, image, frame_index=i) for i in range(50)]
    imu = [ImuSample(t0 + i * 5_000_000, np.zeros(3), np.zeros(3)) for i in range(1000)]
    out = list(blackout(merge_events(imu, frames), Faults(blackout_start_s=1.0, blackout_s=2.0)))
    assert sum(isinstance(e, ImuSample) for e in out) == 1000  # the IMU untouched
    cams = [e for e in out if isinstance(e, CameraFrame)]
    dark = [e.frame_index for e in cams if e.image_gray_u8 is None]
    assert dark == list(range(10, 30))  # [1 s, 3 s) after the first frame
    assert all(e.bad_reason == BLACKOUT for e in cams if e.image_gray_u8 is None)
    assert all(e.bad_reason == "" for e in cams if e.image_gray_u8 is not None)


class _Recorder:
    """Stands in for the map's localizer: records where it was asked to look."""

    config = "the wrapped localizer's config"

    def __init__(self) -> None:
        self.calls: list[tuple[float, Any]] = []

    def localize(self, image: Any, station_m: float, t_ns: int, *rest: Any, **kw: Any) -> Any:
        self.calls.append((station_m, rest))
        return station_m


def test_wrong_fixes_look_a_fault_offset_away_inside_the_map_for_a_seeded_fraction() -> None:
    inner = _Recorder()
    faults = Faults(wrong_fix_fraction=0.3, wrong_fix_offset_m=40.0, seed=2)
    wrong = WrongFixLocalizer(inner, faults, (0.0, 100.0))  # type: ignore[arg-type]
    asked = np.random.default_rng(0).uniform(0.0, 100.0, 400)
    at = wrong.localize
    got: list[Any] = [at(None, s, i, 4.0, 0.1, altitude_m=40.0) for i, s in enumerate(asked)]  # type: ignore[arg-type]
    faulted = sorted(wrong.wrong_t_ns)
    assert 0.22 < len(faulted) / len(asked) < 0.38
    for i, (s, g) in enumerate(zip(asked, got, strict=True)):
        if i in wrong.wrong_t_ns:
            assert 0.0 <= g <= 100.0
            assert abs(g - s) >= 40.0 - 1e-9 or g in (0.0, 100.0)  # else at an end of the map
        else:
            assert g == s and inner.calls[i][1] == (4.0, 0.1)  # the window asked for
    assert wrong.config == inner.config  # the rest is the wrapped localizer's
    again = WrongFixLocalizer(_Recorder(), faults, (0.0, 100.0))  # type: ignore[arg-type]
    for i, s in enumerate(asked):
        again.localize(None, s, i)  # type: ignore[arg-type]
    assert sorted(again.wrong_t_ns) == faulted  # seeded: a run repeats


class _FixAtStation:
    """Stands in for the map's localizer: an OK fix at (station, 0)."""

    config = "the wrapped localizer's config"

    def localize(self, image: Any, station_m: float, t_ns: int, *rest: Any, **kw: Any) -> Any:
        return LocalizerFix(
            t_ns=t_ns,
            status=FixStatus.OK,
            world_xy=np.array([station_m, 0.0]),
            yaw_rad=0.1,
            cov_xy_m2=np.diag([0.5, 0.25]),
            std_yaw_rad=0.01,
            cov_along_cross_m2=np.diag([0.5, 0.25]),
            window=(0, 10),
            station_m=station_m,
        )


def test_biased_fixes_move_exactly_the_runs_fixes_by_one_offset_per_run() -> None:
    t0 = 5_000_000_000  # the first frame, not the clock's zero, starts the count
    faults = Faults(biased_every_s=10.0, biased_run_s=3.0, biased_offset_m=2.5, seed=4)
    biased = BiasedFixLocalizer(_FixAtStation(), faults, first_t_ns=t0)  # type: ignore[arg-type]
    ts = [t0 + i * 100_000_000 for i in range(400)]  # 10 Hz for 40 s
    got = [biased.localize(None, 0.5 * i, t, 4.0, altitude_m=40.0) for i, t in enumerate(ts)]  # type: ignore[arg-type]
    s10, s3 = 10_000_000_000, 3_000_000_000
    want = {t for t in ts if t - t0 >= s10 and (t - t0) % s10 < s3}
    assert biased.biased_t_ns == want and len(want) == 3 * 30  # [10, 13), [20, 23), [30, 33) s
    offsets: dict[int, set[tuple[float, float]]] = {}
    for i, (t, fix) in enumerate(zip(ts, got, strict=True)):
        d = fix.world_xy - np.array([0.5 * i, 0.0])
        if t in want:
            assert np.linalg.norm(d) == pytest.approx(2.5)
            offsets.setdefault((t - t0) // s10, set()).add(tuple(np.round(d, 9)))
        else:
            assert np.array_equal(d, [0.0, 0.0])  # untouched
        assert fix.status is FixStatus.OK and fix.cov_xy_m2[1, 1] == 0.25 and fix.t_ns == t
    assert sorted(offsets) == [1, 2, 3]
    assert all(len(v) == 1 for v in offsets.values())  # one direction per run ...
    assert len({next(iter(v)) for v in offsets.values()}) == 3  # ... drawn per run
    assert biased.config == _FixAtStation.config  # the rest is the wrapped localizer's
    # Seeded, and counted from the first frame asked when no first frame is given.
    again = BiasedFixLocalizer(_FixAtStation(), faults)  # type: ignore[arg-type]
    again_xy = [again.localize(None, 0.5 * i, t).world_xy for i, t in enumerate(ts)]  # type: ignore[arg-type]
    assert again.biased_t_ns == want
    assert np.array_equal(np.array(again_xy), np.array([f.world_xy for f in got]))


def test_biased_fixes_wrap_wrong_fixes_so_both_faults_can_run_together() -> None:
    faults = Faults(wrong_fix_fraction=0.3, biased_every_s=1.0, biased_run_s=0.5, seed=2)
    wrong = WrongFixLocalizer(_FixAtStation(), faults, (0.0, 100.0))  # type: ignore[arg-type]
    both = BiasedFixLocalizer(wrong, faults, first_t_ns=0)
    ts = [i * 50_000_000 for i in range(200)]  # 20 Hz for 10 s
    got = [both.localize(None, 50.0, t) for t in ts]  # type: ignore[arg-type]
    assert both.wrong_t_ns is wrong.wrong_t_ns and 30 < len(wrong.wrong_t_ns) < 90
    assert len(both.biased_t_ns) == 9 * 10 and both.biased_t_ns & wrong.wrong_t_ns
    for t, fix in zip(ts, got, strict=True):
        moved = np.linalg.norm(fix.world_xy - [fix.station_m, 0.0])  # from where it looked
        assert moved == pytest.approx(3.0 if t in both.biased_t_ns else 0.0)
        assert (fix.station_m != 50.0) == (t in wrong.wrong_t_ns)
    with pytest.raises(ValueError, match="biased_every_s"):
        BiasedFixLocalizer(wrong, Faults())
