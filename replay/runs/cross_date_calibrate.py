"""A map's cross-date fix error model, fitted on other places with the map's own recipe.

A map flown years after its imagery was taken needs a fix error model measured across
dates, and its own place cannot give one (the flight's truth is what is sought). This
fits one on *other* places, each a pair of orthophotos of two dates (A, the older, as
the map's; B, the newer, as the flight's), for one map as it is:

1. a reference map of the place from A, with the map's camera, altitude and grid, along
   the place's path, its encoder fitted on it as the map's was (`training_recipe`: the
   same kind, preprocessing and code length; an encoder fitted on one place does not
   serve another, measured on LEVIR-CD in docs/results.md section 23);
2. a simulated flight along the path over B (from its window's half-width after the
   path's start to as much before its end, so that every window is whole);
3. the localizer alone on every frame, windows on the truth (`replay.runs.localize`).

Fitted over every place's accepted fixes together (`fit_pooled_model`): the covariance
scale that makes their pooled NEES 2, the coloured fraction and decorrelation of their
errors along the flight and the maps' registration error
(`geonav.localize.cross_date_model`). `calibrate_cross_date` stores the model in the map's
manifest under ``calibration.cross_date`` with the places' names, for ``geonav nav
--calibration cross-date``; the same-date calibration stays. The null margin is not fitted
here (no flights over a wrong map): the map's own stands.

The places come from image pairs laid out as `geonav eval --pairs` takes them
(`pair_places`: B co-registered onto A) or, in `geonav demo`, from the procedural world's
other dates at other seeds (`replay.runs.demo.procedural_places`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geonav.errors import InputError
from geonav.localize.config import LocalizerConfig, map_scale
from geonav.localize.cross_date_model import (
    CROSS_DATE_MAX_LAG_M,
    CrossDateModel,
    Run,
    fit_cross_date_model,
    fit_map_bias,
)

logger = logging.getLogger(__name__)

FEW_PLACES = 5
"""Under this many places with accepted fixes the model is fitted with a warning: on three
of LEVIR-CD's places its registration error came out 0.13 m under that of another draw
of their flights (docs/results.md section 23)."""


@dataclass(frozen=True)
class Place:
    """One place on two dates, with a planned path over it."""

    name: str
    ortho_a: Path
    """The older date: the place's map is built from it."""
    ortho_b: Path
    """The newer date: the flight sees it."""
    path: Path
    """The planned path (CSV in the orthophotos' CRS, or any format `geonav map build` reads)."""


def training_recipe(map_dir: Path | str) -> dict[str, Any]:
    """How a map's encoder was fitted, as `geonav.map_train.train_map`'s arguments.

    The encoder kind, code length and dtype, input preprocessing and, for the autoencoder,
    its preset and epochs, as the map's manifest records them.

    Raises:
        InputError: The map has no codes.
    """
    from geonav.refmap.store import ReferenceMap

    refmap = ReferenceMap.open(map_dir)
    try:
        if not refmap.has_codes:
            raise InputError(f"{map_dir}: the map has no codes; run geonav map train first")
        enc = dict(refmap.manifest["encoder"])
        dtype = str(refmap.manifest["codes"]["dtype"])
    finally:
        refmap.close()
    recipe: dict[str, Any] = {
        "encoder_kind": enc["kind"],
        "code_dim": int(enc["code_dim"]),
        "code_dtype": dtype,
    }
    if enc["kind"] == "pca":
        recipe["input_norm"] = enc.get("input_norm")
    else:
        cfg = enc.get("config") or {}
        recipe.update(
            preset=enc.get("preset", "cpu"),
            epochs=cfg.get("epochs"),
            input_norm=cfg.get("input_norm"),
        )
    return recipe


def fit_pooled_model(
    runs: list[tuple[Run, float]],
    nees_raw: list[float],
    accepted: list[int],
    names: list[str],
    altitude_m: float,
    spacing_m: float,
) -> CrossDateModel:
    """The cross-date model fitted on all the places' runs together.

    Args:
        runs: Each place's fix errors and variances along and cross track under the raw
            covariance, and its step between frames (`replay.runs.cross_date_fit.place_runs`).
        nees_raw: Each place's mean NEES of its accepted fixes under the raw covariance.
        accepted: Each place's number of accepted fixes.
        names: The places' names (recorded in the model).
        altitude_m: The map's altitude [m] and ...
        spacing_m: ... grid spacing [m], which scale the longest lag fitted (`map_scale`).

    Raises:
        InputError: No place has an accepted fix.
    """
    used = [i for i, a in enumerate(accepted) if a > 0 and math.isfinite(nees_raw[i])]
    if not used:
        raise InputError(
            f"no accepted fix on any of the places {', '.join(names)}: nothing to fit a "
            "cross-date model on"
        )
    scale = sum(accepted[i] * nees_raw[i] for i in used) / sum(accepted[i] for i in used) / 2.0
    max_lag_m = CROSS_DATE_MAX_LAG_M * map_scale(altitude_m, spacing_m)
    beta, rate = fit_cross_date_model(
        [[runs[i][0]] for i in used], [runs[i][1] for i in used], scale, max_lag_m
    )
    bias = fit_map_bias([runs[i][0] for i in used])
    return CrossDateModel(scale, beta, rate, tuple(names[i] for i in used), math.nan, bias)


def calibrate_cross_date(
    map_dir: Path | str,
    places: list[Place],
    work: Path | str,
    condition: str | None = None,
    seed: int = 0,
    training: dict[str, Any] | None = None,
    progress: bool = False,
) -> tuple[CrossDateModel, dict[str, Any]]:
    """Fit the map's cross-date model on other places (see the module) and store it.

    Args:
        map_dir: A trained map (`geonav map train`).
        places: The other places (`pair_places`, `replay.runs.demo.procedural_places`);
            none may be the map's own.
        work: Folder for each place's map, flight and run (created; reused).
        condition: The flights' lighting (`geonav.imaging.lighting.CONDITIONS`); None:
            rendered as the orthophotos are.
        seed: Seed of the first place's flight (the next places' are seed + 1, ...).
        training: `geonav.map_train.train_map` arguments over the map's recipe
            (`training_recipe`), e.g. a quick autoencoder's ``max_steps``.
        progress: Show a progress bar over the places.

    Returns:
        The model stored, and each place's figures (its localizer's accepted fixes, RMSE
        and raw NEES).

    Raises:
        InputError: The map has no codes, a place is too small for the map's camera, or
            no place gives an accepted fix.
    """
    from tqdm import tqdm

    from geonav.localize.calibration_store import store_cross_date_model
    from geonav.map_train import train_map
    from geonav.refmap.store import ReferenceMap, build_map
    from replay.runs.cross_date import localize_metrics, localizer_summary
    from replay.runs.cross_date_fit import place_runs
    from replay.sim.flight import SimConfig, simulate_flight
    from replay.sim.trajectory import TrajectoryConfig

    if not places:
        raise InputError(f"{map_dir}: no places to fit a cross-date model on")
    recipe = {**training_recipe(map_dir), **(training or {})}
    refmap = ReferenceMap.open(map_dir)
    try:
        altitude_m, grid, camera = refmap.altitude_m, refmap.grid.config, refmap.camera
    finally:
        refmap.close()
    half_m = LocalizerConfig().for_map(altitude_m, grid.spacing_m).window_half_m
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[str, Any]] = {}
    runs = []
    for k, place in enumerate(tqdm(places, desc="places", unit="place", disable=not progress)):
        here = work / place.name
        place_map = build_map(
            place.ortho_a,
            place.path,
            here / "map",
            altitude_m,
            grid_config=grid,
            camera=camera,
            overwrite=True,
        )
        m = ReferenceMap.open(place_map)
        try:
            length_m = float(m.manifest["path"]["length_m"])
        finally:
            m.close()
        if length_m - 2 * (half_m + 0.5) < 1.0:
            raise InputError(
                f"{place.path}: the path over {place.name} is {length_m:.1f} m, too short for "
                f"the map's +-{half_m:g} m windows"
            )
        train_map(place_map, workdir=here / "map.train", calibration_views=0, **recipe)
        ends_m = (half_m + 0.5, length_m - half_m - 0.5)
        traj = TrajectoryConfig(
            altitude_m=altitude_m, start_station_m=ends_m[0], end_station_m=ends_m[1]
        )
        flight = simulate_flight(
            place_map,
            here / "flight",
            SimConfig(trajectory=traj, condition=condition, seed=seed + k),
            live_ortho=place.ortho_b,
            overwrite=True,
        )
        rows[place.name] = localizer_summary(
            localize_metrics(place_map, flight, here / "localize"), 1.0
        )
        runs.append(place_runs(here / "localize", flight))
        logger.info(
            "%s: %d/%d fixes accepted, RMSE %.2f m, raw NEES %.4g",
            place.name,
            rows[place.name]["accepted"],
            rows[place.name]["frames"],
            rows[place.name]["rmse_m"],
            rows[place.name]["nees_raw"],
        )
    names = list(rows)
    model = fit_pooled_model(
        runs,
        [rows[n]["nees_raw"] for n in names],
        [rows[n]["accepted"] for n in names],
        names,
        altitude_m,
        grid.spacing_m,
    )
    if len(model.places) < FEW_PLACES:
        logger.warning(
            "%s: a cross-date model from %d places, one flight each: its registration error "
            "rests on as many mean errors and may be well off (docs/results.md section 23)",
            map_dir,
            len(model.places),
        )
    store_cross_date_model(map_dir, model)
    return model, rows


def pair_places(
    root: Path | str, work: Path | str, map_dir: Path | str, gsd_m: float = 0.5
) -> list[Place]:
    """The places of a folder of image pairs (LEVIR-CD's or SZTAKI's layout), for a map.

    Each pair's B is co-registered onto its A (`replay.runs.image_pairs.coregister`) and
    both are copied into `work` beside world files (`local_ortho`: their own, or `gsd_m`
    per pixel from the lower-left corner); the path is the straight line through the
    centre that the map's camera footprint and grid allow (`pair_path`).

    Raises:
        InputError: No pairs, a pair of two sizes, or one too small for the map's camera.
    """
    from geonav.refmap.store import ReferenceMap
    from replay.runs.image_pairs import find_pairs, pair_path, registered_orthos

    refmap = ReferenceMap.open(map_dir)
    try:
        footprint = refmap.camera.footprint_m(refmap.altitude_m)
        lateral_m = refmap.grid.config.lateral_m
    finally:
        refmap.close()
    out = []
    for pair in find_pairs(root):
        here = Path(work) / pair.name
        a, b, size_m, _ = registered_orthos(pair, here, gsd_m)
        ends = pair_path(size_m, footprint, lateral_m, source=pair.a)
        path = here / "path.csv"
        path.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in ends.tolist()))
        out.append(Place(pair.name, a, b, path))
    return out
