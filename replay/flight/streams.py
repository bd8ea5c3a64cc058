"""The CSV streams of a flight folder: checked line by line, then re-read in chunks.

`scan_csv` checks a ``#timestamp, values...`` stream (EuRoC's ``data.csv``) without keeping
its samples, only their timestamps and line numbers (`CsvScan`): out-of-order or duplicate
timestamps, gaps longer than a bound (`ValidationLimits`), NaN/inf and malformed rows. Each
problem is a one-line `FlightLogError` naming the file and line; in tolerant mode the row is
marked bad instead and counted in a `ValidationReport`. `iter_rows` re-reads the good rows
of a scanned stream, a chunk at a time. `png_size` reads an image's size from its header.
"""

from __future__ import annotations

import logging
import math
import struct
from array import array
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from replay.flight.format import FlightLogError

logger = logging.getLogger(__name__)

I64Array = npt.NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class ValidationLimits:
    """Bounds the validation enforces."""

    max_imu_gap_s: float = 0.1
    """Longest allowed gap between IMU samples [s]."""
    max_altitude_gap_s: float = 2.0
    """Longest allowed gap between altitude samples [s]."""
    imu_rate_tolerance: float = 0.2
    """Largest relative difference of the measured from the declared IMU rate."""


@dataclass
class ValidationReport:
    """What tolerant opening marked bad, per stream and reason."""

    bad: dict[str, Counter[str]] = field(default_factory=dict)

    def add(self, stream: str, reason: str) -> None:
        """Count one bad row or frame."""
        self.bad.setdefault(stream, Counter())[reason] += 1

    @property
    def total_bad(self) -> int:
        """All bad rows and frames."""
        return sum(sum(c.values()) for c in self.bad.values())

    def __str__(self) -> str:
        if not self.bad:
            return "no bad rows or frames"
        parts = [
            f"{stream}: " + ", ".join(f"{n} {why}" for why, n in c.items())
            for stream, c in self.bad.items()
        ]
        return f"{self.total_bad} bad rows/frames marked and skipped ({'; '.join(parts)})"


@dataclass
class CsvScan:
    """One CSV stream, scanned: the good rows' timestamps and line numbers."""

    path: Path
    t_ns: I64Array
    line_no: npt.NDArray[np.int64]
    extra: list[str] = field(default_factory=list)  # the filename column of cam0
    bad_lines: set[int] = field(default_factory=set)  # data lines marked bad (tolerant)


class _Problem(Exception):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def _is_data(no: int, line: str) -> bool:
    """A data row: not blank, not a # comment, not a first-line header without '#'."""
    return bool(line) and not line.startswith("#") and not (no == 1 and not line[0].isdigit())


def scan_csv(
    path: Path,
    n_values: int,
    stream: str,
    report: ValidationReport | None,
    max_gap_s: float | None,
    text_column: bool = False,
) -> CsvScan:
    """Check a `#timestamp, values...` CSV line by line; raise or mark bad (tolerant).

    Only timestamps are kept (compact arrays), so a long log scans in little memory.
    """
    if not path.is_file():
        raise FlightLogError(f"{path}: missing")
    ts, lines = array("q"), array("q")
    extra: list[str] = []
    bad_lines: set[int] = set()
    prev: int | None = None
    max_gap_ns = None if max_gap_s is None else int(max_gap_s * 1e9)
    with path.open(newline="") as f:
        for no, raw in enumerate(f, start=1):
            line = raw.strip()
            if not _is_data(no, line):
                continue
            cells = [c.strip() for c in line.split(",")]
            try:
                t = _parse_row(cells, n_values, text_column)
                if prev is not None and t == prev:
                    raise _Problem("duplicate timestamp", f"duplicate timestamp {t}")
                if prev is not None and t < prev:
                    raise _Problem(
                        "timestamp out of order", f"timestamp {t} is before the previous one {prev}"
                    )
                if prev is not None and max_gap_ns is not None and t - prev > max_gap_ns:
                    gap = (t - prev) / 1e9
                    if report is None:
                        raise _Problem(
                            "gap",
                            f"gap of {gap:.3f} s before timestamp {t} is longer than {max_gap_s} s",
                        )
                    report.add(stream, "gaps")  # tolerated: the row itself is fine
            except _Problem as p:
                if report is None:
                    raise FlightLogError(f"{path}:{no}: {p}") from None
                report.add(stream, p.reason)
                bad_lines.add(no)
                continue
            ts.append(t)
            lines.append(no)
            if text_column:
                extra.append(cells[1])
            prev = t
    return CsvScan(
        path,
        np.frombuffer(ts, dtype=np.int64).copy() if ts else np.zeros(0, np.int64),
        np.frombuffer(lines, dtype=np.int64).copy() if lines else np.zeros(0, np.int64),
        extra,
        bad_lines,
    )


def _parse_row(cells: list[str], n_values: int, text_column: bool) -> int:
    if len(cells) != n_values + 1:
        raise _Problem("malformed row", f"expected {n_values + 1} columns, got {len(cells)}")
    try:
        t = int(cells[0])
    except ValueError:
        raise _Problem(
            "malformed row", f"expected an integer timestamp in ns, got {cells[0]!r}"
        ) from None
    if text_column:
        return t
    for c in cells[1:]:
        try:
            v = float(c)
        except ValueError:
            raise _Problem("malformed row", f"expected a number, got {c!r}") from None
        if not math.isfinite(v):
            raise _Problem("NaN/inf", f"expected finite numbers, got {c!r}")
    return t


def iter_rows(
    scan: CsvScan, n_values: int, chunk_rows: int
) -> Iterator[tuple[I64Array, npt.NDArray[np.float64]]]:
    """Re-read the good rows of a scanned CSV, `chunk_rows` at a time."""
    bad = scan.bad_lines
    ts: list[int] = []
    vals: list[list[float]] = []
    with scan.path.open(newline="") as f:
        for no, raw in enumerate(f, start=1):
            line = raw.strip()
            if not _is_data(no, line) or no in bad:
                continue
            cells = line.split(",")
            ts.append(int(cells[0]))
            vals.append([float(c) for c in cells[1:]])
            if len(ts) >= chunk_rows:
                yield np.asarray(ts, np.int64), np.asarray(vals, np.float64).reshape(-1, n_values)
                ts, vals = [], []
    if ts:
        yield np.asarray(ts, np.int64), np.asarray(vals, np.float64).reshape(-1, n_values)


def png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG header without decoding; None when it is not a PNG."""
    with path.open("rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)
