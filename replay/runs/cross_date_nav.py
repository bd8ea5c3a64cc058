"""Across dates, the navigator online: with and without a start pose, and over the wrong map.

Part of `geonav eval --pairs` (`replay.runs.cross_date`). For each place, the kinds of
navigation asked for (`NAV_KINDS`), each under the place's leave-one-out cross-date fix
error model (`replay.runs.cross_date_fit`):

- ``none``: the flight over B (co-registered onto A), no start pose: the navigator searches
  the whole map for its start;
- ``start``: the same flight, with a start pose claimed with `START_SIGMA_M` per axis: the
  truth at the first camera frame displaced by a seeded draw of that sigma per axis;
- ``wrong_map``: a flight along this place's path rendered from the *next* place's B image
  (cyclically), navigated against this place's map, with a start pose as for ``start``:
  every fix it uses is a wrong one, so its figures measure integrity (how long it searches
  or is lost, how many fixes it takes beyond 5 sigma) rather than accuracy.

Whenever one of them runs, the flight over A (the same date, the map's own calibration) is
navigated too. Each navigation's figures come from its ``metrics.json``; the keys of the
navigator's integrity (``status_frames``, ``status_time_s``, ``coverage_3sigma``,
``fixes_used_over_5sigma``) are read when present. `pooled_navigation` pools them over
places, `nav_report_lines` tables them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.evaluate import chi2_band_95
from replay.runs.report import fmt, fmt_band

if TYPE_CHECKING:
    from geonav.localize.cross_date_model import CrossDateModel
    from geonav.nav.navigator_config import StartPose

NAV_KINDS = ("none", "start", "wrong_map")
"""The navigations of the flights across dates that `evaluate_pairs` can run."""


NAV_KEYS = {
    "none": "nav_cross_date",
    "start": "nav_cross_date_start",
    "wrong_map": "nav_wrong_map",
}
"""Each kind's key in a place's (and the overall) results."""


SAME_DATE_KEY = "nav_same_date"
"""The key of the navigation of the flight over A."""


START_SIGMA_M = 10.0
"""Standard deviation of each coordinate of a claimed start pose, and of its displacement
from the truth [m]."""


STATUSES_REPORTED = ("searching", "lost")
"""The navigator's statuses whose frames and time are summed over places."""


def check_kinds(navigate: Sequence[str]) -> tuple[str, ...]:
    """The kinds of navigation asked for, validated; `InputError` naming an unknown one."""
    kinds = tuple(navigate)
    for k in kinds:
        if k not in NAV_KINDS:
            raise InputError(f"--nav: expected some of {', '.join(NAV_KINDS)}, got {k!r}")
    return kinds


def start_offsets_m(seed: int, places: int) -> list[tuple[float, float]]:
    """Per place, the displacement of its claimed start from the truth [m].

    N(0, sigma^2) per axis, sigma = `START_SIGMA_M`, from a generator seeded with `seed`.
    """
    rng = np.random.default_rng([seed, 0x5A47])
    d = rng.normal(0.0, START_SIGMA_M, size=(places, 2))
    return [(float(x), float(y)) for x, y in d]


def start_pose(flight_dir: Path, offset_m: tuple[float, float]) -> StartPose:
    """A claimed start: the truth at a flight's first camera frame, moved by `offset_m`.

    Args:
        flight_dir: The flight folder, with ground truth.
        offset_m: The displacement (x, y) [m]; claimed with `START_SIGMA_M`.

    Raises:
        InputError: The flight has no ground truth or no camera frame.
    """
    from geonav.evaluate import truth_at
    from geonav.nav.navigator_config import StartPose
    from replay.flight.reader import Flight

    flight = Flight.open(flight_dir)
    gt = flight.read_ground_truth() if flight.has_ground_truth else None
    if gt is None or not len(gt) or not len(flight.camera_t_ns):
        raise InputError(f"{flight_dir}: a start pose needs ground truth and camera frames")
    xy = truth_at(gt, flight.camera_t_ns[:1]).world_xy[0]
    return StartPose((float(xy[0] + offset_m[0]), float(xy[1] + offset_m[1])), START_SIGMA_M)


def _num(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f


def nav_row(
    metrics: dict[str, Any], cov_scale: float | None, localizer_rmse_m: float = math.nan
) -> dict[str, Any]:
    """One navigation's figures from its ``metrics.json``.

    Args:
        metrics: The run's metrics (`replay.runs.nav_metrics.nav_run_metrics`).
        cov_scale: The scale of the fix covariance it ran under (None: the map's own).
        localizer_rmse_m: The RMSE of the localizer alone on the same flight (its accepted
            fixes, windows on the truth) [m]; NaN where there is none.

    Returns:
        frames, frames_with_pose, fixes_used, rmse_m (fused, horizontal, over the frames with
        a pose), rmse_yaw_deg, nees_mean, nees_n_effective, nees_band95 (for independent
        frames) and nees_band95_effective (for the effective sample size), cov_scale; the
        integrity keys where the metrics have them (else None); localizer_rmse_m and
        fused_le_localizer (True when the fused RMSE is not above the localizer's; None
        where either is missing).
    """
    rmse = _num(metrics.get("rmse_horizontal_m"))
    row: dict[str, Any] = {
        "frames": int(metrics["frames"]),
        "frames_with_pose": int(metrics.get("frames_with_pose", 0)),
        "fixes_used": int(metrics.get("fixes_used", 0)),
        "rmse_m": rmse,
        "rmse_yaw_deg": _num(metrics.get("rmse_yaw_deg")),
        "nees_mean": _num(metrics.get("nees_mean")),
        "nees_n_effective": _num(metrics.get("nees_n_effective")),
        "nees_band95": metrics.get("nees_band_95"),
        "nees_band95_effective": metrics.get("nees_band_95_effective"),
        "cov_scale": cov_scale,
    }
    for key in ("status_frames", "status_time_s", "coverage_3sigma", "fixes_used_over_5sigma"):
        row[key] = metrics.get(key)
    row["localizer_rmse_m"] = localizer_rmse_m
    both = math.isfinite(rmse) and math.isfinite(localizer_rmse_m)
    row["fused_le_localizer"] = bool(rmse <= localizer_rmse_m) if both else None
    return row


def fused_at_fixes(run: Path, flight: Path, localizer_run: Path) -> tuple[float, float, int]:
    """(fused RMSE, the localizer's RMSE, frames) over the frames where both have a position.

    The frames are those of `localizer_run` (the localizer alone on `flight`, windows on
    the truth) whose fix was accepted and which the navigation `run` gave a pose:
    horizontal errors against the flight's ground truth [m]; NaNs and 0 where there are
    none. The fused track's RMSE over all its frames also counts the frames where the
    localizer alone has no fix, which its own RMSE does not.
    """
    from geonav.evaluate import truth_at
    from geonav.localize.fixes import read_fixes_jsonl
    from replay.flight.reader import Flight, FlightLogError
    from replay.runs.report import read_nav_frames

    try:
        fixes = {f.t_ns: f for f in read_fixes_jsonl(localizer_run / "frames.jsonl") if f.accepted}
        gt = Flight.open(flight, tolerant=True).read_ground_truth()
    except (OSError, ValueError, FlightLogError) as exc:
        raise InputError(f"{localizer_run}: not comparable with {flight} ({exc})") from None
    both = [f for f in read_nav_frames(run / "frames.jsonl") if f.has_pose and f.t_ns in fixes]
    if gt is None or not both:
        return math.nan, math.nan, 0
    truth = truth_at(gt, np.array([f.t_ns for f in both], dtype=np.int64))
    ok = truth.valid
    fused = np.array([f.world_T_body[:2, 3] for f in both])  # type: ignore[index]
    alone = np.array([fixes[f.t_ns].world_xy for f in both], dtype=np.float64)
    if not ok.any():
        return math.nan, math.nan, 0

    def rmse(xy: npt.NDArray[np.float64]) -> float:
        return float(np.sqrt(np.mean(np.sum((xy[ok] - truth.world_xy[ok]) ** 2, axis=1))))

    return rmse(fused), rmse(alone), int(ok.sum())


BASE_NAVIGATOR: Any = None
"""The navigator's settings (`NavigatorConfig`) every place is flown under; None: the
defaults (a bench sets it to compare settings on the same maps and flights)."""


def navigate_flight(
    map_dir: Path,
    flight: Path,
    out: Path,
    model: CrossDateModel | None,
    start: StartPose | None = None,
    localizer_rmse_m: float = math.nan,
    localizer_run: Path | None = None,
) -> dict[str, Any]:
    """The navigator online on one flight; its figures (`nav_row`), and the start it was given.

    Args:
        map_dir: The map with codes.
        flight: The flight folder.
        out: The run folder (replaced).
        model: The cross-date fix error model; None: the map's own calibration.
        start: A claimed start pose; None: the navigator searches the whole map.
        localizer_rmse_m: The RMSE of the localizer alone on the same flight [m].
        localizer_run: That localizer's run folder: the row also gets the fused and the
            localizer's RMSE over the frames where both have a position
            (`fused_at_fixes`: ``rmse_at_fixes_m``, ``localizer_rmse_at_fixes_m``,
            ``frames_at_fixes``, ``fused_le_localizer_at_fixes``).
    """
    from geonav.nav.fix_model import cross_date_settings
    from geonav.nav.navigator import NavigatorConfig
    from replay.runs.nav import nav_flight

    base = BASE_NAVIGATOR if BASE_NAVIGATOR is not None else NavigatorConfig()
    cfg = base if model is None else cross_date_settings(base, model)
    run = nav_flight(map_dir, flight, out, config=cfg, start=start, overwrite=True)
    m = json.loads((run / "metrics.json").read_text())
    row = nav_row(m, None if model is None else model.cov_scale, localizer_rmse_m)
    if localizer_run is not None:
        fused, alone, k = fused_at_fixes(run, flight, localizer_run)
        row["rmse_at_fixes_m"], row["localizer_rmse_at_fixes_m"] = fused, alone
        row["frames_at_fixes"] = k
        row["fused_le_localizer_at_fixes"] = bool(fused <= alone) if k else None
    if model is not None:
        row["coloured_fraction"] = model.coloured_fraction
        row["decorrelation_per_m"] = model.decorrelation_per_m
        row["bias_sigma_m"] = model.bias_sigma_m
    if start is not None:
        row["start_world_xy"] = list(start.world_xy)
        row["start_sigma_m"] = start.sigma_m
    return row


def _status_sum(rows: list[dict[str, Any]], key: str, status: str) -> float | None:
    vals = [r[key].get(status, 0) for r in rows if isinstance(r.get(key), dict)]
    return sum(vals) if vals else None


def pooled_navigation(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Navigations of several places (`nav_row`s) pooled.

    RMSE, mean NEES and 3-sigma coverage are weighted by each place's frames with a pose
    (over which each place's own are taken); the NEES band is `chi2_band_95` with 2 degrees
    of freedom over the pooled frames with a pose, and over the pooled effective sample size
    (N^2 / sum_i N_i^2 / n_eff_i, N_i the frames with a pose, n_eff_i each place's effective
    sample size), where every place has one. The RMSEs over the frames where the localizer
    alone has a fix too (``*_at_fixes``) are weighted by those frames. Counts are summed;
    an integrity key no place has is None.
    """
    n = sum(r["frames"] for r in rows)
    n_pose = sum(r["frames_with_pose"] for r in rows)
    out: dict[str, Any] = {
        "places": len(rows),
        "frames": n,
        "frames_with_pose": n_pose,
        "fixes_used": sum(r["fixes_used"] for r in rows),
    }
    with_rmse = [r for r in rows if r["frames_with_pose"] > 0 and math.isfinite(r["rmse_m"])]
    w = sum(r["frames_with_pose"] for r in with_rmse)
    out["rmse_m"] = (
        math.sqrt(sum(r["frames_with_pose"] * r["rmse_m"] ** 2 for r in with_rmse) / w)
        if w
        else math.nan
    )
    with_nees = [r for r in rows if r["frames_with_pose"] > 0 and math.isfinite(r["nees_mean"])]
    w = sum(r["frames_with_pose"] for r in with_nees)
    out["nees_mean"] = (
        sum(r["frames_with_pose"] * r["nees_mean"] for r in with_nees) / w if w else math.nan
    )
    out["nees_band95"] = list(chi2_band_95(2, w)) if w else [math.nan, math.nan]
    n_eff = [_num(r.get("nees_n_effective")) for r in with_nees]
    if with_nees and all(math.isfinite(e) and e > 0 for e in n_eff):
        pooled_eff = w**2 / sum(
            r["frames_with_pose"] ** 2 / e for r, e in zip(with_nees, n_eff, strict=True)
        )
        out["nees_n_effective"] = pooled_eff
        out["nees_band95_effective"] = list(chi2_band_95(2, pooled_eff))
    else:
        out["nees_n_effective"] = None
        out["nees_band95_effective"] = None
    cov = [r for r in rows if r.get("coverage_3sigma") is not None and r["frames_with_pose"]]
    w = sum(r["frames_with_pose"] for r in cov)
    out["coverage_3sigma"] = (
        sum(r["frames_with_pose"] * float(r["coverage_3sigma"]) for r in cov) / w if w else None
    )
    over = [
        int(r["fixes_used_over_5sigma"])
        for r in rows
        if r.get("fixes_used_over_5sigma") is not None
    ]
    out["fixes_used_over_5sigma"] = sum(over) if over else None
    for status in STATUSES_REPORTED:
        out[f"frames_{status}"] = _status_sum(rows, "status_frames", status)
        out[f"time_{status}_s"] = _status_sum(rows, "status_time_s", status)
    compared = [r["fused_le_localizer"] for r in rows if r.get("fused_le_localizer") is not None]
    out["places_compared"] = len(compared)
    out["places_fused_le_localizer"] = sum(bool(c) for c in compared)
    at = [r for r in rows if r.get("frames_at_fixes")]
    k = sum(r["frames_at_fixes"] for r in at)
    for key in ("rmse_at_fixes_m", "localizer_rmse_at_fixes_m"):
        sq = sum(r["frames_at_fixes"] * r[key] ** 2 for r in at)
        out[key] = math.sqrt(sq / k) if k else None
    out["places_fused_le_localizer_at_fixes"] = (
        sum(bool(r["fused_le_localizer_at_fixes"]) for r in at) if at else None
    )
    return out


def _count(v: Any) -> str:
    return "-" if v is None else str(int(v))


_LABELS = {
    NAV_KEYS["none"]: "B, no start",
    NAV_KEYS["start"]: "B, start +-10 m",
    NAV_KEYS["wrong_map"]: "wrong map, start +-10 m",
    SAME_DATE_KEY: "A (same date)",
}


def nav_report_lines(result: dict[str, Any]) -> list[str]:
    """The navigation table of ``report.md``: per place and pooled, each kind run."""
    keys = [k for k in _LABELS if any(k in o for o in result["overall"].values())]
    if not keys:
        return []
    lines = [
        "",
        "Navigation online (`geonav nav`; windows follow the graph's prediction): the fused "
        "position's RMSE and mean NEES over the frames with a pose (pooled: weighted by "
        "them, with the 95% band of the mean for independent frames and for the effective "
        "sample size), beside the localizer alone on the same flight (windows on the truth); "
        "the share of frames inside the 3-sigma ellipse, of frames whose fix the graph used, "
        "the fixes used more than 5 sigma off the truth, and the frames spent searching or "
        "lost. Flights over B under the cross-date scale (B: co-registered onto A; no start: "
        "the whole map searched; start: a pose claimed +-10 m, drawn so far off the truth; "
        "wrong map: the next place's B flown over this place's map), over A under the map's "
        "own calibration.",
        "",
        "| place | encoder | flight | RMSE m | localizer RMSE m | fused <= localizer | NEES "
        "| NEES band | NEES band (eff.) | 3-sigma % | fixes used % | fixes > 5 sigma "
        "| searching | lost |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    blocks = [(n, p) for n, p in result["places"].items()] + [("**all**", None)]
    for name, place in blocks:
        for enc in result["encoders"]:
            src = result["overall"][enc] if place is None else place[enc]
            for key in keys:
                r = src.get(key)
                if r is None:
                    continue
                if place is None:
                    k, n = r.get("places_fused_le_localizer", 0), r.get("places_compared", 0)
                    le = f"{k} of {n} places" if n else "-"
                    band, band_eff = r.get("nees_band95"), r.get("nees_band95_effective")
                    searching, lost = r.get("frames_searching"), r.get("frames_lost")
                else:
                    c = r.get("fused_le_localizer")
                    le = "-" if c is None else ("yes" if c else "no")
                    band, band_eff = r.get("nees_band95"), r.get("nees_band95_effective")
                    st = r.get("status_frames")
                    st = st if isinstance(st, dict) else {}
                    searching, lost = st.get("searching"), st.get("lost")
                used = r["fixes_used"] / r["frames"] if r["frames"] else math.nan
                lines.append(
                    f"| {name} | {enc} | {_LABELS[key]} | {fmt(r['rmse_m'])} "
                    f"| {fmt(r.get('localizer_rmse_m'))} | {le} | {fmt(r['nees_mean'])} "
                    f"| {fmt_band(band, ' - ')} | {fmt_band(band_eff, ' - ')} "
                    f"| {fmt(r.get('coverage_3sigma'), '.1f', 100.0)} | {fmt(used, '.1f', 100.0)} "
                    f"| {_count(r.get('fixes_used_over_5sigma'))} | {_count(searching)} "
                    f"| {_count(lost)} |"
                )
    return lines


def navigate_places(
    out: Path,
    enc: str,
    names: list[str],
    models: list[CrossDateModel | None],
    offsets: list[tuple[float, float]],
    kinds: tuple[str, ...],
    places: dict[str, Any],
    overall: dict[str, Any],
) -> None:
    """Every navigation asked for, of every place, with `enc`'s maps; pooled into `overall`."""
    for n, model, offset in zip(names, models, offsets, strict=True):
        work, res = out / n, places[n][enc]
        map_dir = work / f"map_{enc}"
        cross, same = res["cross_date"]["rmse_m"], res["same_date"]["rmse_m"]
        # (key, flight, run folder, error model, with a start, the localizer's RMSE there)
        runs: list[tuple[str, str, str, CrossDateModel | None, bool, float]] = []
        for kind in kinds:
            if kind == "wrong_map":
                runs.append((NAV_KEYS[kind], "wrong_map", "wrong_map", model, True, math.nan))
            else:
                start = kind == "start"
                run = "B_start" if start else "B"
                runs.append((NAV_KEYS[kind], "B", run, model, start, cross))
        runs.append((SAME_DATE_KEY, "A", "A", None, False, same))
        for key, side, run, nav_model, with_start, localizer in runs:
            flight = work / f"flight_{side}"
            start_at = start_pose(flight, offset) if with_start else None
            alone = work / f"localize_{enc}_{side}"
            res[key] = navigate_flight(
                map_dir,
                flight,
                work / f"nav_{enc}_{run}",
                nav_model,
                start_at,
                localizer,
                alone if side != "wrong_map" and alone.is_dir() else None,
            )
            if start_at is not None:
                res[key]["start_offset_m"] = list(offset)
    localizer_pooled = {
        key: overall["same_date" if key == SAME_DATE_KEY else "cross_date"]["rmse_m"]
        for key in (*NAV_KEYS.values(), SAME_DATE_KEY)
    }
    for key in (*(NAV_KEYS[k] for k in kinds), SAME_DATE_KEY):
        pooled = pooled_navigation([places[n][enc][key] for n in names])
        if key != NAV_KEYS["wrong_map"]:
            lr = localizer_pooled[key]
            pooled["localizer_rmse_m"] = lr
            both = math.isfinite(pooled["rmse_m"]) and math.isfinite(lr)
            pooled["fused_le_localizer"] = bool(pooled["rmse_m"] <= lr) if both else None
        overall[key] = pooled
