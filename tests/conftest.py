"""Shared fixtures: real data beside the repository, and small synthetic orthophotos."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    """The real data folder (../shared/data); skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA}")
    return SHARED_DATA


def textured(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A seeded multi-scale texture, uint8 (H, W, 3), for rendering tests."""
    import cv2

    rng = np.random.default_rng(seed)
    acc = np.zeros((height, width), np.float32)
    for scale in (4, 16, 64):
        small = rng.normal(size=(height // scale + 2, width // scale + 2)).astype(np.float32)
        acc += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    acc = (acc - acc.mean()) / acc.std()
    grey = np.clip(128 + 35 * acc, 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


def geonav(*args: object, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """The `geonav` command as a user runs it, in a fresh interpreter."""
    return subprocess.run(
        [sys.executable, "-m", "replay.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        check=False,
    )


def sigint_default() -> None:
    """`preexec_fn` for a child a test will stop with SIGINT: the signal's default action.

    A job started in the background by a non-interactive shell inherits SIGINT ignored,
    and Python then installs no Ctrl-C handler; the test means the operator's Ctrl-C.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def one_line_exit_2(res: subprocess.CompletedProcess[str], *words: str) -> str:
    """Assert a user error: exit 2, one `geonav: error:` line naming `words`, no traceback."""
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].startswith("geonav: error: "), lines[0]
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]
