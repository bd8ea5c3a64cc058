"""`geonav eval --pairs`: maps from one date, flights from another, per place and pooled."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from geonav.errors import InputError
from geonav.localize.calibration_store import cross_date_cov_scale
from geonav.refmap.store import ReferenceMap
from replay.runs.cross_date import evaluate_pairs, leave_one_out_scales, report_markdown
from tests.conftest import textured


def _pair(root: Path, name: str, seed: int, shift_px: tuple[int, int] = (0, 0)) -> None:
    """A 100 x 80 m place (0.5 m pixels) and its 'later' image: lower contrast, blurred,
    with a new 'building' on it, and its content moved by `shift_px` (columns, rows)."""
    a = textured(160, 200, seed=seed)[..., 0]
    b = cv2.GaussianBlur((40 + 0.6 * a).astype(np.uint8), (0, 0), 1.5)
    b = np.roll(b, (shift_px[1], shift_px[0]), axis=(0, 1))
    b[20:50, 30:70] = 200
    for side, img in (("A", a), ("B", b)):
        (root / side).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / side / f"{name}.png"), img)


def test_leave_one_out_scale_by_hand() -> None:
    # Places with NEES 4, 8, 2 (raw) on 10, 30, 60 fixes: for the first, the others pool to
    # (30 * 8 + 60 * 2) / 90 = 4, so its scale is 2 (NEES 2 after scaling); and so on.
    s = leave_one_out_scales([4.0, 8.0, 2.0], [10, 30, 60])
    assert s == pytest.approx([2.0, (40 + 120) / 70 / 2, (40 + 240) / 40 / 2])
    assert math.isnan(leave_one_out_scales([3.0], [5])[0])


def test_cross_date_eval_end_to_end(tmp_path: Path) -> None:
    pairs = tmp_path / "pairs"
    _pair(pairs, "north", 1)
    _pair(pairs, "south", 2, shift_px=(4, -2))  # B misregistered by 2 m east, 1 m north
    out = tmp_path / "out"
    res = evaluate_pairs(
        pairs, out, encoders=("pca",), calibration_views=0, input_norm="grad", code_dim=48
    )
    saved = json.loads((out / "cross_date.json").read_text())
    assert (
        saved["overall"]["pca"]["cross_date"]["frames"]
        == res["overall"]["pca"]["cross_date"]["frames"]
    )
    rows = {}
    for name in ("north", "south"):
        place = res["places"][name]["pca"]
        same, cross = place["same_date"], place["cross_date"]
        assert same["frames"] == cross["frames"] > 100
        # The same date: PCA on edges is good; co-registered, the other date is too here
        # (measured 0.10 and 0.09 m the same date, 0.14 and 0.09 m across).
        assert same["success_rate"] > 0.9 and same["rmse_m"] < 0.5
        assert cross["success_rate"] > 0.9 and cross["rmse_m"] < 0.5
        rows[name] = cross
        # The ends of the flight stay a window inside the path: nothing rejected there.
        st = json.loads((out / name / "localize_pca_A" / "metrics.json").read_text())
        assert "rejected_edge" not in st["status_counts"]
    # South's B ships 4 px right and 2 px up of A (2.24 m): found, and taken out of its truth.
    assert res["places"]["south"]["coregistration_px"] == pytest.approx([4, -2], abs=0.3)
    assert res["places"]["south"]["coregistration_m"] == pytest.approx(math.hypot(2, 1), abs=0.2)
    assert res["places"]["north"]["coregistration_m"] < 0.15
    shipped = res["places"]["south"]["pca"]["cross_date_as_shipped"]
    assert shipped["rmse_m"] > rows["south"]["rmse_m"] + 1.5 and rows["south"]["rmse_m"] < 1.0
    north_shipped = res["places"]["north"]["pca"]["cross_date_as_shipped"]["rmse_m"]
    assert north_shipped == pytest.approx(rows["north"]["rmse_m"], abs=0.1)
    # Each place's cross-date scale is the other's raw NEES over 2, stored with its map.
    for name, other in (("north", "south"), ("south", "north")):
        scale = rows[other]["nees_raw"] / 2
        assert rows[name]["cross_date_cov_scale"] == pytest.approx(scale)
        manifest = json.loads((out / name / "map_pca" / "manifest.json").read_text())
        assert manifest["calibration"]["cross_date"]["cov_scale"] == pytest.approx(scale)
        assert manifest["calibration"]["cross_date"]["places"] == [other]
        assert cross_date_cov_scale(out / name / "map_pca") == pytest.approx(scale)
    # `geonav nav --calibration cross-date` on a map without one: a one-line error.
    (out / "bare").mkdir()
    (out / "bare" / "manifest.json").write_text("{}")
    with pytest.raises(InputError, match="cross-date"):
        cross_date_cov_scale(out / "bare")
    m = ReferenceMap.open(out / "north" / "map_pca")
    try:
        assert m.codes([0]).shape == (1, 48) and m.manifest["encoder"]["input_norm"] == "grad"
    finally:
        m.close()
    pooled = res["overall"]["pca"]["cross_date"]
    n = rows["north"]["accepted"] + rows["south"]["accepted"]
    rmse = math.sqrt(sum(r["accepted"] * r["rmse_m"] ** 2 for r in rows.values()) / n)
    assert pooled["accepted"] == n and pooled["rmse_m"] == pytest.approx(rmse)
    md = (out / "report.md").read_text()
    assert md == report_markdown(res) and "| north | pca |" in md and "| **all** | pca |" in md
    # The navigator flew both: a pose for every frame, under the cross-date scale across dates.
    for name in ("north", "south"):
        place = res["places"][name]["pca"]
        nav_b, nav_a = place["nav_cross_date"], place["nav_same_date"]
        assert nav_b["frames_with_pose"] == nav_b["frames"] == rows[name]["frames"]
        assert nav_b["cov_scale"] == pytest.approx(rows[name]["cross_date_cov_scale"])
        assert nav_a["frames_with_pose"] == nav_a["frames"] and nav_a["rmse_m"] < 0.5
        assert nav_b["rmse_m"] < 1.0
        assert (out / name / "nav_pca_B" / "trajectory.tum").is_file()
    assert res["overall"]["pca"]["nav_cross_date"]["frames"] == 2 * rows["north"]["frames"]
    assert "Navigation online" in md


def test_cli_eval_pairs_bad_input(tmp_path: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "replay.cli", "eval", *args],
            capture_output=True,
            text=True,
            check=False,
        )

    for args, needle in (
        (["--pairs", str(tmp_path / "nope"), "--out", str(tmp_path / "o")], "nope"),
        (["--pairs", str(tmp_path)], "--out"),
        ([], "RUN"),
    ):
        r = run(*args)
        assert r.returncode == 2 and needle in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
