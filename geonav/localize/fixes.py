"""Per-frame localizer results: `FixStatus` and the `LocalizerFix` record, as JSON Lines.

Every camera frame the localizer sees gives one `LocalizerFix`, accepted or not:
an expected failure (no map under the prediction, a spread-out or edge-bound
weight distribution, a covariance no noise model can take) is a status value,
never an exception. `to_json` / `from_json` give the one JSON object per frame
that ``RUN/frames.jsonl`` holds; non-finite numbers are written as ``null`` so
that every line is strict JSON.
"""

from __future__ import annotations

import enum
import json
import logging
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

RECORD_VERSION = 1
"""Version of the JSON layout written by `LocalizerFix.to_json`."""


class FixStatus(enum.Enum):
    """Outcome of localizing one frame; only `OK` fixes should become factors."""

    OK = "ok"
    """Accepted."""
    LOW_PEAK = "low_peak"
    """No reference resembles the live image (best weight at or below the configured floor)."""
    REJECTED_SIGMA = "rejected_sigma"
    """Paper III-D: sigma_x or sigma_y of the weight covariance above the limit."""
    REJECTED_EDGE = "rejected_edge"
    """The best reference lies on the along-track edge of the window (the peak may be outside)."""
    OFF_MAP = "off_map"
    """The window is empty: the predicted station lies outside the reference grid."""
    DEGENERATE_COV = "degenerate_cov"
    """Non-finite weights or a covariance that is not finite, symmetric and positive definite."""
    REJECTED_GATE = "rejected_gate"
    """The navigator's chi-square gate refused it against the prediction (set by displays;
    the localizer itself never returns it)."""

    @property
    def accepted(self) -> bool:
        """True for `OK`."""
        return self is FixStatus.OK


def _floats(x: npt.ArrayLike, shape: tuple[int, ...] | None, name: str) -> FloatArray:
    a = np.array(x, dtype=np.float64)
    if shape is not None and a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return a


def _jsonable(x: Any) -> Any:
    """Nested lists of finite floats, ``None`` for NaN and infinities."""
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return x


def _unnull(x: Any) -> Any:
    """Inverse of `_jsonable` for numbers: ``None`` back to NaN."""
    if x is None:
        return math.nan
    if isinstance(x, list):
        return [_unnull(v) for v in x]
    return x


@dataclass(frozen=True, slots=True)
class LocalizerFix:
    """One frame's localization, whatever its status.

    Position and covariances are in the world frame (ENU, metres) unless the name says
    along/cross: there axis 0 is along the path tangent at the fix (`tangent_yaw_rad`)
    and axis 1 is across it, positive to the left. A rejected fix keeps the numbers that
    led to the rejection; an `OFF_MAP` or `DEGENERATE_COV` fix may hold NaN.

    Shape:
        world_xy: (2,). cov_xy_m2, cov_along_cross_m2: (2, 2). top_index, top_weight: (T,),
        T <= 10, best first. heading_angles_rad, heading_weights: (A,), A = 0 without a
        heading search.
    """

    t_ns: int
    """Frame time [ns]."""
    status: FixStatus
    """Outcome."""
    world_xy: FloatArray
    """Position of the body in the world frame [m]."""
    yaw_rad: float
    """Heading, CCW from east [rad]; NaN when no heading was estimated."""
    cov_xy_m2: FloatArray
    """Position covariance in the world frame (ENU) [m^2]."""
    std_yaw_rad: float
    """Heading standard deviation [rad]; NaN when no heading was estimated."""
    cov_along_cross_m2: FloatArray
    """Position covariance in path axes (along, cross) [m^2]."""
    window: tuple[int, int]
    """Reference indices [start, stop) that were compared."""
    station_m: float
    """Predicted along-track station the window was centred on [m] (NaN if none)."""
    tangent_yaw_rad: float = math.nan
    """Path tangent used for the along/cross axes, CCW from east [rad]."""
    best_index: int = -1
    """Map index of the best reference (-1 if none)."""
    top_index: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    """Map indices of the largest weights, best first."""
    top_weight: FloatArray = field(default_factory=lambda: np.zeros(0))
    """Their kernel weights (or, for NID, 1 - NID) [-]."""
    heading_angles_rad: FloatArray = field(default_factory=lambda: np.zeros(0))
    """Rotations of the live image tried by the heading search, CCW [rad]."""
    heading_weights: FloatArray = field(default_factory=lambda: np.zeros(0))
    """Kernel weight of each rotated live image against the best reference [-]."""
    timings_ms: Mapping[str, float] = field(default_factory=dict)
    """Per-stage wall time [ms]."""
    method: str = "kernel"
    """Which localizer made it: ``kernel`` or ``nid``."""
    yaw_offset_rad: float = 0.0
    """The live image was turned by this before the comparison (the predicted heading minus
    the path tangent), CCW [rad]; `yaw_rad` includes it."""
    scale: float = 1.0
    """The live image was magnified by this before the comparison (its altitude over the
    map's) [-]."""
    search_window: tuple[int, int] | None = None
    """Reference indices [start, stop) of the coarse search that centred `window` on its
    best reference (an uncertain prediction); None: no coarse search."""

    def __post_init__(self) -> None:
        if not isinstance(self.status, FixStatus):
            raise TypeError(f"status must be a FixStatus, got {type(self.status)=}")
        set_ = object.__setattr__
        set_(self, "world_xy", _floats(self.world_xy, (2,), "world_xy"))
        set_(self, "cov_xy_m2", _floats(self.cov_xy_m2, (2, 2), "cov_xy_m2"))
        set_(
            self,
            "cov_along_cross_m2",
            _floats(self.cov_along_cross_m2, (2, 2), "cov_along_cross_m2"),
        )
        top_i = np.array(self.top_index, dtype=np.int64).reshape(-1)
        top_w = _floats(self.top_weight, None, "top_weight").reshape(-1)
        if top_i.shape != top_w.shape:
            raise ValueError(f"top_index {top_i.shape} and top_weight {top_w.shape} differ")
        set_(self, "top_index", top_i)
        set_(self, "top_weight", top_w)
        ang = _floats(self.heading_angles_rad, None, "heading_angles_rad").reshape(-1)
        hw = _floats(self.heading_weights, None, "heading_weights").reshape(-1)
        if ang.shape != hw.shape:
            raise ValueError(
                f"heading_angles_rad {ang.shape} and heading_weights {hw.shape} differ"
            )
        set_(self, "heading_angles_rad", ang)
        set_(self, "heading_weights", hw)
        start, stop = (int(v) for v in self.window)
        set_(self, "window", (start, stop))
        if self.search_window is not None:
            set_(self, "search_window", (int(self.search_window[0]), int(self.search_window[1])))
        set_(self, "timings_ms", {str(k): float(v) for k, v in self.timings_ms.items()})

    @property
    def accepted(self) -> bool:
        """True when the status is `FixStatus.OK`."""
        return self.status.accepted

    @property
    def has_heading(self) -> bool:
        """True when a heading was estimated."""
        return math.isfinite(self.yaw_rad)

    @property
    def std_xy_m(self) -> FloatArray:
        """Standard deviations (sigma_x, sigma_y) in the world frame [m]."""
        return np.sqrt(np.clip(np.diag(self.cov_xy_m2), 0.0, None))

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (strict JSON: non-finite numbers become ``null``)."""
        d: dict[str, Any] = {
            "version": RECORD_VERSION,
            "t_ns": int(self.t_ns),
            "method": self.method,
            "status": self.status.value,
            "accepted": self.accepted,
            "station_m": float(self.station_m),
            "window": list(self.window),
            "best_index": int(self.best_index),
            "top_index": self.top_index.tolist(),
            "top_weight": self.top_weight,
            "world_xy_m": self.world_xy,
            "yaw_rad": float(self.yaw_rad),
            "cov_xy_m2": self.cov_xy_m2,
            "std_yaw_rad": float(self.std_yaw_rad),
            "tangent_yaw_rad": float(self.tangent_yaw_rad),
            "cov_along_cross_m2": self.cov_along_cross_m2,
            "heading_angles_rad": self.heading_angles_rad,
            "heading_weights": self.heading_weights,
            "timings_ms": dict(self.timings_ms),
            "search_window": None if self.search_window is None else list(self.search_window),
            "yaw_offset_rad": float(self.yaw_offset_rad),
            "scale": float(self.scale),
        }
        out: dict[str, Any] = {k: _jsonable(v) for k, v in d.items()}
        out["timings_ms"] = {k: _jsonable(v) for k, v in self.timings_ms.items()}
        return out

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> LocalizerFix:
        """Inverse of `to_json`.

        Raises:
            ValueError: A newer record version, or a missing or malformed field.
        """
        version = int(d.get("version", RECORD_VERSION))
        if version > RECORD_VERSION:
            raise ValueError(f"localizer record version {version} is newer than {RECORD_VERSION}")
        try:
            return cls(
                t_ns=int(d["t_ns"]),
                status=FixStatus(d["status"]),
                world_xy=_unnull(d["world_xy_m"]),
                yaw_rad=_unnull(d["yaw_rad"]),
                cov_xy_m2=_unnull(d["cov_xy_m2"]),
                std_yaw_rad=_unnull(d["std_yaw_rad"]),
                cov_along_cross_m2=_unnull(d["cov_along_cross_m2"]),
                window=(int(d["window"][0]), int(d["window"][1])),
                station_m=_unnull(d["station_m"]),
                tangent_yaw_rad=_unnull(d.get("tangent_yaw_rad")),
                best_index=int(d.get("best_index", -1)),
                top_index=np.asarray(d.get("top_index", []), dtype=np.int64),
                top_weight=np.asarray(_unnull(d.get("top_weight", [])), dtype=np.float64),
                heading_angles_rad=np.asarray(
                    _unnull(d.get("heading_angles_rad", [])), dtype=np.float64
                ),
                heading_weights=np.asarray(_unnull(d.get("heading_weights", [])), np.float64),
                timings_ms={k: _unnull(v) for k, v in d.get("timings_ms", {}).items()},
                method=str(d.get("method", "kernel")),
                yaw_offset_rad=float(d.get("yaw_offset_rad") or 0.0),
                scale=float(d.get("scale") or 1.0),
                search_window=None
                if d.get("search_window") is None
                else (int(d["search_window"][0]), int(d["search_window"][1])),
            )
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"malformed localizer record: {exc!r}") from None


def write_fixes_jsonl(path: Path | str, fixes: Iterable[LocalizerFix]) -> Path:
    """Write fixes as JSON Lines (one `LocalizerFix.to_json` object per line).

    Returns:
        The file written.
    """
    path = Path(path)
    with path.open("w") as f:
        for fix in fixes:
            f.write(json.dumps(fix.to_json(), allow_nan=False, separators=(",", ":")) + "\n")
    return path


def read_fixes_jsonl(path: Path | str) -> Iterator[LocalizerFix]:
    """Read a file written by `write_fixes_jsonl`, one fix per non-empty line.

    Raises:
        ValueError: A line that is not a localizer record (the message names file and line).
    """
    path = Path(path)
    with path.open() as f:
        for n, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                yield LocalizerFix.from_json(json.loads(line))
            except ValueError as exc:
                raise ValueError(f"{path}:{n}: {exc}") from None
