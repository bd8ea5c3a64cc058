"""Settings of the kernel localizer: `LocalizerConfig`, and the choices its fields allow."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2

HEADING_ESTIMATORS = ("paper", "parabola")
"""The heading estimators `LocalizerConfig.heading_estimator` names."""
HEADING_BORDERS = {"reflect": cv2.BORDER_REFLECT_101, "constant": cv2.BORDER_CONSTANT}
"""How a rotated live image's uncovered corners are filled (`LocalizerConfig.heading_border`):
name -> OpenCV border mode."""


PAPER_ALTITUDE_M = 40.0
"""Altitude of the paper's maps, which the localizer's default rules are set for [m]."""
PAPER_SPACING_M = 0.5
"""Grid spacing of the paper's maps [m]."""


def map_scale(altitude_m: float, spacing_m: float) -> float:
    """How much larger a map's ground scale is than the paper's [-].

    max(1, altitude / 40 m, spacing / 0.5 m): a view from higher covers more ground (its
    kernel weights spread over more metres); a coarser grid puts fewer references in a
    window of given length.
    """
    return max(1.0, altitude_m / PAPER_ALTITUDE_M, spacing_m / PAPER_SPACING_M)


@dataclass(frozen=True, slots=True)
class LocalizerConfig:
    """Settings of the kernel localizer."""

    window_half_m: float = 4.0
    """Half length of the reference window along the path, each side of the prediction [m]."""
    reject_sigma_m: float = 5.0
    """Reject when sigma_x or sigma_y of the weight covariance exceeds this (paper III-D) [m]."""
    reject_edge: bool = True
    """Reject when the best reference is on the first or last station of the window."""
    min_peak_weight: float = 0.0
    """`LOW_PEAK` when the largest kernel weight is at or below this [-] (cosine)."""
    null_quantile: float | None = 0.999
    """Also `LOW_PEAK` when the largest weight does not beat this quantile of the map's
    null: the best weights of reference views against the references at least one
    footprint away along the path (`geonav.localize.kernel.null_peak_weight`, computed
    when the localizer opens the map). A view of somewhere else (another place, or
    imagery that no longer matches) then gives no fix instead of a confident one near
    the window's centre [-]; None: no such test."""
    null_margin: float = 1.0
    """... beaten by this many times the null's spread: the peak must exceed
    q + margin (q - median), q the `null_quantile` of the null and median its median.
    Live views of other ground peak higher than the map's own references do against
    each other (other imagery, sensor effects) [-]."""
    heading: bool = True
    """Estimate the heading by rotating the live image (paper III-C)."""
    heading_angles_deg: tuple[float, ...] = tuple(float(a) for a in range(-5, 6))
    """Rotations of the live image, CCW on the screen [deg]."""
    heading_estimator: str = "paper"
    """``paper``: thresholded weighted mean of the angles (eq. 6); ``parabola``: vertex of
    the parabola through the best angle and its two neighbours (sub-step interpolation)."""
    heading_passes: int = 3
    """Passes of the position and heading stages: after the first, the position stage
    takes the code of the live image turned by the rotation nearest the heading found,
    and the heading is searched again against that pass's best reference; until the
    rotation repeats or this many passes were made. A live image turned off the
    references' heading matches a reference displaced along the turn, and the heading
    searched against that one leans back toward the turn the image was given, so with
    one pass (the paper's order) a fix's heading and position follow an error of the
    predicted heading the image was de-rotated by [-]."""
    heading_border: str = "reflect"
    """How the rotated image's uncovered corners are filled: ``reflect`` or ``constant`` (0)."""
    single_batch: bool = True
    """Encode the live image and its rotations in one batch (else: live, kernel, rotations)."""
    top_k: int = 10
    """Largest weights kept in the frame record."""
    scale_to_map: bool = True
    """`window_half_m` and `reject_sigma_m` are set for the paper's map (`PAPER_ALTITUDE_M`,
    `PAPER_SPACING_M`); the localizer multiplies both by the map's `map_scale`, so that a
    map flown higher or gridded coarser is judged as fairly. False: take them as given."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_half_m) and self.window_half_m > 0):
            raise ValueError(f"window_half_m must be positive, got {self.window_half_m=}")
        if not self.reject_sigma_m > 0:
            raise ValueError(f"reject_sigma_m must be positive, got {self.reject_sigma_m=}")
        angles = tuple(float(a) for a in self.heading_angles_deg)
        if self.heading and (
            len(angles) < 2
            or len(set(angles)) != len(angles)
            or not all(math.isfinite(a) and abs(a) < 90 for a in angles)
        ):
            raise ValueError(
                f"heading_angles_deg must be 2+ distinct finite angles in (-90, 90), got {angles}"
            )
        object.__setattr__(self, "heading_angles_deg", angles)
        if self.heading_border not in HEADING_BORDERS:
            raise ValueError(
                f"heading_border must be one of {sorted(HEADING_BORDERS)}, "
                f"got {self.heading_border!r}"
            )
        if not (math.isfinite(self.null_margin) and self.null_margin >= 0):
            raise ValueError(f"null_margin must be >= 0, got {self.null_margin=}")
        if self.null_quantile is not None and not 0 < self.null_quantile <= 1:
            raise ValueError(f"null_quantile must be in (0, 1] or None, got {self.null_quantile=}")
        if not (math.isfinite(self.min_peak_weight) and self.min_peak_weight >= 0):
            raise ValueError(f"min_peak_weight must be >= 0, got {self.min_peak_weight=}")
        if self.heading_estimator not in HEADING_ESTIMATORS:
            raise ValueError(
                f"heading_estimator must be one of {HEADING_ESTIMATORS}, "
                f"got {self.heading_estimator!r}"
            )
        if self.heading_passes < 1:
            raise ValueError(f"heading_passes must be >= 1, got {self.heading_passes=}")
        if self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k=}")

    def for_map(self, altitude_m: float, spacing_m: float) -> LocalizerConfig:
        """These settings for a map flown at `altitude_m` with grid `spacing_m` (`scale_to_map`)."""
        k = map_scale(altitude_m, spacing_m) if self.scale_to_map else 1.0
        if k == 1.0:
            return self
        return replace(
            self,
            window_half_m=self.window_half_m * k,
            reject_sigma_m=self.reject_sigma_m * k,
            scale_to_map=False,
        )
