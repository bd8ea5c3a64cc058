"""Settings of the kernel localizer: `LocalizerConfig`, and the choices its fields allow."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2

HEADING_ESTIMATORS = ("paper", "parabola")
"""The heading estimators `LocalizerConfig.heading_estimator` names."""
HEADING_BORDERS = {"reflect": cv2.BORDER_REFLECT_101, "constant": cv2.BORDER_CONSTANT}
"""How a rotated live image's uncovered corners are filled (`LocalizerConfig.heading_border`):
name -> OpenCV border mode."""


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
    heading: bool = True
    """Estimate the heading by rotating the live image (paper III-C)."""
    heading_angles_deg: tuple[float, ...] = tuple(float(a) for a in range(-5, 6))
    """Rotations of the live image, CCW on the screen [deg]."""
    heading_estimator: str = "paper"
    """``paper``: thresholded weighted mean of the angles (eq. 6); ``parabola``: vertex of
    the parabola through the best angle and its two neighbours (sub-step interpolation)."""
    heading_border: str = "reflect"
    """How the rotated image's uncovered corners are filled: ``reflect`` or ``constant`` (0)."""
    single_batch: bool = True
    """Encode the live image and its rotations in one batch (else: live, kernel, rotations)."""
    top_k: int = 10
    """Largest weights kept in the frame record."""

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
        if not (math.isfinite(self.min_peak_weight) and self.min_peak_weight >= 0):
            raise ValueError(f"min_peak_weight must be >= 0, got {self.min_peak_weight=}")
        if self.heading_estimator not in HEADING_ESTIMATORS:
            raise ValueError(
                f"heading_estimator must be one of {HEADING_ESTIMATORS}, "
                f"got {self.heading_estimator!r}"
            )
        if self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k=}")
