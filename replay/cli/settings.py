"""The settings of `geonav map build | train | calibrate` and `geonav localize`.

Each frozen dataclass is a table of a config file (`replay.cli.configfile`):
`LocalizeSettings` is ``[localize]``, its `LocalizerConfig` ``[localize.localizer]``,
and so on (`geonav nav`'s are in `replay.runs.nav_settings`; `geonav sim flight` reads
``[sim.flight]`` straight into `replay.sim.flight.SimConfig`). Inputs and outputs (the
map, flight, run folders) stay on the command line: the same file with other inputs is
the same experiment on other data.

This module imports the library's config modules (not torch): the commands import it
when they run, and ``--help`` when it shows a default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from geonav.codes.encoder import INPUT_NORMS
from geonav.imaging.camera import NadirCamera
from geonav.localize.calibration import ALTITUDE_SPREAD_M, CALIBRATION_VIEWS
from geonav.localize.config import LocalizerConfig
from geonav.refmap.grid import GridConfig
from replay.cli.args import parse_wxh_px


@dataclass(frozen=True, slots=True)
class MapBuildSettings:
    """`geonav map build` (``[map.build]``)."""

    altitude_m: float = 40.0
    """Camera height above ground of the reference views [m]."""
    grid: GridConfig = field(default_factory=GridConfig)
    """Where the reference views are (spacing, lateral extent, heading; heading_deg left
    out: the path tangent)."""
    ortho_crs: str | None = None
    """CRS of an orthophoto whose file has none (EPSG code, WKT, PROJ); left out: the file's."""
    cache_views: bool = False
    """Also render every view to views.npy."""
    camera: str = "320x160"
    """Size of the reference views, WIDTHxHEIGHT [px] (the map's encoder takes this size;
    the autoencoder needs multiples of its step, 32 for every preset)."""
    hfov_deg: float = 90.0
    """Horizontal field of view of the reference views [deg]."""
    track_spacing_m: float | None = None
    """An area map's distance between tracks [m]; left out: 2 lateral + spacing (their
    corridors abutting)."""

    def __post_init__(self) -> None:
        if self.track_spacing_m is not None and not (
            math.isfinite(self.track_spacing_m) and self.track_spacing_m > 0
        ):
            raise ValueError(f"track_spacing_m must be > 0, got {self.track_spacing_m}")
        if not (math.isfinite(self.altitude_m) and self.altitude_m > 0):
            raise ValueError(
                f"altitude_m must be a positive number of metres, got {self.altitude_m}"
            )
        try:
            parse_wxh_px(self.camera)
        except ValueError:
            raise ValueError(
                "camera must be WIDTHxHEIGHT in pixels, each >= 1 (e.g. 320x160), "
                f"got {self.camera!r}"
            ) from None
        if not (math.isfinite(self.hfov_deg) and 0.0 < self.hfov_deg < 180.0):
            raise ValueError(f"hfov_deg must be in (0, 180) degrees, got {self.hfov_deg}")

    @property
    def nadir_camera(self) -> NadirCamera:
        """The reference camera these settings describe."""
        w, h = parse_wxh_px(self.camera)
        return NadirCamera(w, h, self.hfov_deg)


@dataclass(frozen=True, slots=True)
class MapTrainSettings:
    """`geonav map train` (``[map.train]``; `geonav.map_train.train_map`'s arguments)."""

    encoder: Literal["ae", "pca"] | None = None
    """The paper's autoencoder, or PCA of the views (on edges unless input_norm says
    otherwise: the best measured across dates); left out: pca on a corridor map, ae on an
    area map (`geonav.map_train.default_encoder`)."""
    preset: str = "cpu"
    """Autoencoder preset, a name of `geonav.codes.autoencoder.PRESETS`."""
    epochs: int | None = None
    """Override the preset's epochs; left out: the preset's."""
    input_norm: str | None = None
    """Input preprocessing (`geonav.codes.encoder.INPUT_NORMS`); left out: the preset's for
    ae, grad for pca (unit: the raw-pixel baseline)."""
    code_dim: int | None = None
    """Code length; left out: the preset's for ae, 256 for pca."""
    code_dtype: Literal["float16", "int8"] = "int8"
    """How codes are stored: int8 (D bytes a view) or float16 (2 D)."""
    device: str | None = None
    """Torch device (cpu, cuda); left out: cuda if present."""
    threads: int = 2
    """onnxruntime threads when encoding the map."""
    calibration_views: int = CALIBRATION_VIEWS
    """Live views that calibrate the fix covariance afterwards; 0 skips it."""
    max_train_views: int | None = None
    """Fit on at most this many views, spread along the path; left out: all of them."""
    max_steps: int | None = None
    """Stop after this many optimizer steps; left out: the preset's epochs."""
    select: Literal["retrieval", "loss"] = "retrieval"
    """How the epoch is chosen: held-out retrieval of live views, or validation loss."""

    def __post_init__(self) -> None:
        for name in ("epochs", "code_dim", "max_train_views", "max_steps"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"{name} must be >= 1 (or left out), got {v}")
        if self.input_norm is not None and self.input_norm not in INPUT_NORMS:
            raise ValueError(f"input_norm must be one of {INPUT_NORMS}, got {self.input_norm!r}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.calibration_views < 0:
            raise ValueError(f"calibration_views must be >= 0, got {self.calibration_views}")


@dataclass(frozen=True, slots=True)
class MapCalibrateSettings:
    """`geonav map calibrate` (``[map.calibrate]``)."""

    views: int = CALIBRATION_VIEWS
    """Live views at random poses (sequences, turns and pairs scale with it)."""
    altitude_spread_m: float = ALTITUDE_SPREAD_M
    """Take the views up to this far above or below the map's altitude [m]."""
    threads: int = 2
    """onnxruntime threads."""

    def __post_init__(self) -> None:
        if self.views < 1:
            raise ValueError(f"views must be at least 1 calibration view, got {self.views}")
        if not (math.isfinite(self.altitude_spread_m) and self.altitude_spread_m >= 0):
            raise ValueError(f"altitude_spread_m must be >= 0, got {self.altitude_spread_m}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")


@dataclass(frozen=True, slots=True)
class LocalizeSettings:
    """`geonav localize` (``[localize]``)."""

    method: Literal["kernel", "nid"] = "kernel"
    """kernel (the paper's) or nid (the mutual-information baseline)."""
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    """The kernel localizer."""
    every: int = 1
    """Localize every n-th frame."""
    max_frames: int | None = None
    """Stop after this many frames; left out: all."""
    tolerant: bool = False
    """Skip unreadable frames instead of refusing the flight."""
    threads: int = 2
    """Encoder threads (they do not change the result)."""

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1 (or left out), got {self.max_frames}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
