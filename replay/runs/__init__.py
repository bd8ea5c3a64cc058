"""Run folders: localize, nav, eval, cross-date studies and the demo."""

from __future__ import annotations
