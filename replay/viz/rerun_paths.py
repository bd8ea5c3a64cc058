"""Entity paths and timelines of geonav's Rerun recordings: the one place they are spelled.

Everything under `WORLD` is in the world frame (ENU, metres: x east, y north, z up) and
is drawn in the 3-D view; ``images/...`` and `HEATMAP` are 2-D images in pixels;
``plots/...`` are scalar time series. A script that reads a recording back (tests,
notebooks) should use these names rather than string literals.
"""

from __future__ import annotations

TIMELINE_TIME = "t_ns"
"""Timestamp timeline: the log's clock, nanoseconds."""
TIMELINE_FRAME = "frame"
"""Sequence timeline: camera frame index."""

WORLD = "world"
"""Root of the 3-D view; carries `ViewCoordinates.RIGHT_HAND_Z_UP`."""
ORTHO = "world/ortho"
"""The orthophoto, a textured quad at z = 0 (static)."""
GRID = "world/grid"
"""Reference poses of the map, points (static)."""
PATH = "world/path"
"""The planned path the grid was laid along, a line strip (static)."""
TRUTH = "world/truth"
"""The true track, a line strip (static)."""
TRUTH_POSE = "world/truth/pose"
"""The true position: at ground-truth times as columns on ``t_ns``, and at each frame."""
FIXES_ACCEPTED = "world/fixes/accepted"
"""Accepted localizer fixes, a point a frame (temporal; the view shows their history)."""
FIXES_REJECTED = "world/fixes/rejected"
"""Rejected localizer fixes, a point a frame (temporal; the view shows their history)."""
FIX_CURRENT = "world/fixes/current"
"""This frame's fix, one point coloured by status (temporal)."""
FIX_ELLIPSE = "world/fixes/ellipses"
"""3-sigma ellipse of this frame's fix covariance (temporal)."""
FUSED_TRACK = "world/fused/track"
"""The fused track, a segment a frame (temporal; the view shows its history)."""
FUSED_POSE = "world/fused/pose"
"""The fused body pose of this frame: `Transform3D` + axes (temporal)."""
FUSED_FOOTPRINT = "world/fused/pose/footprint"
"""The camera's ground footprint in the body frame, so it follows the pose (static)."""
FUSED_COV = "world/fused/cov"
"""3-sigma ellipse of the fused horizontal covariance (temporal)."""
WINDOW = "world/window"
"""Reference poses compared this frame, coloured by kernel weight (temporal, rate-limited)."""

LIVE_IMAGE = "images/live"
"""The live camera image (rate-limited)."""
REFERENCE_IMAGE = "images/reference"
"""The best reference view of the frame (rate-limited)."""

HEATMAP = "heatmap"
HEATMAP_WEIGHTS = "heatmap/weights"
"""Kernel weights over the window, an RGB image: rows are stations (ahead on top),
columns lateral offsets (left on the left), brighter is heavier (rate-limited)."""

IMU_GYRO = "plots/imu/gyro"
"""Angular rate, body frame [rad/s], x/y/z series."""
IMU_ACCEL = "plots/imu/accel"
"""Specific force, body frame [m/s^2], x/y/z series."""
TIMING = "plots/timing"
"""Per-stage wall time [ms]; one child per stage (see `timing_path`)."""
HISTORY = (FUSED_TRACK, FIXES_ACCEPTED, FIXES_REJECTED)
"""Entities the world view shows from the start up to the time cursor, not just at it."""
NON_INTERACTIVE = (ORTHO, GRID)
"""Entities that show no hover tooltip (the orthophoto's would cover the view)."""

ERROR = "plots/error"
ERROR_FUSED = "plots/error/fused_m"
"""Horizontal error of the fused estimate against the truth [m]."""
ERROR_FIX = "plots/error/fix_m"
"""Horizontal error of this frame's localizer fix against the truth [m]."""
FUSED_SIGMA3 = "plots/error/fused_3sigma_m"
"""3 x the largest standard deviation of the fused horizontal covariance [m]."""
FIX_SIGMA3 = "plots/error/fix_3sigma_m"
"""3 x the largest standard deviation of the fix covariance [m]."""


def timing_path(stage: str) -> str:
    """The series of one pipeline stage's wall time, e.g. ``plots/timing/encode``."""
    # Entity path parts cannot hold '/', spaces are legal but awkward in the UI.
    part = "".join(c if (c.isalnum() or c in "_-.") else "_" for c in stage) or "_"
    return f"{TIMING}/{part}"
