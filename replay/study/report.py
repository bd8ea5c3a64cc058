"""A study's results: results.csv, summary.json, report.md and plots.png.

One row per run in results.csv; the pooled figures in summary.json.

Pooling (`replay.runs.cross_date_nav.pooled_navigation`): RMSE, mean NEES and 3-sigma
coverage weighted by each run's frames with a pose, the NEES band over the pooled
effective sample size; the localizer's success rate over all frames; the per-frame step
the median of the runs' medians. Failed runs are counted, never pooled. The same figures
per value of each axis go under ``by``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from geonav.evaluate import json_safe
from geonav.files import atomic_file
from replay.runs.cross_date_nav import nav_row, pooled_navigation
from replay.runs.report import fmt, fmt_band
from replay.study.spec import RunSpec, Study, describe

METRIC_COLUMNS = (
    ("frames_with_pose", "frames_with_pose"),
    ("rmse_m", "rmse_horizontal_m"),
    ("max_error_m", "max_horizontal_error_m"),
    ("rmse_yaw_deg", "rmse_yaw_deg"),
    ("nees", "nees_mean"),
    ("coverage_3sigma", "coverage_3sigma"),
)
"""Per mode: (column suffix, metrics.json key)."""
PAIRS_COLUMNS = (
    ("cross_date", "success_rate"),
    ("cross_date", "rmse_m"),
    ("cross_date", "nees_cross_date_calibration"),
    ("cross_date_as_shipped", "rmse_m"),
    ("same_date", "success_rate"),
    ("same_date", "rmse_m"),
    ("nav_cross_date", "rmse_m"),
    ("nav_cross_date", "nees_mean"),
    ("nav_same_date", "rmse_m"),
)
"""A ``pairs`` study's columns: (table of `replay.study.tasks.summary_row`, key), pooled
over the places."""


def _pairs_row(row: dict[str, Any], result: dict[str, Any]) -> dict[str, Any]:
    p = result.get("pairs", {})
    for table, key in PAIRS_COLUMNS:
        row[f"{table}_{key}"] = (p.get(table) or {}).get(key)
    row["places"] = len(p.get("places", {})) if p else None
    for key in ("wall_s", "host", "pid"):
        row[key] = result.get(key)
    row["error"] = result.get("error", "")
    return row


def flat_row(study: Study, result: dict[str, Any]) -> dict[str, Any]:
    """One line of results.csv from a run's result."""
    row: dict[str, Any] = {"index": result["index"], "run": result["run"]}
    for axis in study.axes:
        v = result["values"].get(axis)
        row[axis] = json.dumps(v) if isinstance(v, list | dict) else v
    row["status"] = result["status"]
    if study.kind == "pairs":
        return _pairs_row(row, result)
    metrics = result.get("metrics", {})
    any_m: dict[str, Any] = next(iter(metrics.values()), {})
    row["frames"] = any_m.get("frames")
    row["localizer_success_rate"] = any_m.get("localizer_success_rate")
    row["localizer_rmse_m"] = any_m.get("localizer_rmse_horizontal_m")
    row["fixes_used"] = any_m.get("fixes_used")
    for mode in study.modes:
        m = metrics.get(mode, {})
        for suffix, key in METRIC_COLUMNS:
            row[f"{mode}_{suffix}"] = m.get(key)
    step = metrics.get("online", any_m)
    row["recoveries"] = len(step.get("recoveries", []) or []) if step else None
    row["step_median_ms"] = step.get("per_frame_ms_median")
    row["step_p95_ms"] = step.get("per_frame_ms_p95")
    for key in ("sim_s", "nav_s", "wall_s", "host", "pid"):
        row[key] = result.get(key)
    row["error"] = result.get("error", "")
    return row


def _pool(results: Sequence[dict[str, Any]], modes: Sequence[str]) -> dict[str, Any]:
    ok = [r for r in results if r["status"] == "ok"]
    out: dict[str, Any] = {"runs": len(results), "runs_ok": len(ok),
                           "runs_failed": len(results) - len(ok)}  # fmt: skip
    for mode in modes:
        ms = [r["metrics"][mode] for r in ok]
        if not ms:
            out[mode] = None
            continue
        rows = [nav_row(m, None, _num(m.get("localizer_rmse_horizontal_m"))) for m in ms]
        pooled = pooled_navigation(rows)
        pooled.pop("places", None)
        for key in list(pooled):
            if "fused_le_localizer" in key or "_at_fixes" in key or key == "places_compared":
                pooled.pop(key)
        rmse = [r["rmse_m"] for r in rows if math.isfinite(r["rmse_m"])]
        pooled["rmse_median_m"] = statistics.median(rmse) if rmse else None
        pooled["rmse_worst_m"] = max(rmse) if rmse else None
        pooled["recoveries"] = sum(len(m.get("recoveries", []) or []) for m in ms)
        out[mode] = pooled
    if ok:
        m0 = [next(iter(r["metrics"].values())) for r in ok]
        frames = sum(int(m["frames"]) for m in m0)
        out["localizer_success_rate"] = (
            sum(float(m["localizer_success_rate"]) * int(m["frames"]) for m in m0) / frames
            if frames
            else None
        )
        steps = [_num(r["metrics"].get("online", {}).get("per_frame_ms_median")) for r in ok]
        steps = [s for s in steps if math.isfinite(s)]
        out["step_median_ms"] = statistics.median(steps) if steps else None
    return out


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def summary(
    study: Study, results: Sequence[dict[str, Any]], extra: dict[str, Any]
) -> dict[str, Any]:
    """The pooled figures of `results` (all runs, and per value of each axis)."""
    out: dict[str, Any] = {"study": study.name, "runs_planned": len(study.runs),
                           "complete": len(results) == len(study.runs), **extra}  # fmt: skip
    if study.kind == "pairs":  # each run pools its places already; runs differ in settings
        ok = [r for r in results if r["status"] == "ok"]
        out.update(runs=len(results), runs_ok=len(ok), runs_failed=len(results) - len(ok))
        out["by_run"] = {describe(_spec(study, r)): r.get("pairs") for r in ok}
        return out
    out.update(_pool(results, study.modes))
    by: dict[str, Any] = {}
    for axis in study.axes:
        values: dict[str, Any] = {}
        for r in results:
            key = (
                json.dumps(r["values"][axis])
                if not isinstance(r["values"][axis], str)
                else r["values"][axis]
            )
            values.setdefault(key, []).append(r)
        if len(values) > 1:
            by[axis] = {k: _pool(v, study.modes) for k, v in values.items()}
    out["by"] = by
    return out


def _spec(study: Study, result: dict[str, Any]) -> RunSpec:
    return study.runs[int(result["index"])]


def write_results(
    study: Study, out: Path, results: Sequence[dict[str, Any]], extra: dict[str, Any]
) -> dict[str, Any]:
    """Write results.csv, summary.json, report.md and plots.png into `out`; the summary."""
    results = sorted(results, key=lambda r: int(r["index"]))
    rows = [flat_row(study, r) for r in results]
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    with atomic_file(out / "results.csv") as tmp:
        tmp.write_text(buf.getvalue())
    s = summary(study, results, extra)
    with atomic_file(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(json_safe(s), indent=2) + "\n")
    with atomic_file(out / "report.md") as tmp:
        tmp.write_text(report_md(study, results, s))
    if study.kind == "flights" and any(r["status"] == "ok" for r in results):
        plot_results(study, results, out / "plots.png")
    return s


def report_md(study: Study, results: Sequence[dict[str, Any]], s: dict[str, Any]) -> str:
    """The study as Markdown: the pooled table, per axis value, then every run."""
    lines = [f"# Study {study.name}", ""]
    lines.append(
        f"{s['runs']} of {s['runs_planned']} runs done, {s['runs_failed']} failed"
        + ("" if s["complete"] else " (incomplete: --resume finishes it)")
        + f"; from {study.path.name}."
    )
    if study.kind == "pairs":
        return "\n".join(lines + _pairs_md(study, results)) + "\n"
    lines += ["", "| | runs | RMSE pooled | RMSE median | worst | NEES (band) | 3-sigma |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip

    def pooled_lines(label: str, p: dict[str, Any]) -> list[str]:
        out = []
        for mode in study.modes:
            m = p.get(mode)
            if not m:
                continue
            band = m.get("nees_band95_effective") or m.get("nees_band95")
            out.append(
                f"| {label} {mode} | {p['runs_ok']} | {fmt(m['rmse_m'], '.3f')} m | "
                f"{fmt(m['rmse_median_m'], '.3f')} m | {fmt(m['rmse_worst_m'], '.3f')} m | "
                f"{fmt(m['nees_mean'], '.2f')} ({fmt_band(band)}) | "
                f"{fmt(m['coverage_3sigma'], '.1%')} |"
            )
        return out

    lines += pooled_lines("all", s)
    for axis, groups in s["by"].items():
        for value, p in groups.items():
            lines += pooled_lines(f"{axis}={value}", p)
    lines += ["", "## Runs", "", "| run | values | status | " + " | ".join(
        f"{m} RMSE | {m} NEES" for m in study.modes) + " | step median |",
        "|---|---|---|" + "---|---|" * len(study.modes) + "---|"]  # fmt: skip
    by_index = {study.runs[i].run_id: study.runs[i] for i in range(len(study.runs))}
    for r in sorted(results, key=lambda r: int(r["index"])):
        run = by_index.get(r["run"])
        cells = [r["run"], describe(run) if run else "", r["status"]]
        for mode in study.modes:
            m = r.get("metrics", {}).get(mode, {})
            cells += [fmt(m.get("rmse_horizontal_m"), ".3f"), fmt(m.get("nees_mean"), ".2f")]
        online = r.get("metrics", {}).get("online", {})
        cells.append(fmt(online.get("per_frame_ms_median"), ".1f"))
        if r["status"] != "ok":
            cells[2] = f"failed: {r.get('error', '')}"
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


def _pairs_md(study: Study, results: Sequence[dict[str, Any]]) -> list[str]:
    """Per run (pooled over its places): the localizer across dates and the same date."""
    lines = ["", "| run | values | success across dates | RMSE | NEES (cross-date model) | "
             "as shipped RMSE | same date RMSE | navigated RMSE | navigated NEES |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in sorted(results, key=lambda r: int(r["index"])):
        cells: list[str] = [r["run"], describe(_spec(study, r))]
        if r["status"] != "ok":
            cells += [f"failed: {r.get('error', '')}"] + [""] * 6
        else:
            p = r["pairs"]
            cd, nav = p["cross_date"], p.get("nav_cross_date") or {}
            cells += [fmt(cd.get("success_rate"), ".1%"), fmt(cd.get("rmse_m"), ".3f") + " m",
                      fmt(cd.get("nees_cross_date_calibration"), ".2f"),
                      fmt(p["cross_date_as_shipped"].get("rmse_m"), ".3f") + " m",
                      fmt(p["same_date"].get("rmse_m"), ".3f") + " m",
                      fmt(nav.get("rmse_m"), ".3f") + " m",
                      fmt(nav.get("nees_mean"), ".2f")]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot_results(study: Study, results: Sequence[dict[str, Any]], out: Path) -> Path:
    """RMSE and NEES of every run, per mode, against the run's place in the grid."""
    from replay.viz.plots import pyplot, save_figure

    plt = pyplot()
    ok = sorted((r for r in results if r["status"] == "ok"), key=lambda r: int(r["index"]))
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for mode, marker in zip(study.modes, ("o", "s"), strict=False):
        x = [int(r["index"]) for r in ok]
        axes[0].plot(x, [_num(r["metrics"][mode].get("rmse_horizontal_m")) for r in ok],
                     marker, label=mode)  # fmt: skip
        axes[1].plot(x, [_num(r["metrics"][mode].get("nees_mean")) for r in ok], marker,
                     label=mode)  # fmt: skip
    axes[0].set_ylabel("horizontal RMSE [m]")
    axes[1].set_ylabel("mean NEES")
    axes[1].axhline(2.0, color="gray", lw=0.8, ls="--")
    axes[1].set_xlabel("run (index in the grid)")
    axes[0].legend(fontsize=8)
    axes[0].set_title(f"study {study.name}")
    return save_figure(fig, out)
