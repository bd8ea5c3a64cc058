"""geonav: the map and the localizer.

Geo frames, orthophoto I/O, the nadir camera and its renderer, the reference
grid, the learned codes and the kernel localizer. Nothing here imports torch
(only the training module does) or rerun (only `replay` does).
"""

from __future__ import annotations

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
