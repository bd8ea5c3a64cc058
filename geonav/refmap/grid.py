"""The reference grid of paper section III-A: poses along and across the planned path.

Every `spacing_m` along the path (stations 0, spacing, 2 spacing, ... up to the
path's length) and, at each station, lateral offsets every `spacing_m` out to
`lateral_m` on either side; the defaults (0.5 m, 5 m) give 21 poses per station
and 42 per metre, as in the paper. Poses are stored station-major, so the poses
within +-4 m of any station are one contiguous slice found by binary search.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.geo.path import PathPolyline

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class GridConfig:
    """Where the reference views are rendered."""

    spacing_m: float = 0.5
    """Step along and across the path [m]."""
    lateral_m: float = 5.0
    """Largest lateral offset on either side of the path [m]."""
    heading_deg: float | None = None
    """Constant heading, CCW from east [deg]; None follows the path tangent."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.spacing_m) and self.spacing_m > 0):
            raise ValueError(f"spacing_m must be positive, got {self.spacing_m=}")
        if not (math.isfinite(self.lateral_m) and self.lateral_m >= 0):
            raise ValueError(f"lateral_m must be >= 0, got {self.lateral_m=}")
        if self.heading_deg is not None and not math.isfinite(self.heading_deg):
            raise ValueError(f"heading_deg must be finite, got {self.heading_deg=}")

    @property
    def lateral_steps(self) -> int:
        """Number of lateral steps on each side of the path."""
        return math.floor(self.lateral_m / self.spacing_m + 1e-9)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description."""
        return {
            "spacing_m": self.spacing_m,
            "lateral_m": self.lateral_m,
            "heading": "tangent" if self.heading_deg is None else self.heading_deg,
        }


@dataclass(frozen=True)
class ReferenceGrid:
    """Reference poses, station-major.

    Attributes:
        station_m: (N,) along-track station of each pose [m], non-decreasing.
        lateral_index: (N,) lateral index l, offset = l * spacing, positive to the left.
        world_xyyaw: (N, 3) pose in the world frame: x, y [m], yaw CCW from east [rad].
        config: The grid parameters.
    """

    station_m: FloatArray
    lateral_index: npt.NDArray[np.int16]
    world_xyyaw: FloatArray
    config: GridConfig = field(default_factory=GridConfig)

    def __post_init__(self) -> None:
        n = len(self.station_m)
        if self.lateral_index.shape != (n,) or self.world_xyyaw.shape != (n, 3):
            raise ValueError(
                f"inconsistent grid arrays: {self.station_m.shape}, "
                f"{self.lateral_index.shape}, {self.world_xyyaw.shape}"
            )
        if n and np.any(np.diff(self.station_m) < 0):
            raise ValueError("grid poses must be sorted by station")

    @classmethod
    def along(cls, path: PathPolyline, config: GridConfig | None = None) -> ReferenceGrid:
        """Lay the grid along a path."""
        cfg = config or GridConfig()
        n_st = math.floor(path.length_m / cfg.spacing_m + 1e-9) + 1
        stations = np.arange(n_st) * cfg.spacing_m
        centre = path.point_at(stations)
        tangent = path.tangent_yaw_at(stations)
        left = np.column_stack([-np.sin(tangent), np.cos(tangent)])
        lat_idx = np.arange(-cfg.lateral_steps, cfg.lateral_steps + 1)
        xy = centre[:, None, :] + (lat_idx * cfg.spacing_m)[None, :, None] * left[:, None, :]
        if cfg.heading_deg is None:
            yaw = np.repeat(tangent, len(lat_idx))
        else:
            yaw = np.full(n_st * len(lat_idx), math.radians(cfg.heading_deg))
        yaw = np.angle(np.exp(1j * yaw))  # wrap to (-pi, pi]
        return cls(
            station_m=np.repeat(stations, len(lat_idx)),
            lateral_index=np.tile(lat_idx, n_st).astype(np.int16),
            world_xyyaw=np.column_stack([xy.reshape(-1, 2), yaw]),
            config=cfg,
        )

    def __len__(self) -> int:
        return len(self.station_m)

    def window(self, station_m: float, half_width_m: float = 4.0) -> slice:
        """Poses with station within [s - half_width, s + half_width], as a slice."""
        lo = int(np.searchsorted(self.station_m, station_m - half_width_m - 1e-9, side="left"))
        hi = int(np.searchsorted(self.station_m, station_m + half_width_m + 1e-9, side="right"))
        return slice(lo, hi)
