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
from geonav.evaluate import chi2_band_95
from geonav.imaging.camera import NadirCamera
from geonav.localize.calibration_store import cross_date_model
from geonav.localize.cross_date_model import fit_null_margin
from geonav.refmap.store import ReferenceMap
from replay.runs.cross_date import evaluate_pairs, report_markdown
from replay.runs.cross_date_fit import leave_one_out_scales, true_map_scores, wrong_map_scores
from replay.runs.cross_date_nav import nav_row, pooled_navigation, start_offsets_m
from replay.runs.image_pairs import find_pairs, local_ortho, pair_path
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


def test_sztaki_places_at_300_m_fly_east_and_a_small_tile_is_refused(tmp_path: Path) -> None:
    # SZTAKI's layout: PLACE/im1.png (older, A) and im2.png; 952 x 640 px at 1.5 m/px.
    rng = np.random.default_rng(0)
    for place in ("Szada_2", "Tiszadob_3"):
        (tmp_path / "sz" / place).mkdir(parents=True)
        for name in ("im1.png", "im2.png"):
            img = rng.integers(0, 255, (640, 952), dtype=np.uint8)
            cv2.imwrite(str(tmp_path / "sz" / place / name), img)
    pairs = find_pairs(tmp_path / "sz")
    assert [(p.name, p.a.name, p.b.name) for p in pairs] == [
        ("Szada_2", "im1.png", "im2.png"),
        ("Tiszadob_3", "im1.png", "im2.png"),
    ]
    _, size_m = local_ortho(pairs[0].a, tmp_path / "o" / "A.png", 1.5)
    assert size_m == pytest.approx((1428.0, 960.0))
    # At 300 m the 320 x 160 px, 90 deg view covers 600 m across by 300 m along the path:
    # east along the long axis (1112 m) beats north (644 m); +-10 m of grid fits across.
    footprint = NadirCamera().footprint_m(300.0)
    assert footprint == pytest.approx((600.0, 300.0))
    assert np.allclose(pair_path(size_m, footprint, 10.0), [[158, 480], [1270, 480]])
    # A LEVIR-CD tile (128 m) cannot hold that view: refused, naming the file.
    _pair(tmp_path / "levir", "tile", 1)
    with pytest.raises(InputError, match=r"tile\.png: an image of 100 x 80 m is too small"):
        evaluate_pairs(tmp_path / "levir", tmp_path / "out", encoders=("pca",), altitude_m=300.0)
    for kw, needle in (
        ({"altitude_m": -1.0}, "--altitude"),
        ({"spacing_m": 0.0}, "--spacing"),
        ({"navigate": ("none", "wrong map")}, "--nav"),
    ):
        with pytest.raises(InputError, match=needle):
            evaluate_pairs(tmp_path / "levir", tmp_path / "out", **kw)
    assert [p.name for p in find_pairs(tmp_path / "sz", ("Tiszadob_3",))] == ["Tiszadob_3"]
    with pytest.raises(InputError, match=r"sz: no pairs named Szada_9$"):
        evaluate_pairs(tmp_path / "sz", tmp_path / "out", place_names=("Szada_2", "Szada_9"))


def _metrics(frames: int, with_pose: int, rmse: float, nees: float, **extra: object) -> dict:
    return {
        "frames": frames,
        "frames_with_pose": with_pose,
        "fixes_used": with_pose // 2,
        "rmse_horizontal_m": rmse,
        "rmse_yaw_deg": 0.5,
        "nees_mean": nees,
        "nees_band_95": [1.9, 2.1],
        **extra,
    }


def test_navigations_pool_over_places_weighted_by_frames_with_a_pose() -> None:
    new = {"status_frames": {"tracking": 80, "searching": 20, "lost": 0}}
    rows = [
        nav_row(
            _metrics(100, 80, 3.0, 1.0, nees_n_effective=8.0, coverage_3sigma=0.75, **new)
            | {"fixes_used_over_5sigma": 2, "status_time_s": {"searching": 2.0}},
            cov_scale=2.0,
            localizer_rmse_m=4.0,
        ),
        nav_row(
            _metrics(300, 240, 1.0, 5.0, nees_n_effective=24.0, coverage_3sigma=1.0)
            | {"fixes_used_over_5sigma": 1, "status_frames": {"lost": 60}},
            cov_scale=0.5,
            localizer_rmse_m=0.5,
        ),
    ]
    assert rows[0]["fused_le_localizer"] is True and rows[1]["fused_le_localizer"] is False
    # A metrics.json without the integrity keys (or without any pose) still reads.
    bare = nav_row({"frames": 50, "frames_with_pose": 0, "fixes_used": 0}, None)
    assert bare["coverage_3sigma"] is None and bare["fused_le_localizer"] is None
    assert math.isnan(bare["rmse_m"]) and math.isnan(bare["nees_mean"])
    p = pooled_navigation([*rows, bare])
    assert (p["frames"], p["frames_with_pose"], p["fixes_used"]) == (450, 320, 160)
    assert p["rmse_m"] == pytest.approx(math.sqrt((80 * 9 + 240 * 1) / 320))
    assert p["nees_mean"] == pytest.approx((80 * 1 + 240 * 5) / 320)
    assert p["nees_band95"] == pytest.approx(list(chi2_band_95(2, 320)))
    # Effective size: 320^2 / (80^2 / 8 + 240^2 / 24) = 32 (each place worth a tenth).
    assert p["nees_n_effective"] == pytest.approx(320**2 / (800 + 2400))
    assert p["nees_band95_effective"] == pytest.approx(list(chi2_band_95(2, 32.0)))
    assert p["coverage_3sigma"] == pytest.approx((80 * 0.75 + 240 * 1.0) / 320)
    assert p["fixes_used_over_5sigma"] == 3
    assert (p["frames_searching"], p["frames_lost"]) == (20, 60)
    assert (p["time_searching_s"], p["time_lost_s"]) == (2.0, 0)
    assert (p["places_compared"], p["places_fused_le_localizer"]) == (2, 1)
    # None of the places has the integrity keys: None, not 0.
    old = pooled_navigation([nav_row(_metrics(10, 10, 1.0, 2.0), 1.0)])
    assert old["coverage_3sigma"] is None and old["frames_lost"] is None
    assert old["nees_band95_effective"] is None
    # The claimed starts' displacements: seeded, about 10 m per axis.
    d = np.array(start_offsets_m(0, 400))
    assert start_offsets_m(0, 3) == start_offsets_m(0, 3) != start_offsets_m(1, 3)
    assert np.std(d, axis=0) == pytest.approx([10, 10], rel=0.1)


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
    # Each place's cross-date scale is the other's raw NEES over 2, stored with its map,
    # with the correlation of the other's fix errors along its flight.
    for name, other in (("north", "south"), ("south", "north")):
        scale = rows[other]["nees_raw"] / 2
        assert rows[name]["cross_date_cov_scale"] == pytest.approx(scale)
        manifest = json.loads((out / name / "map_pca" / "manifest.json").read_text())
        assert manifest["calibration"]["cross_date"]["cov_scale"] == pytest.approx(scale)
        assert manifest["calibration"]["cross_date"]["places"] == [other]
        model = cross_date_model(out / name / "map_pca")
        assert model.cov_scale == pytest.approx(scale) and model.correlated
        assert model.coloured_fraction == rows[name]["cross_date_coloured_fraction"]
    # `geonav nav --calibration cross-date` on a map without one: a one-line error.
    (out / "bare").mkdir()
    (out / "bare" / "manifest.json").write_text("{}")
    with pytest.raises(InputError, match="cross-date"):
        cross_date_model(out / "bare")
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
        assert nav_b["coloured_fraction"] == rows[name]["cross_date_coloured_fraction"]
        assert nav_a["frames_with_pose"] == nav_a["frames"] and nav_a["rmse_m"] < 0.5
        assert nav_b["rmse_m"] < 1.0
        assert (out / name / "nav_pca_B" / "trajectory.tum").is_file()
        # On the frames where the localizer alone has a fix (here every frame has a pose):
        # its RMSE there is its run's own.
        assert nav_b["frames_at_fixes"] == rows[name]["accepted"]
        assert nav_b["localizer_rmse_at_fixes_m"] == pytest.approx(rows[name]["rmse_m"])
        assert nav_b["rmse_at_fixes_m"] == pytest.approx(nav_b["rmse_m"], rel=0.2)
        assert nav_b["fused_le_localizer_at_fixes"] == (
            nav_b["rmse_at_fixes_m"] <= nav_b["localizer_rmse_at_fixes_m"]
        )
    pooled_b = res["overall"]["pca"]["nav_cross_date"]
    assert pooled_b["frames"] == 2 * rows["north"]["frames"]
    assert pooled_b["localizer_rmse_at_fixes_m"] == pytest.approx(pooled["rmse_m"])
    assert "Navigation online" in md
    # Given a start +-10 m (drawn so far off the truth), the same flight over B: as good.
    for name, offset in zip(("north", "south"), start_offsets_m(0, 2), strict=True):
        nav_s = res["places"][name]["pca"]["nav_cross_date_start"]
        assert nav_s["start_offset_m"] == pytest.approx(offset) and nav_s["start_sigma_m"] == 10
        assert nav_s["frames_with_pose"] == nav_s["frames"] and nav_s["rmse_m"] < 1.0
        assert nav_s["localizer_rmse_m"] == rows[name]["rmse_m"]
        assert nav_s["fused_le_localizer"] == (nav_s["rmse_m"] <= rows[name]["rmse_m"])
    pooled_s = res["overall"]["pca"]["nav_cross_date_start"]
    assert pooled_s["frames"] == 2 * rows["north"]["frames"] and pooled_s["places_compared"] == 2
    assert pooled_s["nees_band95"] == pytest.approx(
        list(chi2_band_95(2, pooled_s["frames_with_pose"]))
    )
    assert "| **all** | pca | B, start +-10 m |" in md and "| north | pca | A (same date) |" in md
    # A path shorter than a footprint has no null (nothing far enough to show other
    # ground): no score, so no null margin is fitted and the localizer's default stays.
    other = wrong_map_scores(out / "north" / "map_pca", out / "south" / "flight_B")
    assert len(other) == rows["north"]["frames"] and np.all(np.isnan(other))
    assert math.isnan(fit_null_margin([other]))
    own = true_map_scores(out / "north" / "map_pca", out / "north" / "localize_pca_B")
    assert len(own) == rows["north"]["frames"] and np.all(np.isnan(own))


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
