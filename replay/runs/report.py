"""`geonav eval`: metrics.json, report.md and plots of a run, beside the paper's tables.

For a localizer run (``geonav localize``) the top-level error keys are over every frame
that got a position, accepted or not (the paper's Table II, "all registrations"), and the
``localizer_`` keys over the accepted fixes only (Table I, "successful registrations",
the paper's "Ours A" outlier rejection). ``localizer_success_rate`` is accepted / frames.

The paper reports longitude and latitude: its path ran at a constant heading, so those are
close to our cross and along track axes only where its path ran north-south; we report
along/cross (and east/north) and print the paper's columns under their own names.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.evaluate import chi2_band_95, error_metrics, json_safe, timing_metrics, truth_at
from geonav.files import atomic_file
from geonav.localize.fixes import LocalizerFix, read_fixes_jsonl
from geonav.nav.nav_frame import NavFrame
from replay.flight.reader import Flight
from replay.runs.faults import Faults
from replay.runs.nav_metrics import nav_run_metrics

logger = logging.getLogger(__name__)

# Paper (Bianchi & Barfoot 2021), Table I "Ours A": success [%], RMSE longitude, latitude
# [m], heading [deg] of successful registrations; Table II: RMSE of all registrations.
PAPER_TABLE_I: dict[str, tuple[float, float, float, float]] = {
    "sunrise": (98.8, 1.05, 0.97, 0.35),
    "morning": (100.0, 0.90, 0.95, 0.31),
    "noon": (100.0, 1.04, 0.87, 0.36),
    "afternoon": (98.0, 1.64, 0.88, 0.34),
    "evening": (90.9, 2.16, 1.18, 0.42),
    "sunset": (97.4, 1.37, 0.96, 0.36),
}
PAPER_TABLE_II: dict[str, tuple[float, float, float]] = {
    "sunrise": (1.18, 0.98, 0.35),
    "morning": (0.90, 0.95, 0.31),
    "noon": (1.04, 0.87, 0.36),
    "afternoon": (1.84, 0.90, 0.35),
    "evening": (2.53, 1.19, 0.42),
    "sunset": (1.64, 0.97, 0.37),
}
REPORT = "report.md"
METRICS = "metrics.json"


def _fix_arrays(fixes: list[LocalizerFix]) -> dict[str, npt.NDArray[Any]]:
    n = len(fixes)
    return {
        "t_ns": np.array([f.t_ns for f in fixes], dtype=np.int64),
        "xy": np.array([f.world_xy for f in fixes], dtype=np.float64).reshape(n, 2),
        "yaw": np.array([f.yaw_rad for f in fixes], dtype=np.float64),
        "cov": np.array([f.cov_xy_m2 for f in fixes], dtype=np.float64).reshape(n, 2, 2),
        "cov_ac": np.array([f.cov_along_cross_m2 for f in fixes], np.float64).reshape(n, 2, 2),
        "tangent": np.array([f.tangent_yaw_rad for f in fixes], dtype=np.float64),
        "accepted": np.array([f.accepted for f in fixes], dtype=bool),
        "status": np.array([f.status.value for f in fixes]),
        "ms": np.array([_frame_ms(f) for f in fixes], dtype=np.float64),
    }


def _frame_ms(f: LocalizerFix) -> float:
    t = f.timings_ms
    return float(t["total"]) if "total" in t else float(sum(t.values())) if t else math.nan


def _read_run(run_dir: Path) -> tuple[dict[str, Any], list[LocalizerFix]]:
    info_file, frames_file = run_dir / "run.json", run_dir / "frames.jsonl"
    for f in (info_file, frames_file):
        if not f.is_file():
            raise InputError(f"{f}: missing (expected a run folder from geonav localize or nav)")
    try:
        info = json.loads(info_file.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{info_file}: not JSON ({exc})") from None
    try:
        fixes = list(read_fixes_jsonl(frames_file))
    except ValueError as exc:
        raise InputError(str(exc)) from None
    return info, fixes


def localizer_metrics(fixes: list[LocalizerFix], flight: Flight) -> dict[str, Any]:
    """metrics.json of a localizer run (see the module docstring)."""
    gt = flight.read_ground_truth()
    if gt is None:
        raise InputError(f"{flight.root}: no ground truth to evaluate against")
    a = _fix_arrays(fixes)
    truth = truth_at(gt, a["t_ns"])
    has_pose = np.all(np.isfinite(a["xy"]), axis=1)
    n = len(fixes)
    m: dict[str, Any] = {
        "kind": "localize",
        "frames": n,
        "frames_with_pose": int(has_pose.sum()),
        "localizer_success_rate": float(a["accepted"].mean()) if n else math.nan,
        "status_counts": {s: int((a["status"] == s).sum()) for s in sorted(set(a["status"]))},
    }
    allm = error_metrics(truth, a["xy"], a["yaw"], a["cov"], mask=has_pose)
    acc = error_metrics(truth, a["xy"], a["yaw"], a["cov"], mask=a["accepted"], prefix="localizer_")
    m.update({k: v for k, v in allm.items() if k != "count"})
    m.update({k: v for k, v in acc.items() if k != "localizer_count"})
    m["localizer_accepted"] = acc["localizer_count"]
    lo, hi = chi2_band_95(2, acc["localizer_count"])
    m["localizer_nees_band95"] = [lo, hi]
    m.update(timing_metrics(a["ms"]))
    keys = sorted({k for f in fixes for k in f.timings_ms})
    m["stage_ms_median"] = {
        k: float(np.nanmedian([f.timings_ms.get(k, math.nan) for f in fixes])) for k in keys
    }
    return m


def evaluate_run(
    run_dir: Path | str, flight_dir: Path | str | None = None, plots: bool = True
) -> dict[str, Any]:
    """Write RUN/metrics.json (and RUN/report.md with plots) for one run.

    Args:
        run_dir: A run folder from ``geonav localize``.
        flight_dir: The flight it ran on; default the one named in RUN/run.json.
        plots: Also write report.md and the PNG plots.

    Returns:
        The metrics.
    """
    run = Path(run_dir)
    info = _run_info(run)
    if info.get("kind") == "nav" and info.get("source") == "map":
        return evaluate_nav_run(run, info, flight_dir, plots)
    info, fixes = _read_run(run)
    flight = Flight.open(flight_dir if flight_dir is not None else info["flight"], tolerant=True)
    m = localizer_metrics(fixes, flight)
    m["method"] = info.get("method", "kernel")
    m["condition"] = condition_of(flight)
    m["frames_unreadable"] = int(info.get("frames_unreadable", 0))
    with atomic_file(run / METRICS) as tmp:
        tmp.write_text(json.dumps(json_safe(m), indent=2, allow_nan=False) + "\n")
    if plots:
        from replay.viz.plots import plot_errors, plot_track

        plot_track(run / "track.png", fixes, flight, info.get("map"))
        plot_errors(run / "errors.png", fixes, flight)
        with atomic_file(run / REPORT) as tmp:
            tmp.write_text(report_markdown([(run.name, m)], images=["track.png", "errors.png"]))
    return m


def _run_info(run: Path) -> dict[str, Any]:
    f = run / "run.json"
    if not f.is_file():
        raise InputError(f"{f}: missing (expected a run folder from geonav localize or nav)")
    try:
        info: dict[str, Any] = json.loads(f.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{f}: not JSON ({exc})") from None
    return info


def read_nav_frames(path: Path | str) -> list[NavFrame]:
    """The frames.jsonl of a ``geonav nav --map`` run."""
    path = Path(path)
    out = []
    with path.open() as fh:
        for n, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                out.append(NavFrame.from_json(json.loads(line)))
            except (ValueError, json.JSONDecodeError) as exc:
                raise InputError(f"{path}:{n}: {exc}") from None
    return out


def evaluate_nav_run(
    run: Path, info: dict[str, Any], flight_dir: Path | str | None, plots: bool
) -> dict[str, Any]:
    """metrics.json and report.md of a ``geonav nav --map`` run."""
    frames_file = run / "frames.jsonl"
    if not frames_file.is_file():
        raise InputError(f"{frames_file}: missing (expected a run folder from geonav nav)")
    frames = read_nav_frames(frames_file)
    flight = Flight.open(flight_dir if flight_dir is not None else info["flight"], tolerant=True)
    gt = flight.read_ground_truth()
    if gt is None:
        raise InputError(f"{flight.root}: no ground truth to evaluate against")
    faults = Faults(**{k: v for k, v in (info.get("faults") or {}).items()})
    m = nav_run_metrics(frames, gt, float(info.get("fix_cov_scale", 1.0)), faults, info["mode"])
    m["condition"] = condition_of(flight)
    m["smoothing_s"] = info.get("smoothing_s", 0.0)
    m["recoveries"] = info.get("recoveries", [])
    with atomic_file(run / METRICS) as tmp:
        tmp.write_text(json.dumps(json_safe(m), indent=2, allow_nan=False) + "\n")
    if plots:
        with atomic_file(run / REPORT) as tmp:
            tmp.write_text(nav_report_markdown([(run.name, m)]))
    return m


def nav_report_markdown(rows: list[tuple[str, dict[str, Any]]]) -> str:
    """Fused navigation beside the localizer alone and the paper's Table I."""
    out = [
        "# Navigation report",
        "",
        "Fused: every frame with a pose (RMSE horizontal, along / cross track, yaw, mean NEES "
        "of the 2-D position with its 95% band for independent frames, and the band for the "
        "effective number of independent frames, n_eff, given the NEES series' "
        "autocorrelation). Localizer: the fixes the graph used, with the covariance it used. "
        'Paper: Table I, "Ours A" (localizer alone).',
        "",
        "| run | mode | condition | frames | with pose | fused horiz m | along m | cross m | "
        "yaw deg | NEES (band) | n_eff (band) | worst m | fixes used % | localizer horiz m | "
        "localizer yaw deg | ms/frame median (p95) | paper long m | paper lat m | "
        "paper heading deg |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in rows:
        p = PAPER_TABLE_I.get(m.get("condition", ""), (math.nan,) * 4)
        band = m.get("nees_band_95") or [math.nan, math.nan]
        eff = m.get("nees_band_95_effective") or [math.nan, math.nan]
        out.append(
            f"| {name} | {m.get('mode', '')} | {m.get('condition', '') or '-'} | {m['frames']} | "
            f"{m['frames_with_pose']} | {fmt(m.get('rmse_horizontal_m'))} | "
            f"{fmt(m.get('rmse_along_m'))} | {fmt(m.get('rmse_cross_m'))} | "
            f"{fmt(m.get('rmse_yaw_deg'))} | {fmt(m.get('nees_mean'))} ({fmt(band[0])}-"
            f"{fmt(band[1])}) | {fmt(m.get('nees_n_effective'), '.1f')} "
            f"({fmt(eff[0])}-{fmt(eff[1])}) | "
            f"{fmt(m.get('max_horizontal_error_m'))} | "
            f"{fmt(100 * m['localizer_success_rate'], '.1f')} | "
            f"{fmt(m.get('localizer_rmse_horizontal_m'))} | "
            f"{fmt(m.get('localizer_rmse_yaw_deg'))} | "
            f"{fmt(m.get('per_frame_ms_median'), '.1f')} "
            f"({fmt(m.get('per_frame_ms_p95'), '.1f')}) | "
            f"{fmt(p[1])} | {fmt(p[2])} | {fmt(p[3])} |"
        )
    for name, m in rows:
        faults = m.get("faults") or {}
        parts = []
        if "blackout" in faults:
            b = faults["blackout"]
            parts.append(
                f"blackout of {b['frames']} frames: worst error {fmt(b['max_error_m'])} m, "
                f"first fix {b['frames_to_first_fix']} frames after it, back under 1 m for "
                f"10 frames after {b['frames_to_recover']} frames"
            )
        if "wrong_fixes" in faults:
            w = faults["wrong_fixes"]
            parts.append(
                f"{w['injected']} wrong fixes injected, {w['localizer_ok']} of them accepted by "
                f"the localizer, {w['used']} used by the graph"
            )
        if "biased_fixes" in faults:
            b = faults["biased_fixes"]
            parts.append(
                f"{b['injected']} biased fixes injected, {b['localizer_ok']} of them accepted by "
                f"the localizer, {b['used']} used by the graph, worst error during them "
                f"{fmt(b['max_error_m'])} m"
            )
        st = faults.get("start") or {}
        if st:
            parts.append(
                f"start: first used fix at frame {st.get('frames_to_first_fix')}, under 1 m for "
                f"10 frames from frame {st.get('frames_to_recover')}"
            )
        if m.get("frames_without_image"):
            parts.append(f"{m['frames_without_image']} frames without a readable image (IMU only)")
        out += ["", f"{name}: " + "; ".join(parts) + "."]
        words = _status_words(m)
        if words:
            out += ["", words]
    return "\n".join(out) + "\n"


def _seconds(v: float) -> str:
    return "0 s" if v == 0 else f"{v:.1f} s"


def _status_words(m: dict[str, Any]) -> str:
    """How the navigator spent the flight's time, and how consistent it was, in words.

    Empty for metrics without ``status_time_s`` (runs from before the statuses).
    """
    times = m.get("status_time_s")
    if not isinstance(times, dict):
        return ""
    total = sum(float(v) for v in times.values())
    tracking = float(times.get("tracking", 0.0))
    share = f" ({100 * tracking / total:.0f}%)" if total > 0 else ""
    after = int(m.get("frames_searching_after_start") or 0)
    searched = f"searched for {_seconds(float(times.get('searching', 0.0)))}"
    if not m.get("frames_with_pose"):
        searched += " without a consistent start-up"
    elif after:
        searched += f" ({after} frame{'' if after == 1 else 's'} of it after the start-up)"
    else:
        searched += " before a consistent start-up"
    text = (
        f"The navigator tracked for {_seconds(tracking)}{share}, coasted for "
        f"{_seconds(float(times.get('coasting', 0.0)))}, {searched}, and was lost for "
        f"{_seconds(float(times.get('lost', 0.0)))}."
    )
    if "fixes_used_over_5sigma" in m:
        n = int(m["fixes_used_over_5sigma"])
        text += (
            f" {n} of the {m.get('fixes_used', '-')} used fixes "
            f"{'was' if n == 1 else 'were'} more than 5 sigma from the truth."
        )
    recs = [r for r in m.get("recoveries") or [] if isinstance(r, dict)]
    restarts = [r for r in recs if str(r.get("action", "")).startswith("restarted")]
    if recs:
        text += (
            f" GTSAM failed {len(recs)} time{'' if len(recs) == 1 else 's'}"
            f" ({len(restarts)} restart{'' if len(restarts) == 1 else 's'} of the smoother;"
            " `recoveries` in metrics.json says where and why)."
        )
    if m.get("coverage_3sigma") is not None and "coverage_3sigma_expected" in m:
        cov = m["coverage_3sigma"]
        if isinstance(cov, float) and math.isfinite(cov):
            text += (
                f" {100 * cov:.1f}% of the fused positions were inside their 3-sigma ellipse "
                f"(a consistent estimator: {100 * float(m['coverage_3sigma_expected']):.1f}%)."
            )
    return text


def condition_of(flight: Flight) -> str:
    """The lighting condition a simulated flight was rendered under ("" if unknown)."""
    src = flight.meta.source if flight.meta is not None else {}
    cond = src.get("condition") if isinstance(src, dict) else None
    return str(cond) if cond else ""


def evaluate_runs(
    run_dirs: list[Path], out_dir: Path | str | None = None, flight_dir: Path | str | None = None
) -> list[dict[str, Any]]:
    """Evaluate several runs (one per condition, say) and write one combined report.md.

    Each run gets its own metrics.json and plots; the combined report goes to `out_dir`
    (default: the first run's parent folder).
    """
    rows = []
    for r in run_dirs:
        rows.append((Path(r).name, evaluate_run(r, flight_dir)))
    out = Path(out_dir) if out_dir is not None else Path(run_dirs[0]).parent
    out.mkdir(parents=True, exist_ok=True)
    with atomic_file(out / REPORT) as tmp:
        tmp.write_text(report_markdown(rows))
    return [m for _, m in rows]


def fmt(v: Any, spec: str = ".2f", scale: float = 1.0) -> str:
    """A number for a report's table: `scale` v in the format `spec`; "-" for None or NaN."""
    if v is None or not math.isfinite(float(v)):
        return "-"
    return format(scale * v, spec)


def fmt_band(band: Any, sep: str = "-") -> str:
    """A (low, high) band as "low-high" with two decimals; "-" when either end is missing."""
    if not band or any(v is None or not math.isfinite(float(v)) for v in band):
        return "-"
    return f"{band[0]:.2f}{sep}{band[1]:.2f}"


def report_markdown(rows: list[tuple[str, dict[str, Any]]], images: list[str] | None = None) -> str:
    """The paper's Tables I and II recomputed for each run, beside the published numbers."""
    out = ["# Localizer report", ""]
    out += [
        "## Table I: successful registrations (accepted fixes)",
        "",
        "Ours: success = accepted / frames; RMSE over accepted fixes, along / cross track "
        '(east / north in brackets). Paper: Table I, "Ours A", longitude / latitude.',
        "",
        "| run | method | condition | success % | along m | cross m | (east m | north m) | "
        "heading deg | NEES (band) | paper success % | paper long m | paper lat m | "
        "paper heading deg |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in rows:
        p = PAPER_TABLE_I.get(m.get("condition", ""), (math.nan,) * 4)
        band = m.get("localizer_nees_band95") or [math.nan, math.nan]
        out.append(
            f"| {name} | {m.get('method', '')} | {m.get('condition', '') or '-'} | "
            f"{fmt(100 * m['localizer_success_rate'], '.1f')} | "
            f"{fmt(m['localizer_rmse_along_m'])} | "
            f"{fmt(m['localizer_rmse_cross_m'])} | ({fmt(m['localizer_rmse_east_m'])} | "
            f"{fmt(m['localizer_rmse_north_m'])}) | {fmt(m['localizer_rmse_yaw_deg'])} | "
            f"{fmt(m['localizer_nees_mean'])} ({fmt(band[0])}-{fmt(band[1])}) | "
            f"{fmt(p[0], '.1f')} | {fmt(p[1])} | {fmt(p[2])} | {fmt(p[3])} |"
        )
    out += [
        "",
        "## Table II: all registrations",
        "",
        "| run | condition | frames | with pose | along m | cross m | heading deg | "
        "worst m | paper long m | paper lat m | paper yaw deg |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in rows:
        p2 = PAPER_TABLE_II.get(m.get("condition", ""), (math.nan,) * 3)
        out.append(
            f"| {name} | {m.get('condition', '') or '-'} | {m['frames']} | "
            f"{m['frames_with_pose']} | {fmt(m['rmse_along_m'])} | {fmt(m['rmse_cross_m'])} | "
            f"{fmt(m['rmse_yaw_deg'])} | {fmt(m['max_horizontal_error_m'])} | "
            f"{fmt(p2[0])} | {fmt(p2[1])} | {fmt(p2[2])} |"
        )
    out += [
        "",
        "## Time per frame",
        "",
        "| run | median ms | p95 ms | stages (median ms) |",
        "|---|---|---|---|",
    ]
    for name, m in rows:
        stages = ", ".join(f"{k} {v:.2f}" for k, v in m.get("stage_ms_median", {}).items())
        out.append(
            f"| {name} | {fmt(m['per_frame_ms_median'])} | {fmt(m['per_frame_ms_p95'])} "
            f"| {stages} |"
        )
    for name, m in rows:
        counts = ", ".join(f"{k}: {v}" for k, v in m.get("status_counts", {}).items())
        out += ["", f"Statuses of {name}: {counts}."]
    if images:
        out += [""] + [f"![{i}]({i})" for i in images]
    return "\n".join(out) + "\n"
