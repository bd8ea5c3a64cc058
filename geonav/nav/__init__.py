"""The streaming navigation core: fuser, start-up, error states, navigator and config."""

from __future__ import annotations
