"""replay: flight logs, their replay through the navigator, Rerun recordings and reports.

The only package that imports rerun; the `geonav` command lives here
(`replay.cli`) so that the import arrows stay one way.
"""

from __future__ import annotations

import logging

logging.getLogger(__name__).addHandler(logging.NullHandler())
