"""The settings of `geonav nav`: `NavSettings`, the ``[nav]`` table of a config file.

``[nav.faults]`` is the `Faults` to inject, ``[nav.navigator]`` the `NavigatorConfig`
with its nested tables (``[nav.navigator.fuse]``, ``[nav.navigator.localizer]``, ...):
everything that decides the run's result besides its inputs (see `replay.cli.settings`).
Imported when `geonav nav` runs (or shows a default in its --help), not before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from geonav.nav.navigator_config import NavigatorConfig
from replay.runs.faults import Faults


@dataclass(frozen=True, slots=True)
class NavSettings:
    """`geonav nav` (``[nav]``): everything that decides its result, besides the inputs."""

    mode: Literal["online", "offline"] = "online"
    """online: fixed-lag smoother, causal; offline: batch smoothing."""
    start_xy: tuple[float, float] | None = None
    """Search for the first fix around this position, in the orthophoto's CRS units (with
    --map); left out: search the whole map."""
    start_sigma_m: float = 10.0
    """Standard deviation of `start_xy`, each coordinate [m]."""
    start_yaw_deg: float | None = None
    """Initial heading, counter-clockwise from east [deg]; with it the navigator starts at
    `start_xy` at the first frame (at rest or hovering); left out: unknown."""
    start_yaw_sigma_deg: float = 10.0
    """Standard deviation of `start_yaw_deg` [deg]."""
    start_offset_m: float | None = None
    """Fault injection: start the search this far to the left of the true start (needs
    ground truth; claimed sigma 5 m) [m]; left out: none."""
    calibration: Literal["same-date", "cross-date"] = "same-date"
    """Fix error model: the map's own, or the cross-date one `geonav eval --pairs` stored
    with it (`geonav.localize.cross_date_model`; then leave navigator.cov_scale out)."""
    max_frames: int | None = None
    """Stop after this many frames; left out: all."""
    tolerant: bool = False
    """Accept a flight with bad rows or unreadable images (those frames use the IMU)."""
    threads: int = 2
    """Encoder threads (they do not change the result)."""
    faults: Faults = field(default_factory=Faults)
    """Faults to inject, to test recovery (with --map)."""
    navigator: NavigatorConfig = field(default_factory=NavigatorConfig)
    """The navigator: localizer, graph (navigator.fuse, also for --fixes), fix model."""

    def __post_init__(self) -> None:
        if self.start_xy is not None and not all(math.isfinite(v) for v in self.start_xy):
            raise ValueError(f"start_xy must be finite, got {self.start_xy}")
        if not (math.isfinite(self.start_sigma_m) and self.start_sigma_m > 0):
            raise ValueError(f"start_sigma_m must be > 0, got {self.start_sigma_m}")
        if self.start_yaw_deg is not None and self.start_xy is None:
            raise ValueError("start_yaw_deg needs start_xy")
        if not (math.isfinite(self.start_yaw_sigma_deg) and self.start_yaw_sigma_deg > 0):
            raise ValueError(f"start_yaw_sigma_deg must be > 0, got {self.start_yaw_sigma_deg}")
        if self.start_offset_m is not None and not (
            math.isfinite(self.start_offset_m) and self.start_offset_m > 0
        ):
            raise ValueError(f"start_offset_m must be > 0 (or left out), got {self.start_offset_m}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1 (or left out), got {self.max_frames}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.calibration == "cross-date" and self.navigator.cov_scale is not None:
            raise ValueError(
                "calibration 'cross-date' takes the fixes' covariance scale from the map: "
                f"leave navigator.cov_scale out (it is {self.navigator.cov_scale})"
            )
