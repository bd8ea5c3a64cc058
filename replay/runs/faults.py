"""Fault injection, outside the navigation core: on the sensor stream and the localizer.

A camera blackout drops the images of the frames in a span of time (`blackout`: the
frames still arrive, marked ``blackout``). Wrong fixes localize a fraction of the frames
in a window far along the path from the one the navigator asked for
(`WrongFixLocalizer`), so that the localizer returns a confident fix somewhere else.
Biased fixes shift every fix of a run of frames by the same few metres in one direction
(`BiasedFixLocalizer`): a consistent error that no single fix gives away. All are
seeded: a run repeats.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.localize.fixes import LocalizerFix
from geonav.localize.localizer import Localizer
from geonav.nav.events import Event
from geonav.records import CameraFrame


@dataclass(frozen=True, slots=True)
class Faults:
    """Faults to inject (for testing recovery); the default injects none."""

    blackout_start_s: float | None = None
    """Camera blackout from this long after the first frame [s]; None: none."""
    blackout_s: float = 30.0
    """Length of the blackout [s]."""
    wrong_fix_fraction: float = 0.0
    """Fraction of the frames localized in a far-away window instead [-]."""
    wrong_fix_offset_m: float = 40.0
    """The far window is at least this far along the path from the prediction [m]."""
    biased_every_s: float | None = None
    """A run of biased fixes starts every this long after the first frame [s] (the first
    one this long after it); None: none."""
    biased_run_s: float = 5.0
    """Length of each run of biased fixes [s] (at most `biased_every_s`)."""
    biased_offset_m: float = 3.0
    """The fixes of a run are moved this far, in one direction drawn per run [m]."""
    seed: int = 0
    """Seed of the choice of wrong-fix frames and of the biased runs' directions."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.wrong_fix_fraction < 1.0:
            raise ValueError(f"wrong_fix_fraction must be in [0, 1), got {self.wrong_fix_fraction}")
        if self.blackout_start_s is not None and not (
            self.blackout_start_s >= 0 and self.blackout_s > 0
        ):
            raise ValueError("blackout start must be >= 0 s and its length > 0 s")
        if not self.wrong_fix_offset_m > 0:
            raise ValueError(f"wrong_fix_offset_m must be > 0, got {self.wrong_fix_offset_m}")
        every = self.biased_every_s
        if every is not None and not (math.isfinite(every) and every > 0):
            raise ValueError(f"biased_every_s must be > 0 (or left out), got {every}")
        if not (math.isfinite(self.biased_run_s) and self.biased_run_s > 0):
            raise ValueError(f"biased_run_s must be > 0, got {self.biased_run_s}")
        if every is not None and self.biased_run_s > every:
            raise ValueError(
                f"biased_run_s must be <= biased_every_s: runs of {self.biased_run_s:g} s "
                f"every {every:g} s overlap"
            )
        if not (math.isfinite(self.biased_offset_m) and self.biased_offset_m > 0):
            raise ValueError(f"biased_offset_m must be > 0, got {self.biased_offset_m}")

    @property
    def any(self) -> bool:
        """Whether anything is injected."""
        return (
            self.blackout_start_s is not None
            or self.wrong_fix_fraction > 0
            or self.biased_every_s is not None
        )


BLACKOUT = "blackout"
"""A frame's `bad_reason` (and `NavFrame.image`) inside an injected blackout."""


def blackout(events: Iterable[Event], faults: Faults) -> Iterator[Event]:
    """The events, with the camera images inside the fault's blackout dropped.

    The blackout starts `Faults.blackout_start_s` after the first camera frame; frames in
    it arrive without an image, marked `BLACKOUT` (frames already bad keep their reason).
    """
    start = faults.blackout_start_s
    first_ns: int | None = None
    for e in events:
        if start is not None and isinstance(e, CameraFrame):
            if first_ns is None:
                first_ns = e.t_ns
            rel = (e.t_ns - first_ns) * 1e-9
            if e.image_gray_u8 is not None and start <= rel < start + faults.blackout_s:
                e = replace(e, image_gray_u8=None, bad_reason=BLACKOUT)
        yield e


class WrongFixLocalizer:
    """A localizer that localizes a seeded fraction of the frames in a far-away window.

    It has the interface the navigator uses (`localize`, and the wrapped localizer's
    attributes). `wrong_t_ns` holds the times of the frames it faulted.

    Args:
        localizer: The real localizer.
        faults: `Faults.wrong_fix_fraction`, `wrong_fix_offset_m` and `seed` are used.
        station_range_m: The map's first and last reference station [m].
    """

    def __init__(
        self, localizer: Localizer, faults: Faults, station_range_m: tuple[float, float]
    ) -> None:
        self._inner = localizer
        self._faults = faults
        self._s_lo, self._s_hi = station_range_m
        self._rng = np.random.default_rng(faults.seed)
        self.wrong_t_ns: set[int] = set()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def _far_station(self, station: float) -> float:
        off = self._faults.wrong_fix_offset_m
        sign = 1.0 if self._rng.random() < 0.5 else -1.0
        for s in (station + sign * off, station - sign * off):
            if self._s_lo <= s <= self._s_hi:
                return s
        return self._s_lo if station - self._s_lo > self._s_hi - station else self._s_hi

    def localize(
        self,
        image_u8: npt.NDArray[np.uint8],
        station_m: float,
        t_ns: int,
        search_half_m: float | None = None,
        yaw_offset_rad: float = 0.0,
        altitude_m: float | None = None,
    ) -> LocalizerFix:
        """`Localizer.localize`, or, for the faulted frames, in a window far from `station_m`."""
        if self._rng.random() < self._faults.wrong_fix_fraction:
            self.wrong_t_ns.add(int(t_ns))
            return self._inner.localize(image_u8, self._far_station(station_m), t_ns)
        return self._inner.localize(
            image_u8, station_m, t_ns, search_half_m, yaw_offset_rad, altitude_m=altitude_m
        )


class BiasedFixLocalizer:
    """A localizer whose fixes, in runs of frames, are all moved by one offset per run.

    Run k (k = 1, 2, ...) covers the frames from ``k * biased_every_s`` to
    ``k * biased_every_s + biased_run_s`` after the first frame; its fixes (any status)
    are moved `Faults.biased_offset_m` in a direction drawn for that run from the seed.
    It has the interface the navigator uses (`localize`, and the wrapped localizer's
    attributes); it may wrap a `WrongFixLocalizer`. `biased_t_ns` holds the times of the
    frames it moved.

    Args:
        localizer: The localizer to wrap.
        faults: `Faults.biased_every_s` (not None), `biased_run_s`, `biased_offset_m` and
            `seed` are used.
        first_t_ns: Time of the flight's first camera frame [ns]; None: the first frame
            it is asked to localize.
    """

    def __init__(
        self,
        localizer: Localizer | WrongFixLocalizer,
        faults: Faults,
        first_t_ns: int | None = None,
    ) -> None:
        if faults.biased_every_s is None:
            raise ValueError("BiasedFixLocalizer needs faults.biased_every_s")
        self._inner = localizer
        self._faults = faults
        self._every_s = faults.biased_every_s
        self._first_ns = first_t_ns
        self.biased_t_ns: set[int] = set()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def run_of(self, t_ns: int) -> int | None:
        """The run (1, 2, ...) the frame at `t_ns` falls in; None: none."""
        if self._first_ns is None:
            self._first_ns = int(t_ns)
        rel_ns = int(t_ns) - self._first_ns
        every_ns = round(self._every_s * 1e9)
        run_ns = round(self._faults.biased_run_s * 1e9)
        k = rel_ns // every_ns
        return k if k >= 1 and rel_ns - k * every_ns < run_ns else None

    def offset_m(self, run: int) -> npt.NDArray[np.float64]:
        """The world offset (east, north) of the fixes of run `run` [m]."""
        angle = np.random.default_rng((self._faults.seed, run)).uniform(0.0, 2.0 * math.pi)
        return self._faults.biased_offset_m * np.array([math.cos(angle), math.sin(angle)])

    def localize(
        self,
        image_u8: npt.NDArray[np.uint8],
        station_m: float,
        t_ns: int,
        search_half_m: float | None = None,
        yaw_offset_rad: float = 0.0,
        altitude_m: float | None = None,
    ) -> LocalizerFix:
        """`Localizer.localize`, its fix moved by the run's offset inside a run."""
        fix = self._inner.localize(
            image_u8, station_m, t_ns, search_half_m, yaw_offset_rad, altitude_m=altitude_m
        )
        run = self.run_of(t_ns)
        if run is None:
            return fix
        self.biased_t_ns.add(int(t_ns))
        return replace(fix, world_xy=fix.world_xy + self.offset_m(run))
