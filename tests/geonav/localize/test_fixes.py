"""The fix record: its checks and its JSON round trip."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from geonav.localize.fixes import (
    FixStatus,
    LocalizerFix,
    read_fixes_jsonl,
    write_fixes_jsonl,
)
from geonav.localize.localizer import Localizer
from geonav.refmap.store import ReferenceMap


def _same(a: LocalizerFix, b: LocalizerFix) -> None:
    for name in LocalizerFix.__slots__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert np.array_equal(x, y, equal_nan=True) and x.dtype == y.dtype, name
        elif isinstance(x, float) and math.isnan(x):
            assert math.isnan(y), name
        else:
            assert x == y, name


def test_fix_json_round_trip(refmap: ReferenceMap, tmp_path: Path) -> None:
    fix = Localizer(refmap).localize(refmap.view(40), 5.0, t_ns=123_456_789_000)
    off = Localizer(refmap).localize(refmap.view(40), -40.0, t_ns=5)
    for f in (fix, off):
        line = json.dumps(f.to_json(), allow_nan=False)
        _same(f, LocalizerFix.from_json(json.loads(line)))
    p = write_fixes_jsonl(tmp_path / "frames.jsonl", [fix, off])
    back = list(read_fixes_jsonl(p))
    assert len(back) == 2
    _same(back[0], fix)
    _same(back[1], off)
    d = fix.to_json()
    assert d["status"] == "ok" and d["accepted"] and len(d["top_index"]) == 10
    assert {"cov_xy_m2", "heading_weights", "timings_ms", "window"} <= set(d)
    with pytest.raises(ValueError, match="newer"):
        LocalizerFix.from_json({**d, "version": 99})
    (tmp_path / "bad.jsonl").write_text('{"t_ns": 1}\n')
    with pytest.raises(ValueError, match=r"bad\.jsonl:1"):
        list(read_fixes_jsonl(tmp_path / "bad.jsonl"))


def test_fix_record_checks_its_shapes() -> None:
    kw = {
        "t_ns": 0,
        "status": FixStatus.OK,
        "world_xy": [0.0, 0.0],
        "yaw_rad": 0.0,
        "cov_xy_m2": np.eye(2),
        "std_yaw_rad": 0.1,
        "cov_along_cross_m2": np.eye(2),
        "window": (0, 1),
        "station_m": 0.0,
    }
    LocalizerFix(**kw)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="world_xy"):
        LocalizerFix(**{**kw, "world_xy": [0.0]})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="FixStatus"):
        LocalizerFix(**{**kw, "status": "ok"})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="top_index"):
        LocalizerFix(**{**kw, "top_index": [1, 2], "top_weight": [0.5]})  # type: ignore[arg-type]
