"""Trajectories as TUM text files, what evo and the TUM RGB-D tools read.

One pose per line: ``timestamp tx ty tz qx qy qz qw`` (seconds; metres; a unit
quaternion, x y z w). The time base is the flight log's own clock: the
timestamp is its ``t_ns`` written exactly as seconds (``t_ns / 1e9`` with all
nine decimals). Positions are ``world_t_body`` in the flight's world frame
(ENU metres) and the quaternion is ``world_R_body``. Comment lines start with
``#`` and say so.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.files import atomic_file

logger = logging.getLogger(__name__)

TIME_BASE = "seconds on the flight log's clock (t_ns / 1e9, exact)"


def _seconds(t_ns: int) -> str:
    sign = "-" if t_ns < 0 else ""
    t = abs(t_ns)
    return f"{sign}{t // 1_000_000_000}.{t % 1_000_000_000:09d}"


def write_tum(
    path: Path | str,
    t_ns: npt.ArrayLike,
    world_t_body: npt.ArrayLike,
    world_quat_wxyz_body: npt.ArrayLike,
    comment: str = "",
) -> Path:
    """Write a trajectory in TUM format, atomically.

    Args:
        path: Output file.
        t_ns: (N,) times [ns].
        world_t_body: (N, 3) positions in the world frame [m].
        world_quat_wxyz_body: (N, 4) orientations, w first (reordered to TUM's x y z w here).
        comment: A line of text for the header (what the trajectory is).

    Returns:
        The path written.
    """
    t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
    p = np.asarray(world_t_body, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(world_quat_wxyz_body, dtype=np.float64).reshape(-1, 4)
    if not (len(t) == len(p) == len(q)):
        raise ValueError(f"lengths differ: {len(t)} times, {len(p)} positions, {len(q)} quats")
    q_xyzw = q[:, [1, 2, 3, 0]]  # TUM stores x y z w
    lines = [
        f"# {comment}\n" if comment else "",
        f"# time: {TIME_BASE}; position: world ENU [m]; quaternion: world_R_body\n",
        "# timestamp tx ty tz qx qy qz qw\n",
    ]
    lines += [
        f"{_seconds(ti)} " + " ".join(repr(v) for v in (*pi, *qi)) + "\n"
        for ti, pi, qi in zip(t.tolist(), p.tolist(), q_xyzw.tolist(), strict=True)
    ]
    with atomic_file(path) as tmp:
        tmp.write_text("".join(lines))
    return Path(path)


def read_tum(
    path: Path | str,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Read a TUM file.

    Returns:
        t_ns (N,), world_t_body (N, 3), world_quat_wxyz_body (N, 4).

    Raises:
        InputError: A line that is not 8 numbers.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such TUM trajectory file")
    ts: list[int] = []
    rows: list[list[float]] = []
    for no, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cells = line.split()
        if len(cells) != 8:
            raise InputError(
                f"{path}:{no}: TUM lines have 8 entries "
                f"(timestamp tx ty tz qx qy qz qw), got {len(cells)}"
            )
        try:
            whole, _, frac = cells[0].partition(".")
            ts.append(
                int(whole) * 1_000_000_000
                + int((frac + "000000000")[:9]) * (-1 if whole.startswith("-") else 1)
            )
            rows.append([float(c) for c in cells[1:]])
        except ValueError:
            raise InputError(f"{path}:{no}: expected numbers, got {line!r}") from None
    v = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    return np.asarray(ts, np.int64), v[:, :3], v[:, [6, 3, 4, 5]]
