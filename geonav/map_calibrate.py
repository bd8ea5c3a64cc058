"""`geonav map calibrate`: a trained map's fix covariance from live views of held-out stations.

The held-out stations are those `geonav map train` kept from the encoder's fit
(`split_train_val` in runs of `VAL_BLOCK_STATIONS`), so the calibration sees views the
encoder never did.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.localize.calibration import CALIBRATION_VIEWS
from geonav.localize.calibration_store import FixCalibration
from geonav.refmap.retrieval import station_ranges
from geonav.refmap.store import ReferenceMap

logger = logging.getLogger(__name__)

BoolArray = npt.NDArray[np.bool_]

VAL_BLOCK_STATIONS = 8
"""Validation holds out runs of 8 stations (4 m at 0.5 m spacing), so that held-out views
are not training views shifted by half a metre."""


def split_train_val(
    station_ids: int | npt.ArrayLike, val_fraction: float, seed: int = 0, block_stations: int = 1
) -> tuple[BoolArray, BoolArray]:
    """Train and validation masks over views, holding out whole stations.

    Views of one station (all its lateral offsets) land on the same side, so validation views
    are not the training views shifted by half a metre sideways. Stations are grouped into runs
    of `block_stations` consecutive stations before drawing; a larger block also keeps
    validation stations away from their along-track neighbours.

    Args:
        station_ids: Station of every view (e.g. ``ReferenceGrid.station_m``), or a count N
            meaning N views that are each their own station.
        val_fraction: Share of stations (rounded, at least one when > 0) held out [-].
        seed: Seed of the draw; the same arguments give the same split.
        block_stations: Consecutive stations held out together [-].

    Returns:
        (train_mask, val_mask), boolean (N,), disjoint and covering every view.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction=}")
    if block_stations < 1:
        raise ValueError(f"block_stations must be >= 1, got {block_stations=}")
    ids = np.arange(station_ids) if isinstance(station_ids, int) else np.asarray(station_ids)
    if ids.ndim != 1:
        raise ValueError(f"station_ids must be 1-D, got shape {ids.shape}")
    stations, index = np.unique(ids, return_inverse=True)  # sorted along track
    blocks = np.arange(len(stations)) // block_stations
    n_blocks = int(blocks[-1]) + 1 if len(stations) else 0
    n_val = round(val_fraction * n_blocks)
    if val_fraction > 0 and n_blocks > 1:
        n_val = min(max(n_val, 1), n_blocks - 1)
    rng = np.random.default_rng(seed)
    val_blocks = np.zeros(n_blocks, bool)
    val_blocks[rng.choice(n_blocks, size=n_val, replace=False)] = True
    val = val_blocks[blocks][index]
    return ~val, val


def calibrate_map(
    map_dir: Path | str,
    views: int = CALIBRATION_VIEWS,
    altitude_spread_m: float | None = None,
    threads: int = 2,
    strict: bool = True,
) -> FixCalibration | None:
    """Calibrate a trained map's fix covariance (`geonav.localize.calibration`) and store it.

    The views lie between the grid points of the held-out stations (the ones the encoder
    was not fitted on). Replaces the map's same-date calibration; a cross-date scale is
    kept.

    Args:
        map_dir: A map folder with codes (`geonav map train`).
        views: Live views at random poses (sequences and turn views scale with it).
        altitude_spread_m: Take the views up to this far off the map's altitude (default
            `geonav.localize.calibration.ALTITUDE_SPREAD_M`) [m].
        threads: Encoder threads.
        strict: Raise `InputError` when the map's path is too short to calibrate on;
            otherwise warn and store nothing.

    Returns:
        The calibration stored, or None (not strict, path too short).
    """
    from geonav.localize.calibration import ALTITUDE_SPREAD_M, calibrate_fix_covariance
    from geonav.localize.calibration_store import store_calibration

    root = Path(map_dir)
    if views < 1:
        raise InputError(f"{root}: expected at least 1 calibration view, got {views}")
    spread = ALTITUDE_SPREAD_M if altitude_spread_m is None else altitude_spread_m
    refmap = ReferenceMap.open(root)
    try:
        if not refmap.has_codes:
            raise InputError(f"{root}: the map has no codes; run geonav map train first")
        if not (math.isfinite(spread) and 0.0 <= spread < refmap.altitude_m):
            raise InputError(
                f"{root}: expected an altitude spread in [0, {refmap.altitude_m:g}) m, "
                f"got {spread:g}"
            )
        station = refmap.grid.station_m
        _, val = split_train_val(station, 0.1, seed=0, block_stations=VAL_BLOCK_STATIONS)
        ranges = station_ranges(station[val], refmap.grid.config.spacing_m)
        try:
            cal = calibrate_fix_covariance(
                refmap,
                n=views,
                station_ranges_m=ranges or None,
                threads=threads,
                altitude_spread_m=spread,
            )
        except ValueError as exc:  # a path too short for the window margins
            if strict:
                raise InputError(f"{root}: cannot calibrate: {exc}") from None
            logger.warning("no covariance calibration: %s", exc)
            return None
    finally:
        refmap.close()
    store_calibration(root, cal)
    return cal
