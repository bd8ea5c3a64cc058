"""``python -m replay.cli``: the ``geonav`` command."""

from __future__ import annotations

import sys

from replay.cli.main import main

sys.exit(main())
