"""Across dates: a map from one image of a place, flights from another, for every pair.

`geonav eval --pairs DIR` runs this on a folder laid out as LEVIR-CD is, ``DIR/A/NAME`` and
``DIR/B/NAME``, or as SZTAKI AirChange is, ``DIR/PLACE/im1.png`` (A, the older date) and
``im2.png`` (B): the same place on two dates (PNG, JPEG, BMP or TIFF). Each pair is taken as
a local metric frame (x east from the left edge, y north from the bottom edge) at
`--gsd` metres per pixel, unless the image has a world file beside it. For each pair and
each encoder (``pca``, the baseline, and ``ae``, the autoencoder preset):

1. a reference map from image A, at `altitude_m` with the grid's `spacing_m` and
   `lateral_m`, along a straight path through the centre, north or east, whichever is the
   longer that the image allows for the camera's footprint, the grid, the +-4 m window and
   the simulator's margins (on a 128 m LEVIR-CD tile at 40 m: x = 64 m, y = 28 -> 100 m, as
   `BASELINES.md`; on a 1428 x 960 m SZTAKI image at 300 m, +-10 m of grid: east,
   x = 158 -> 1270 m, y = 480 m);
2. the encoder trained on that map (`geonav.map_train.train_map`, same-date calibration
   included);
3. simulated flights along the path, from 4.5 m after its start to 4.5 m before its end
   (so that every window is whole), rendered as the orthophotos are (sensor effects on, no
   relighting): from image B co-registered onto A (across dates), from image B as it ships
   (across dates, the pair's own registration) and from image A (the same date); with the
   ``wrong_map`` navigation, also from the next place's image B along this place's path;
4. the localizer alone on every frame (`replay.runs.localize`, windows centred on the truth
   as in the paper), and its metrics;
5. with `navigate` (by default ``none`` and ``start``), the navigator online on the
   co-registered flight over B (fix covariance under the cross-date scale below) without
   and with a start pose, on a flight over the wrong map, and on the flight over A (the
   map's own calibration): the windows then follow the graph's prediction, not the truth
   (`replay.runs.cross_date_nav`).

Co-registration: two dates of a place are seldom registered to the pixel (on LEVIR-CD, B
lies up to 3 px, 1.5 m, off A). A flight over B whose truth is taken in B's own frame then
charges that offset to the localizer, which can only ever find where B's ground lies in A.
So B is first registered onto A by phase correlation of the whole images (`coregister`, an
estimate independent of the encoders), its world file shifted by the result, and the
flight over that copy is the headline; the flight over B as it ships is reported beside it.
The two images of a pair are taken to share one pixel grid, as LEVIR-CD's do (B's own
world file, where it has one, is shifted by the pixels found).

Reported, per place and pooled over all places: the shift of B onto A, the share of frames
with an accepted fix, the RMSE of the accepted fixes, and their mean NEES under two
calibrations of the fix covariance: the map's own (same date, relit views) and a cross-date
scale fitted, for each place, on the accepted fixes of the *other* places (leave one place
out). That scale, with the correlation of the other places' fix errors along their flights
(`replay.runs.cross_date_fit`), is the place's cross-date error model, stored in its map's
manifest under ``calibration.cross_date``, under which its flights across dates are
navigated; and each navigation's figures
(`replay.runs.cross_date_nav.pooled_navigation`). Files: ``OUT/cross_date.json``,
``OUT/report.md`` and, per place, the maps, flights and runs.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from geonav.errors import InputError
from geonav.evaluate import chi2_band_95, json_safe
from geonav.files import atomic_file
from geonav.localize.config import LocalizerConfig
from geonav.localize.cross_date_model import CrossDateModel
from replay.runs.cross_date_fit import (
    leave_one_out_models,
    leave_one_out_scales,
    place_runs,
    true_map_scores,
    wrong_map_scores,
)
from replay.runs.cross_date_nav import (
    check_kinds,
    nav_report_lines,
    navigate_places,
    start_offsets_m,
)
from replay.runs.image_pairs import (
    find_pairs,
    foreign_ortho,
    local_ortho,
    pair_path,
    read_gray,
    registered_orthos,
)
from replay.runs.report import fmt

logger = logging.getLogger(__name__)

ENCODERS = ("ae", "pca")


REPORT = "report.md"


RESULTS = "cross_date.json"


def localize_metrics(map_dir: Path, flight: Path, out: Path) -> dict[str, Any]:
    """The localizer alone on a flight (windows on the truth) into `out`; its metrics."""
    from replay.runs.localize import localize_flight
    from replay.runs.report import evaluate_run

    run = localize_flight(map_dir, flight, out, overwrite=True)
    return evaluate_run(run, flight, plots=False)


def localizer_summary(m: dict[str, Any], cov_scale: float) -> dict[str, Any]:
    """A localizer run's figures, its NEES raw and under a covariance scale."""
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


def _navigate_kinds(navigate: bool | tuple[str, ...]) -> tuple[str, ...]:
    if navigate is True:
        return DEFAULT_NAV
    if navigate is False:
        return ()
    return check_kinds(navigate)


DEFAULT_NAV = ("none", "start")
"""The navigations of the flights over B run by default (`replay.runs.cross_date_nav`)."""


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
    navigate: bool | tuple[str, ...] = DEFAULT_NAV,
    altitude_m: float = 40.0,
    spacing_m: float = 0.5,
    lateral_m: float = 5.0,
    max_pairs: int | None = None,
    place_names: tuple[str, ...] | None = None,
    cruise_speed_mps: float | None = None,
    max_path_m: float | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Maps from A, flights from B (and from A), for every pair of `root`; see the module.

    Args:
        root: Folder with ``A/`` and ``B/``, or with ``PLACE/im1.png`` and ``im2.png``.
        out: Output folder (created; an existing one is reused, its runs replaced).
        encoders: Which encoders to train: ``ae`` and/or ``pca``.
        preset: Autoencoder preset (`geonav.codes.autoencoder.PRESETS`).
        epochs: Override the preset's epochs.
        gsd_m: Pixel size of images without a world file [m].
        seed: Seed of the flights and of the claimed starts' displacements.
        calibration_views: Views of each map's same-date calibration.
        input_norm: Every encoder's input preprocessing (`geonav.codes.encoder.INPUT_NORMS`);
            None: each one's default.
        code_dim: Every encoder's code length; None: each one's default.
        select: How the autoencoder's checkpoint is chosen (`geonav.map_train.train_map`).
        navigate: Which navigations of the flights across dates to run online, some of
            `replay.runs.cross_date_nav.NAV_KINDS` (``none``: no start pose; ``start``: a
            start pose +-10 m; ``wrong_map``: the next place's B over this place's map, with
            a start pose; it needs two places); the flight over A is navigated whenever one
            is. True: the default kinds; False or (): none.
        altitude_m: Flight altitude above the ground, of the maps and the flights [m].
        spacing_m: The reference grid's step along and across the path [m].
        lateral_m: The reference grid's largest lateral offset on either side [m].
        max_pairs: Only the first this many pairs (in name order, of `place_names`).
        place_names: Only the pairs of these names; None: all.
        cruise_speed_mps: The flights' cruise speed [m/s]; None: the simulator's.
        max_path_m: Fly at most this much of each path (from its start) [m]; None: all.
        progress: Show progress bars.

    Returns:
        The results, as written to ``OUT/cross_date.json``.
    """
    from tqdm import tqdm

    from geonav.imaging.camera import NadirCamera
    from geonav.localize.calibration_store import stored_calibration
    from geonav.map_train import train_map
    from geonav.refmap.grid import GridConfig
    from geonav.refmap.store import ReferenceMap, build_map
    from replay.sim.flight import SimConfig, simulate_flight
    from replay.sim.trajectory import TrajectoryConfig

    for e in encoders:
        if e not in ENCODERS:
            raise InputError(f"--encoders: expected some of {ENCODERS}, got {e!r}")
    if not (math.isfinite(gsd_m) and gsd_m > 0):
        raise InputError(f"--gsd: expected a positive pixel size in metres, got {gsd_m}")
    if not (math.isfinite(altitude_m) and altitude_m > 0):
        raise InputError(f"--altitude: expected a positive height in metres, got {altitude_m}")
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise InputError(f"--spacing: expected a positive step in metres, got {spacing_m}")
    if not (math.isfinite(lateral_m) and lateral_m >= 0):
        raise InputError(f"--lateral: expected a lateral extent >= 0 m, got {lateral_m}")
    if max_pairs is not None and max_pairs < 1:
        raise InputError(f"--places: expected a number of pairs >= 1, got {max_pairs}")
    kinds = _navigate_kinds(navigate)
    grid = GridConfig(spacing_m=spacing_m, lateral_m=lateral_m)
    footprint = NadirCamera().footprint_m(altitude_m)
    pairs = find_pairs(root, place_names)[:max_pairs]
    wrong_map = "wrong_map" in kinds and len(pairs) >= 2
    if "wrong_map" in kinds and not wrong_map:
        logger.warning("%s: one pair only, no flight over the wrong map", root)
        kinds = tuple(k for k in kinds if k != "wrong_map")
    (out := Path(out)).mkdir(parents=True, exist_ok=True)
    places: dict[str, Any] = {}
    t_start = time.perf_counter()
    for k, pair in enumerate(tqdm(pairs, desc="pairs", unit="pair", disable=not progress)):
        work = out / pair.name
        a, b, size_m, shift = registered_orthos(pair, work, gsd_m)
        b_raw, size_b = local_ortho(pair.b, work / f"B_shipped{pair.b.suffix.lower()}", gsd_m)
        img_a = read_gray(pair.a)
        if not np.allclose(size_m, size_b, rtol=0.02):
            raise InputError(f"{pair.b}: covers {size_b} m, but {pair.a} covers {size_m} m")
        live: list[tuple[str, Path | None]] = [("B", b), ("B_shipped", b_raw), ("A", None)]
        if wrong_map:
            other = pairs[(k + 1) % len(pairs)].b
            wrong = work / f"B_wrong_map{other.suffix.lower()}"
            live.append(("wrong_map", foreign_ortho(other, a, wrong)))
        ends = pair_path(size_m, footprint, lateral_m, source=pair.a)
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
        if wrong_map:
            place["wrong_map_source"] = pairs[(k + 1) % len(pairs)].name
        flights: dict[str, Path] = {}
        for enc in encoders:
            t0 = time.perf_counter()
            map_dir = build_map(
                a, path_csv, work / f"map_{enc}", altitude_m, grid_config=grid, overwrite=True
            )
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
                # full windows (the localizer's, scaled to the map): no fix rejected at an end
                half = LocalizerConfig().for_map(altitude_m, spacing_m).window_half_m
                end = length - half - 0.5
                if max_path_m is not None:
                    end = min(end, half + 0.5 + max_path_m)
                traj = TrajectoryConfig(
                    altitude_m=altitude_m, start_station_m=half + 0.5, end_station_m=end
                )
                if cruise_speed_mps is not None:
                    traj = replace(traj, cruise_speed_mps=cruise_speed_mps)
                for side, ortho in live:
                    cfg = SimConfig(trajectory=traj, condition=None, seed=seed)
                    flights[side] = simulate_flight(
                        map_dir, work / f"flight_{side}", cfg, live_ortho=ortho, overwrite=True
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
                metrics = localize_metrics(map_dir, flights[side], work / f"localize_{enc}_{side}")
                res[key] = localizer_summary(metrics, scale)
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
        "altitude_m": altitude_m,
        "grid": grid.to_dict(),
        "navigate": list(kinds),
        "seed": seed,
        "places": places,
        "overall": {},
    }
    offsets = start_offsets_m(seed, len(names))
    for enc in encoders:
        rows = [places[n][enc]["cross_date"] for n in names]
        models = fit_models(out, enc, names, rows, altitude_m, spacing_m)
        pooled = _pooled(rows)
        pooled["nees_band95"] = list(chi2_band_95(2, max(1, pooled["accepted"])))
        overall: dict[str, Any] = {
            "cross_date": pooled,
            "cross_date_as_shipped": _pooled(
                [places[n][enc]["cross_date_as_shipped"] for n in names]
            ),
            "same_date": _pooled([places[n][enc]["same_date"] for n in names]),
        }
        if kinds:
            navigate_places(out, enc, names, models, offsets, kinds, places, overall)
        result["overall"][enc] = overall
    result["total_s"] = round(time.perf_counter() - t_start, 1)
    with atomic_file(out / RESULTS) as tmp:
        tmp.write_text(json.dumps(json_safe(result), indent=2) + "\n")
    with atomic_file(out / REPORT) as tmp:
        tmp.write_text(report_markdown(result))
    return result


def fit_models(
    out: Path,
    enc: str,
    names: list[str],
    rows: list[dict[str, Any]],
    altitude_m: float,
    spacing_m: float,
) -> list[CrossDateModel | None]:
    """Each place's cross-date model, fitted on the other places, stored with its map.

    The scale from the places' NEES (`leave_one_out_scales`), the correlation from their
    runs across dates (``OUT/PLACE/localize_ENC_B``, `leave_one_out_models`), the null
    margin from those runs and flights over the wrong map (`true_map_scores`,
    `wrong_map_scores`); `rows` (each place's ``cross_date`` figures) get its figures.
    """
    from geonav.localize.calibration_store import store_cross_date_model

    scales = leave_one_out_scales([r["nees_raw"] for r in rows], [r["accepted"] for r in rows])
    runs = [place_runs(out / n / f"localize_{enc}_B", out / n / "flight_B") for n in names]
    wrong = true = None
    if all((out / n / "flight_wrong_map").is_dir() for n in names) and len(names) >= 2:
        d = [(out / n / f"map_{enc}", out / n) for n in names]
        wrong = [wrong_map_scores(m, p / "flight_wrong_map") for m, p in d]
        true = [true_map_scores(m, p / f"localize_{enc}_B") for m, p in d]
    models = leave_one_out_models(runs, scales, names, altitude_m, spacing_m, wrong, true)
    for n, r, s, model in zip(names, rows, scales, models, strict=True):
        r["cross_date_cov_scale"] = s
        r["nees_cross_date_calibration"] = r["nees_raw"] / s if s > 0 else math.nan
        if model is not None:
            for k in ("coloured_fraction", "decorrelation_per_m", "null_margin", "bias_sigma_m"):
                r[f"cross_date_{k}"] = getattr(model, k)
        store_cross_date_model(out / n / f"map_{enc}", model)
    return models


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def renavigate(out: Path | str) -> dict[str, Any]:
    """Navigate again, with the current navigator, the maps and flights a kept run left.

    `out` is a folder `evaluate_pairs` wrote (with its maps and flights): the same places,
    cross-date scales, claimed starts and kinds of navigation; ``cross_date.json`` and
    ``report.md`` are rewritten with the new navigations (the localizer-alone figures
    stay those of the run).
    """
    out = Path(out)
    try:
        result = json.loads((out / RESULTS).read_text())
    except (OSError, ValueError) as exc:
        msg = f"{out / RESULTS}: not a readable result of geonav eval --pairs ({exc})"
        raise InputError(msg) from None
    names = list(result["places"])
    kinds = tuple(result.get("navigate") or ())
    if not kinds:
        raise InputError(f"{out / RESULTS}: the run navigated nothing")
    offsets = start_offsets_m(int(result.get("seed", 0)), len(names))
    altitude = float(result["altitude_m"])
    spacing = float(result["grid"]["spacing_m"])
    for enc in result["encoders"]:
        rows = [result["places"][n][enc]["cross_date"] for n in names]
        models = fit_models(out, enc, names, rows, altitude, spacing)
        overall = result["overall"][enc]
        navigate_places(out, enc, names, models, offsets, kinds, result["places"], overall)
    with atomic_file(out / RESULTS) as tmp:
        tmp.write_text(json.dumps(json_safe(result), indent=2) + "\n")
    with atomic_file(out / REPORT) as tmp:
        tmp.write_text(report_markdown(result))
    return result


def _geometry(result: dict[str, Any]) -> str:
    alt, grid = result.get("altitude_m"), result.get("grid")
    if alt is None or not grid:
        return ""
    return (
        f" Flown at {alt:g} m over a grid of {grid['spacing_m']:g} m steps out to "
        f"+-{grid['lateral_m']:g} m."
    )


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
        "(same-date) calibration and under the cross-date scale fitted on the other places."
        + _geometry(result),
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
                f"| {name} | {enc} | {dx:+.1f}, {dy:+.1f} ({fmt(place.get('coregistration_m'))} m) "
                f"| {fmt(c['success_rate'], '.1f', 100.0)} | {fmt(c['rmse_m'])} "
                f"| {fmt(c['rmse_along_m'])} | {fmt(c['rmse_cross_m'])} "
                f"| {fmt(c['nees_same_date_calibration'])} "
                f"| {fmt(c.get('nees_cross_date_calibration'))} "
                f"| {fmt(r.get('success_rate'), '.1f', 100.0)} | {fmt(r.get('rmse_m'))} "
                f"| {fmt(s['success_rate'], '.1f', 100.0)} | {fmt(s['rmse_m'])} |"
            )
    for enc in result["encoders"]:
        o = result["overall"][enc]
        c, s, r = o["cross_date"], o["same_date"], o.get("cross_date_as_shipped", {})
        lines.append(
            f"| **all** | {enc} | | {fmt(c['success_rate'], '.1f', 100.0)} "
            f"| {fmt(c['rmse_m'])} | | "
            f"| {fmt(c.get('nees_same_date_calibration'))} "
            f"| {fmt(c.get('nees_cross_date_calibration'))} "
            f"| {fmt(r.get('success_rate'), '.1f', 100.0)} | {fmt(r.get('rmse_m'))} "
            f"| {fmt(s['success_rate'], '.1f', 100.0)} | {fmt(s['rmse_m'])} |"
        )
    band = next(iter(result["overall"].values()))["cross_date"].get("nees_band95")
    if band:
        lines += ["", f"95% band of the pooled NEES: {band[0]:.2f} - {band[1]:.2f}."]
    lines += nav_report_lines(result)
    return "\n".join(lines) + "\n"
