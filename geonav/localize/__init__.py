"""The kernel localizer, the NID baseline, fix records and covariance calibration."""

from __future__ import annotations
