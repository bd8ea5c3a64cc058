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
from geonav.localize.calibration import cross_date_cov_scale
from geonav.refmap.store import ReferenceMap
from replay.runs.cross_date import (
    coregister,
    evaluate_pairs,
    find_pairs,
    leave_one_out_scales,
    pair_path,
    report_markdown,
)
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


def test_pairs_are_found_and_bad_folders_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="A/ and B/"):
        find_pairs(tmp_path)
    _pair(tmp_path, "p1", 1)
    (tmp_path / "A" / "p2.png").write_bytes((tmp_path / "A" / "p1.png").read_bytes())
    with pytest.raises(InputError, match=r"p2\.png"):
        find_pairs(tmp_path)
    (tmp_path / "A" / "p2.png").unlink()
    (pair,) = find_pairs(tmp_path)
    assert pair.name == "p1" and pair.b == tmp_path / "B" / "p1.png"
    # LEVIR-CD's 128 m tiles get the path of BASELINES.md under a 80 x 40 m footprint.
    assert np.allclose(pair_path((128.0, 128.0), (80.0, 40.0)), [[64, 28], [64, 100]])
    with pytest.raises(InputError, match="too small"):
        pair_path((60.0, 128.0), (80.0, 40.0))


def test_a_shift_moves_the_world_file_and_a_bad_one_is_refused(tmp_path: Path) -> None:
    from replay.runs.cross_date import _local_ortho

    _pair(tmp_path, "p", 1)
    src = tmp_path / "B" / "p.png"
    # Its own world file (0.25 m pixels, top-left pixel centre at 1000, 2000), shifted by
    # (+4, -2) px: the copy's pixel (c + 4, r - 2) lies where the original's (c, r) does.
    src.with_suffix(".pgw").write_text("0.25\n0\n0\n-0.25\n1000.0\n2000.0\n")
    dst, size_m = _local_ortho(src, tmp_path / "o" / "B.png", 0.5, (4.0, -2.0))
    vals = [float(v) for v in dst.with_suffix(".pgw").read_text().split()]
    assert size_m == pytest.approx((200 * 0.25, 160 * 0.25))
    c, r = 10.0, 20.0
    x_orig, y_orig = 1000.0 + 0.25 * c, 2000.0 - 0.25 * r
    assert vals[4] + vals[0] * (c + 4) == pytest.approx(x_orig)
    assert vals[5] + vals[3] * (r - 2) == pytest.approx(y_orig)
    src.with_suffix(".pgw").write_text("0.25\n0\n")
    with pytest.raises(InputError, match=r"p\.pgw: expected a world file of six numbers"):
        _local_ortho(src, tmp_path / "o2" / "B.png", 0.5)


def test_leave_one_out_scale_by_hand() -> None:
    # Places with NEES 4, 8, 2 (raw) on 10, 30, 60 fixes: for the first, the others pool to
    # (30 * 8 + 60 * 2) / 90 = 4, so its scale is 2 (NEES 2 after scaling); and so on.
    s = leave_one_out_scales([4.0, 8.0, 2.0], [10, 30, 60])
    assert s == pytest.approx([2.0, (40 + 120) / 70 / 2, (40 + 240) / 40 / 2])
    assert math.isnan(leave_one_out_scales([3.0], [5])[0])


def test_coregister_finds_a_sub_pixel_shift_and_its_sign() -> None:
    a = textured(200, 240, seed=3)[..., 0]
    # B shows A's content 2.4 px to the right and 1.3 px up, under other light and noise.
    m = np.float32([[1, 0, 2.4], [0, 1, -1.3]])
    b = cv2.warpAffine(a, m, (240, 200), borderMode=cv2.BORDER_REFLECT)
    b = np.clip(30 + 0.7 * b + np.random.default_rng(0).normal(0, 4, b.shape), 0, 255)
    dx, dy, response = coregister(a, b.astype(np.uint8))
    assert (dx, dy) == pytest.approx((2.4, -1.3), abs=0.15) and response > 0.3  # 0.11 px off
    assert coregister(a, a)[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
    with pytest.raises(ValueError, match="one size"):
        coregister(a, a[:100])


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
