"""Rerun recordings and matplotlib plots."""

from __future__ import annotations
