"""Fault injection on the sensor stream and the localizer, outside the navigation core."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from geonav.nav.events import ImuSample, merge_events
from geonav.records import CameraFrame
from replay.runs.faults import BLACKOUT, Faults, WrongFixLocalizer, blackout


def test_faults_refuse_nonsense_and_say_whether_any_is_injected() -> None:
    with pytest.raises(ValueError):
        Faults(wrong_fix_fraction=1.0)
    with pytest.raises(ValueError):
        Faults(blackout_start_s=-1.0)
    with pytest.raises(ValueError):
        Faults(wrong_fix_offset_m=0.0)
    assert not Faults().any and Faults(wrong_fix_fraction=0.1).any
    assert Faults(blackout_start_s=0.0).any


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
    got = [wrong.localize(None, s, i, 4.0, 0.1, altitude_m=40.0) for i, s in enumerate(asked)]  # type: ignore[arg-type]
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
