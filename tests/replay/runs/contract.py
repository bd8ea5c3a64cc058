"""What every run folder promises its readers (DESIGN.md: add freely, rename never)."""

from __future__ import annotations

METRIC_KEYS = (
    "frames",
    "frames_with_pose",
    "localizer_success_rate",
    "rmse_east_m",
    "rmse_north_m",
    "rmse_along_m",
    "rmse_cross_m",
    "rmse_horizontal_m",
    "rmse_yaw_deg",
    "max_horizontal_error_m",
    "per_frame_ms_median",
    "per_frame_ms_p95",
    "nees_mean",
    "localizer_rmse_along_m",
    "localizer_rmse_cross_m",
    "localizer_rmse_yaw_deg",
)
"""Keys every run's metrics.json holds."""
