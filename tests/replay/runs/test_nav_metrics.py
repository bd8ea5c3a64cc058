"""metrics.json of a nav run: statuses, 3-sigma coverage, used fixes over 5 sigma, faults."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.nav.nav_frame import COASTING, LOST, SEARCHING, STATUSES, TRACKING, NavFrame
from geonav.records import GroundTruth
from replay.runs.faults import Faults
from replay.runs.nav_metrics import COVERAGE_EXPECTED, nav_run_metrics
from replay.runs.report import nav_report_markdown

S = 1_000_000_000
"""One second [ns]."""


def _truth() -> GroundTruth:
    """Flying east at 1 m/s along y = 0 from t = 0 to 10 s, level."""
    t = np.arange(0, 10 * S + 1, S // 100, dtype=np.int64)
    n = len(t)
    pos = np.column_stack([t * 1e-9, np.zeros(n), np.full(n, 40.0)])
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    vel = np.tile([1.0, 0.0, 0.0], (n, 1))
    return GroundTruth(t, pos, q, vel, np.zeros((n, 3)), np.zeros((n, 3)))


def _fix(t_ns: int, xy: tuple[float, float], status: FixStatus = FixStatus.OK) -> LocalizerFix:
    return LocalizerFix(
        t_ns=t_ns,
        status=status,
        world_xy=np.array(xy),
        yaw_rad=0.0,
        cov_xy_m2=np.eye(2),  # the graph uses it times cov_scale (4 below): sigma 2 m
        std_yaw_rad=0.01,
        cov_along_cross_m2=np.eye(2),
        window=(0, 10),
        station_m=t_ns * 1e-9,
    )


# Frame times [s] (one gap of 0.2 s), statuses, and the fused error (east, north) [m] of
# the frames with a pose, under the covariance diag(1, 4) m^2 (sigma 1 m east, 2 m north).
TIMES_S = (1.0, 1.1, 1.2, 1.3, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0)
STATUS = (SEARCHING, SEARCHING, TRACKING, TRACKING, TRACKING, SEARCHING, COASTING, COASTING,
          LOST, TRACKING)  # fmt: skip
ERROR_M: tuple[tuple[float, float] | None, ...] = (
    None, None,
    (2.0, 0.0),  # 2 sigma: inside the 3-sigma ellipse
    (0.0, 8.0),  # 4 sigma: outside
    (3.0, 0.0),  # on the ellipse (d^2 = 9): inside
    None,  # searching again, after the start-up, without a pose
    (0.0, 0.0), (0.5, 1.0), (0.0, -2.0), (0.0, 0.0),
)  # fmt: skip
COV_SCALE = 4.0


def _frames() -> list[NavFrame]:
    out = []
    for k, (t_s, status, err) in enumerate(zip(TIMES_S, STATUS, ERROR_M, strict=True)):
        t = round(t_s * S)
        f = NavFrame(frame_index=k, t_ns=t, status=status)
        if err is not None:
            T = np.eye(4)
            T[:3, 3] = [t_s + err[0], err[1], 40.0]
            f.world_T_body, f.cov_enu_m2 = T, np.diag([1.0, 4.0, 0.25])
            f.yaw_sigma_rad = 0.01
        out.append(f)
    # Used fixes: 4.5 sigma (not over 5 sigma with the graph's covariance, over 9 sigma
    # without the scale), 5.5 sigma (over), and on the truth.
    for k, dx in ((2, 9.0), (3, 11.0), (4, 0.0)):
        out[k].fix, out[k].fix_used = _fix(out[k].t_ns, (TIMES_S[k] + dx, 0.0)), True
    # Far off but not used (gated out), and not accepted: neither counts.
    out[6].fix, out[6].fix_check = _fix(out[6].t_ns, (TIMES_S[6] + 50.0, 0.0)), "gate"
    out[7].fix = _fix(out[7].t_ns, (TIMES_S[7] + 50.0, 0.0), FixStatus.LOW_PEAK)
    out[3].fault = out[6].fault = "biased_fix"  # one of them used
    return out


def test_status_counts_and_times_add_up_to_the_frame_span() -> None:
    m = nav_run_metrics(_frames(), _truth(), COV_SCALE, Faults(), "online")
    assert list(m["status_frames"]) == list(STATUSES)
    assert m["status_frames"] == {TRACKING: 4, COASTING: 2, SEARCHING: 3, LOST: 1}
    # Each frame lasts until the next; the last one the median interval (0.1 s).
    want = {TRACKING: 0.1 + 0.2 + 0.1 + 0.1, COASTING: 0.2, SEARCHING: 0.3, LOST: 0.1}
    assert m["status_time_s"] == pytest.approx(want)
    assert sum(m["status_time_s"].values()) == pytest.approx(TIMES_S[-1] - TIMES_S[0] + 0.1)
    assert m["frames_searching_after_start"] == 1


def test_statuses_of_no_frames_and_of_one_frame_are_zero_or_zero_long() -> None:
    gt = _truth()
    empty = nav_run_metrics([], gt, 1.0, Faults(), "online")
    assert empty["status_frames"] == dict.fromkeys(STATUSES, 0)
    assert empty["status_time_s"] == dict.fromkeys(STATUSES, 0.0)
    assert math.isnan(empty["coverage_3sigma"]) and empty["fixes_used_over_5sigma"] == 0
    one = nav_run_metrics([NavFrame(0, S, status=LOST)], gt, 1.0, Faults(), "online")
    assert one["status_frames"][LOST] == 1 and one["status_time_s"][LOST] == 0.0


def test_coverage_counts_the_fused_errors_inside_their_3_sigma_ellipse() -> None:
    m = nav_run_metrics(_frames(), _truth(), COV_SCALE, Faults(), "online")
    # 7 frames with a pose; only the 4-sigma one (0, 8 m against sigma 2 m) is outside.
    assert m["coverage_3sigma"] == pytest.approx(6 / 7)
    assert m["coverage_3sigma_expected"] == pytest.approx(1 - math.exp(-4.5))
    assert COVERAGE_EXPECTED == pytest.approx(0.98889, abs=1e-5)


def test_used_fixes_over_5_sigma_under_the_graphs_covariance() -> None:
    frames = _frames()
    assert (
        nav_run_metrics(frames, _truth(), COV_SCALE, Faults(), "online")["fixes_used_over_5sigma"]
        == 1
    )  # 5.5 sigma; 4.5 sigma is not, the unused 25 sigma does not count
    assert nav_run_metrics(frames, _truth(), 1.0, Faults(), "online")[
        "fixes_used_over_5sigma"
    ] == 2  # unscaled, 9 m is 9 sigma  # fmt: skip


def test_biased_fixes_injected_and_used_are_counted() -> None:
    m = nav_run_metrics(_frames(), _truth(), COV_SCALE, Faults(biased_every_s=10.0), "online")
    assert m["biased_fixes_injected"] == 2 and m["biased_fixes_used"] == 1
    b = m["faults"]["biased_fixes"]
    assert (b["injected"], b["localizer_ok"], b["used"]) == (2, 2, 1)
    assert b["max_error_m"] == pytest.approx(8.0)  # the worst fused error in them
    plain = [NavFrame(0, S, status=TRACKING)]
    m0 = nav_run_metrics(plain, _truth(), 1.0, Faults(), "online")
    assert (m0["biased_fixes_injected"], m0["biased_fixes_used"]) == (0, 0)
    assert "biased_fixes" not in m0["faults"]


def test_a_blackout_reports_the_nees_and_coverage_of_its_dark_frames() -> None:
    frames = _frames()
    for f in frames[2:5]:  # errors of 2 and 4 sigma, and one on the 3-sigma ellipse
        f.image = "blackout"
    b = nav_run_metrics(frames, _truth(), COV_SCALE, Faults(), "online")["faults"]["blackout"]
    assert b["frames"] == 3 and b["max_error_m"] == pytest.approx(8.0)
    assert b["nees_mean"] == pytest.approx((4.0 + 16.0 + 9.0) / 3)
    assert b["coverage_3sigma"] == pytest.approx(2 / 3)


def test_report_says_how_the_time_was_spent_and_how_consistent_it_was() -> None:
    m = nav_run_metrics(_frames(), _truth(), COV_SCALE, Faults(), "online")
    text = nav_report_markdown([("run", m)])
    assert (
        "The navigator tracked for 0.5 s (45%), coasted for 0.2 s, searched for 0.3 s "
        "(1 frame of it after the start-up), and was lost for 0.1 s." in text
    )
    assert "1 of the 3 used fixes was more than 5 sigma from the truth." in text
    assert "85.7% of the fused positions were inside their 3-sigma ellipse" in text
    assert "(a consistent estimator: 98.9%)" in text
    assert "GTSAM failed" not in text
    recs = [{"action": "prior on x4"}, {"action": "restarted from x9"}]
    failed = nav_report_markdown([("run", {**m, "recoveries": recs})])
    assert "GTSAM failed 2 times (1 restart of the smoother;" in failed
    # A metrics.json from before the statuses still renders, without the paragraph.
    old = {
        k: v for k, v in m.items() if not k.startswith(("status_", "coverage_", "fixes_used_over"))
    }
    assert "The navigator tracked" not in nav_report_markdown([("old", old)])
