"""Across dates: a map from one image of a place, flights from another, for every pair.

`geonav eval --pairs DIR` runs this on a folder laid out as LEVIR-CD is: ``DIR/A/NAME`` and
``DIR/B/NAME``, the same place on two dates (PNG, JPEG, BMP or TIFF). Each pair is taken as
a local metric frame (x east from the left edge, y north from the bottom edge) at
`--gsd` metres per pixel, unless the image has a world file beside it. For each pair and
each encoder (``pca``, the baseline, and ``ae``, the autoencoder preset):

1. a reference map from image A along a straight path north through the centre, as long as
   the image allows for the camera's footprint, the +-4 m window and the simulator's margins
   (on a 128 m LEVIR-CD tile: x = 64 m, y = 28 -> 100 m, as `BASELINES.md`);
2. the encoder trained on that map (`geonav.map_train.train_map`, same-date calibration
   included);
3. simulated flights along the path, from 4.5 m after its start to 4.5 m before its end
   (so that every window is whole), rendered as the orthophotos are (sensor effects on, no
   relighting): from image B co-registered onto A (across dates), from image B as it ships
   (across dates, the pair's own registration) and from image A (the same date);
4. the localizer alone on every frame (`replay.runs.localize`, windows centred on the truth
   as in the paper), and its metrics;
5. with `navigate` (the default), the navigator online on the co-registered flight over B
   (fix covariance under the cross-date scale below) and on the flight over A (the map's
   own calibration): the windows then follow the graph's prediction, not the truth.

Co-registration: two dates of a place are seldom registered to the pixel (on LEVIR-CD, B
lies up to 3 px, 1.5 m, off A). A flight over B whose truth is taken in B's own frame then
charges that offset to the localizer, which can only ever find where B's ground lies in A.
So B is first registered onto A by phase correlation of the whole images (`coregister`, an
estimate independent of the encoders), its world file shifted by the result, and the
flight over that copy is the headline; the flight over B as it ships is reported beside it.
The two images of a pair are taken to share one pixel grid, as LEVIR-CD's do (B's own
world file, where it has one, is shifted by the pixels found).

Reported, per place and pooled over all places: the shift of B onto A, the share of frames
with an accepted fix,
the RMSE of the accepted fixes, and their mean NEES under two calibrations of the fix
covariance: the map's own (same date, relit views) and a cross-date scale fitted, for each
place, on the accepted fixes of the *other* places (leave one place out), which is stored in
that map's manifest under ``calibration.cross_date``. Files: ``OUT/cross_date.json``,
``OUT/report.md`` and, per place, the maps, flights and runs.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from geonav.errors import InputError
from geonav.evaluate import chi2_band_95, json_safe
from geonav.files import atomic_file
from geonav.localize.config import LocalizerConfig
from replay.runs.image_pairs import coregister, find_pairs, local_ortho, pair_path, read_gray

logger = logging.getLogger(__name__)

ENCODERS = ("ae", "pca")


REPORT = "report.md"


RESULTS = "cross_date.json"


WINDOW_HALF_M = LocalizerConfig().window_half_m
"""The localizer's window half length [m]."""


def _localize(map_dir: Path, flight: Path, out: Path) -> dict[str, Any]:
    from replay.runs.localize import localize_flight
    from replay.runs.report import evaluate_run

    run = localize_flight(map_dir, flight, out, overwrite=True)
    return evaluate_run(run, flight, plots=False)


def _summary(m: dict[str, Any], cov_scale: float) -> dict[str, Any]:
    nees_raw = float(m.get("localizer_nees_mean", math.nan))
    return {
        "frames": int(m["frames"]),
        "accepted": int(m["localizer_accepted"]),
        "success_rate": float(m["localizer_success_rate"]),
        "rmse_m": float(m["localizer_rmse_horizontal_m"]),
        "rmse_along_m": float(m["localizer_rmse_along_m"]),
        "rmse_cross_m": float(m["localizer_rmse_cross_m"]),
        "median_ms": float(m.get("per_frame_ms_median", math.nan)),
        "nees_raw": nees_raw,
        "nees_same_date_calibration": nees_raw / cov_scale,
    }


def _pooled(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = sum(r["frames"] for r in rows)
    acc = sum(r["accepted"] for r in rows)
    sq = sum(r["accepted"] * r["rmse_m"] ** 2 for r in rows if r["accepted"])
    out = {
        "frames": n,
        "accepted": acc,
        "success_rate": acc / n if n else math.nan,
        "rmse_m": math.sqrt(sq / acc) if acc else math.nan,
    }
    for k in ("nees_same_date_calibration", "nees_cross_date_calibration"):
        if all(k in r for r in rows) and acc:
            out[k] = sum(r["accepted"] * r[k] for r in rows if r["accepted"]) / acc
    return out


def _navigate(map_dir: Path, flight: Path, out: Path, cov_scale: float | None) -> dict[str, Any]:
    """The navigator online on one flight; the figures of its metrics.json."""
    from geonav.nav.navigator import NavigatorConfig
    from replay.runs.nav import nav_flight

    ok = cov_scale is None or (math.isfinite(cov_scale) and cov_scale > 0)
    cfg = NavigatorConfig(cov_scale=cov_scale if ok else None)
    run = nav_flight(map_dir, flight, out, config=cfg, overwrite=True)
    m = json.loads((run / "metrics.json").read_text())
    return {
        "frames": int(m["frames"]),
        "frames_with_pose": int(m["frames_with_pose"]),
        "fixes_used": int(m["fixes_used"]),
        "rmse_m": float(m["rmse_horizontal_m"]),
        "rmse_yaw_deg": float(m["rmse_yaw_deg"]),
        "nees_mean": float(m["nees_mean"]) if m.get("nees_mean") is not None else math.nan,
        "cov_scale": cov_scale,
    }


def _pooled_nav(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = sum(r["frames"] for r in rows)
    return {
        "frames": n,
        "fixes_used": sum(r["fixes_used"] for r in rows),
        "rmse_m": math.sqrt(sum(r["frames"] * r["rmse_m"] ** 2 for r in rows) / n)
        if n
        else math.nan,
        "nees_mean": sum(r["frames"] * r["nees_mean"] for r in rows) / n if n else math.nan,
    }


def leave_one_out_scales(nees_raw: list[float], accepted: list[int]) -> list[float]:
    """Per place, the covariance scale that makes the other places' pooled NEES 2.

    Args:
        nees_raw: Each place's mean NEES of its accepted fixes under the raw covariance.
        accepted: Each place's number of accepted fixes.

    Returns:
        One scale per place (NaN where the other places have no accepted fix).
    """
    out = []
    for i in range(len(nees_raw)):
        num = sum(a * e for j, (e, a) in enumerate(zip(nees_raw, accepted, strict=True)) if j != i)
        den = sum(a for j, a in enumerate(accepted) if j != i)
        out.append(num / den / 2.0 if den and math.isfinite(num) else math.nan)
    return out


def evaluate_pairs(
    root: Path | str,
    out: Path | str,
    encoders: tuple[str, ...] = ENCODERS,
    preset: str = "cpu",
    epochs: int | None = None,
    gsd_m: float = 0.5,
    seed: int = 0,
    calibration_views: int = 300,
    input_norm: str | None = None,
    code_dim: int | None = None,
    select: str = "retrieval",
    navigate: bool = True,
    progress: bool = False,
) -> dict[str, Any]:
    """Maps from A, flights from B (and from A), for every pair of `root`; see the module.

    Args:
        root: Folder with ``A/`` and ``B/``.
        out: Output folder (created; an existing one is reused, its runs replaced).
        encoders: Which encoders to train: ``ae`` and/or ``pca``.
        preset: Autoencoder preset (`geonav.codes.autoencoder.PRESETS`).
        epochs: Override the preset's epochs.
        gsd_m: Pixel size of images without a world file [m].
        seed: Seed of the flights.
        calibration_views: Views of each map's same-date calibration.
        input_norm: Every encoder's input preprocessing (`geonav.codes.encoder.INPUT_NORMS`);
            None: each one's default.
        code_dim: Every encoder's code length; None: each one's default.
        select: How the autoencoder's checkpoint is chosen (`geonav.map_train.train_map`).
        navigate: Also navigate (online) the flights over B and over A.
        progress: Show progress bars.

    Returns:
        The results, as written to ``OUT/cross_date.json``.
    """
    from tqdm import tqdm

    from geonav.imaging.camera import NadirCamera
    from geonav.localize.calibration_store import store_cross_date_scale, stored_calibration
    from geonav.map_train import train_map
    from geonav.refmap.store import ReferenceMap, build_map
    from replay.sim.flight import SimConfig, simulate_flight
    from replay.sim.trajectory import TrajectoryConfig

    for e in encoders:
        if e not in ENCODERS:
            raise InputError(f"--encoders: expected some of {ENCODERS}, got {e!r}")
    if not (math.isfinite(gsd_m) and gsd_m > 0):
        raise InputError(f"--gsd: expected a positive pixel size in metres, got {gsd_m}")
    pairs = find_pairs(root)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    places: dict[str, Any] = {}
    t_start = time.perf_counter()
    for pair in tqdm(pairs, desc="pairs", unit="pair", disable=not progress):
        work = out / pair.name
        img_a, img_b = read_gray(pair.a), read_gray(pair.b)
        if img_a.shape != img_b.shape:
            raise InputError(
                f"{pair.b}: {img_b.shape[::-1]} px, but {pair.a} is {img_a.shape[::-1]}"
            )
        shift = coregister(img_a, img_b)
        a, size_m = local_ortho(pair.a, work / f"A{pair.a.suffix.lower()}", gsd_m)
        b_raw, size_b = local_ortho(pair.b, work / f"B_shipped{pair.b.suffix.lower()}", gsd_m)
        b, _ = local_ortho(pair.b, work / f"B{pair.b.suffix.lower()}", gsd_m, shift[:2])
        if not np.allclose(size_m, size_b, rtol=0.02):
            raise InputError(f"{pair.b}: covers {size_b} m, but {pair.a} covers {size_m} m")
        ends = pair_path(size_m, NadirCamera().footprint_m(40.0))
        path_csv = work / "path.csv"
        path_csv.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in ends.tolist()))
        px_m = size_m[0] / img_a.shape[1], size_m[1] / img_a.shape[0]
        place: dict[str, Any] = {
            "path_world_xy": ends.tolist(),
            "size_m": list(size_m),
            "coregistration_px": [shift[0], shift[1]],
            "coregistration_m": math.hypot(shift[0] * px_m[0], shift[1] * px_m[1]),
            "coregistration_response": shift[2],
        }
        flights: dict[str, Path] = {}
        for enc in encoders:
            t0 = time.perf_counter()
            map_dir = build_map(a, path_csv, work / f"map_{enc}", overwrite=True)
            train_map(
                map_dir,
                encoder_kind=enc,
                preset=preset,
                epochs=epochs,
                workdir=work / f"map_{enc}.train",
                calibration_views=calibration_views,
                input_norm=input_norm,
                code_dim=code_dim,
                select=select,
            )
            train_s = time.perf_counter() - t0
            if not flights:  # the same flights for every encoder
                length = float(np.hypot(*(ends[1] - ends[0])))
                traj = TrajectoryConfig(  # full windows: no fix rejected at a path end
                    start_station_m=WINDOW_HALF_M + 0.5, end_station_m=length - WINDOW_HALF_M - 0.5
                )
                for side, live in (("B", b), ("B_shipped", b_raw), ("A", None)):
                    cfg = SimConfig(trajectory=traj, condition=None, seed=seed)
                    flights[side] = simulate_flight(
                        map_dir, work / f"flight_{side}", cfg, live_ortho=live, overwrite=True
                    )
            m = ReferenceMap.open(map_dir)
            try:
                cal = stored_calibration(m)
            finally:
                m.close()
            scale = cal.cov_scale if cal is not None else 1.0
            res: dict[str, Any] = {"train_s": round(train_s, 1), "same_date_cov_scale": scale}
            sides = (
                ("B", "cross_date"),
                ("B_shipped", "cross_date_as_shipped"),
                ("A", "same_date"),
            )
            for side, key in sides:
                metrics = _localize(map_dir, flights[side], work / f"localize_{enc}_{side}")
                res[key] = _summary(metrics, scale)
            place[enc] = res
        places[pair.name] = place
        logger.info("%s: %s", pair.name, {e: place[e]["cross_date"]["rmse_m"] for e in encoders})
    names = list(places)
    result: dict[str, Any] = {
        "bench": "cross_date",
        "pairs": str(Path(root)),
        "encoders": list(encoders),
        "preset": preset,
        "input_norm": input_norm,
        "code_dim": code_dim,
        "select": select,
        "places": places,
        "overall": {},
    }
    for enc in encoders:
        rows = [places[n][enc]["cross_date"] for n in names]
        scales = leave_one_out_scales([r["nees_raw"] for r in rows], [r["accepted"] for r in rows])
        for n, r, s in zip(names, rows, scales, strict=True):
            r["cross_date_cov_scale"] = s
            r["nees_cross_date_calibration"] = r["nees_raw"] / s if s > 0 else math.nan
            store_cross_date_scale(out / n / f"map_{enc}", s, [o for o in names if o != n])
        pooled = _pooled(rows)
        pooled["nees_band95"] = list(chi2_band_95(2, max(1, pooled["accepted"])))
        if navigate:
            for n, s in zip(names, scales, strict=True):
                work = out / n
                nav_sides: tuple[tuple[str, str, float | None], ...] = (
                    ("B", "nav_cross_date", s),
                    ("A", "nav_same_date", None),
                )
                for side, key, nav_scale in nav_sides:
                    places[n][enc][key] = _navigate(
                        work / f"map_{enc}",
                        work / f"flight_{side}",
                        work / f"nav_{enc}_{side}",
                        nav_scale,
                    )
        result["overall"][enc] = {
            "cross_date": pooled,
            "cross_date_as_shipped": _pooled(
                [places[n][enc]["cross_date_as_shipped"] for n in names]
            ),
            "same_date": _pooled([places[n][enc]["same_date"] for n in names]),
        }
        if navigate:
            for key in ("nav_cross_date", "nav_same_date"):
                result["overall"][enc][key] = _pooled_nav([places[n][enc][key] for n in names])
    result["total_s"] = round(time.perf_counter() - t_start, 1)
    with atomic_file(out / RESULTS) as tmp:
        tmp.write_text(json.dumps(json_safe(result), indent=2) + "\n")
    with atomic_file(out / REPORT) as tmp:
        tmp.write_text(report_markdown(result))
    return result


def _f(v: Any, digits: int = 2, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{100 * v:.1f}" if pct else f"{v:.{digits}f}"


def report_markdown(result: dict[str, Any]) -> str:
    """The per-place and overall table of `evaluate_pairs`' results."""
    lines = [
        "# Across dates: map from A, flight from B",
        "",
        f"Pairs: `{result['pairs']}`; autoencoder preset `{result['preset']}`. Localizer "
        "alone, windows centred on the truth; success = frames with an accepted fix; "
        "RMSE and NEES over the accepted fixes. Across dates: B co-registered onto A by "
        "phase correlation (the shift in px, and its length in m), and B as it ships "
        "(its RMSE includes the pair's misregistration). NEES under the map's own "
        "(same-date) calibration and under the cross-date scale fitted on the other places.",
        "",
        "| place | encoder | B onto A px | success % | RMSE m | along m | cross m "
        "| NEES same-date cal. | NEES cross-date cal. | as shipped: success % | as shipped: "
        "RMSE m | same date: success % | same date: RMSE m |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, place in result["places"].items():
        dx, dy = place.get("coregistration_px", (math.nan, math.nan))
        for enc in result["encoders"]:
            c, s = place[enc]["cross_date"], place[enc]["same_date"]
            r = place[enc].get("cross_date_as_shipped", {})
            lines.append(
                f"| {name} | {enc} | {dx:+.1f}, {dy:+.1f} ({_f(place.get('coregistration_m'))} m) "
                f"| {_f(c['success_rate'], pct=True)} | {_f(c['rmse_m'])} "
                f"| {_f(c['rmse_along_m'])} | {_f(c['rmse_cross_m'])} "
                f"| {_f(c['nees_same_date_calibration'])} "
                f"| {_f(c.get('nees_cross_date_calibration'))} "
                f"| {_f(r.get('success_rate'), pct=True)} | {_f(r.get('rmse_m'))} "
                f"| {_f(s['success_rate'], pct=True)} | {_f(s['rmse_m'])} |"
            )
    for enc in result["encoders"]:
        o = result["overall"][enc]
        c, s, r = o["cross_date"], o["same_date"], o.get("cross_date_as_shipped", {})
        lines.append(
            f"| **all** | {enc} | | {_f(c['success_rate'], pct=True)} | {_f(c['rmse_m'])} | | "
            f"| {_f(c.get('nees_same_date_calibration'))} "
            f"| {_f(c.get('nees_cross_date_calibration'))} "
            f"| {_f(r.get('success_rate'), pct=True)} | {_f(r.get('rmse_m'))} "
            f"| {_f(s['success_rate'], pct=True)} | {_f(s['rmse_m'])} |"
        )
    band = next(iter(result["overall"].values()))["cross_date"].get("nees_band95")
    if band:
        lines += ["", f"95% band of the pooled NEES: {band[0]:.2f} - {band[1]:.2f}."]
    if any("nav_cross_date" in o for o in result["overall"].values()):
        lines += [
            "",
            "Navigation online (`geonav nav`; windows follow the graph's prediction): the "
            "fused position's RMSE and mean NEES over every frame, and the share of frames "
            "whose fix the graph used. Across dates under the cross-date scale, the same date "
            "under the map's own calibration.",
            "",
            "| place | encoder | across dates: RMSE m | NEES | fixes used % "
            "| same date: RMSE m | NEES | fixes used % |",
            "|---|---|---|---|---|---|---|---|",
        ]
        rows = [(n, p) for n, p in result["places"].items()] + [("**all**", None)]
        for name, place in rows:
            for enc in result["encoders"]:
                src = result["overall"][enc] if place is None else place[enc]
                if "nav_cross_date" not in src:
                    continue
                c, s = src["nav_cross_date"], src["nav_same_date"]
                lines.append(
                    f"| {name} | {enc} | {_f(c['rmse_m'])} | {_f(c['nees_mean'])} "
                    f"| {_f(c['fixes_used'] / c['frames'], pct=True)} | {_f(s['rmse_m'])} "
                    f"| {_f(s['nees_mean'])} | {_f(s['fixes_used'] / s['frames'], pct=True)} |"
                )
    return "\n".join(lines) + "\n"
