"""The work of a study, as plain functions: a map for a world, and one run on a map.

Both run the same in this process (``--sequential``) and as Ray tasks
(`replay.study.runner`), and neither raises for a run's own failure: `prepare_map` and
`run_flight` return what went wrong, so one failed run never stops the others and its
error lands in the results. Each writes only inside its own folder, and writes its
marker (``done.json``) last, so an interrupted one is simply redone.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import socket
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from replay.study.spec import RunSpec, WorldSpec

logger = logging.getLogger(__name__)

TIMING_KEYS = ("step_median_ms", "step_p95_ms", "sim_s", "nav_s", "wall_s", "host", "pid")
"""Row keys that depend on the machine and its load, not on the run's inputs."""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


@contextmanager
def _single_thread() -> Iterator[None]:
    """One core per task: OpenCV's thread pool held to one thread while it runs."""
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def prepare_map(world: WorldSpec, folder: Path | str) -> dict[str, Any]:
    """The map of `world` (built into `folder` unless it is an existing map).

    Returns:
        ``map`` (the map folder), ``live_ortho`` (the orthophoto the flights see, None: the
        map's own), ``seconds``; or ``error`` (one line) when it could not be made.
    """
    folder = Path(folder)
    try:
        if world.map is not None:
            from geonav.refmap.store import ReferenceMap

            refmap = ReferenceMap.open(world.map)
            try:
                if not refmap.has_codes:
                    return {"error": f"{world.map}: has no codes yet (run geonav map train)"}
            finally:
                refmap.close()
            return {"map": world.map, "live_ortho": None, "seconds": 0.0}
        done = folder / "done.json"
        if done.is_file():
            out: dict[str, Any] = json.loads(done.read_text())
            return out
        with _single_thread():
            return _build(world, folder)
    except Exception as exc:
        logger.debug("map %s failed", folder, exc_info=True)
        return {"error": f"map: {_one_line(exc)}"}


def _build(world: WorldSpec, folder: Path) -> dict[str, Any]:
    from geonav.files import atomic_file
    from geonav.map_train import train_map
    from geonav.refmap.grid import GridConfig
    from geonav.refmap.store import build_map
    from geonav.world.build import write_world
    from replay.runs.demo import first_metres

    t0 = time.perf_counter()
    if folder.exists():
        shutil.rmtree(folder)  # an interrupted build
    (folder / "world").mkdir(parents=True)
    files = write_world(folder / "world" / "world.tif", size_m=world.size_m, seed=world.seed)
    live = None
    if world.flight_epoch == 1:
        other = folder / "world" / "world_epoch1.tif"
        live = str(write_world(other, size_m=world.size_m, seed=world.seed, epoch=1).ortho)
    path = first_metres(files.ortho, files.path, world.path_m, folder / "world" / "map_path.csv")
    grid = GridConfig(spacing_m=world.spacing_m, lateral_m=world.lateral_m)
    map_dir = build_map(files.ortho, path, folder / "map", grid_config=grid)
    train_map(
        map_dir,
        encoder_kind=world.encoder,
        workdir=folder / "train",
        threads=1,
        max_steps=world.max_steps if world.encoder == "ae" else None,
        calibration_views=world.calibration_views,
    )
    out = {"map": str(map_dir), "live_ortho": live, "seconds": time.perf_counter() - t0}
    with atomic_file(folder / "done.json") as tmp:
        tmp.write_text(json.dumps(out))
    return out


def run_flight(run: RunSpec, made: dict[str, Any], folder: Path | str) -> dict[str, Any]:
    """Simulate, navigate and evaluate one run into `folder` (its previous content replaced).

    Args:
        run: The run.
        made: What `prepare_map` returned for the run's world.
        folder: The run's folder.

    Returns:
        The run's result (`result_row`'s input): ``status`` ``ok`` or ``failed``, ``error``,
        the metrics of each mode, timings, and where it ran.
    """
    folder = Path(folder)
    t0 = time.perf_counter()
    base: dict[str, Any] = {"run": run.run_id, "index": run.index, "values": run.values,
                            "host": socket.gethostname(), "pid": os.getpid()}  # fmt: skip
    if "error" in made:
        return {**base, "status": "failed", "error": made["error"], "wall_s": 0.0}
    try:
        with _run_folder(folder), _single_thread():
            result = _navigate(run, made, folder)
        return {**base, "status": "ok", "error": "", **result,
                "wall_s": time.perf_counter() - t0}  # fmt: skip
    except Exception as exc:
        (folder / "error.txt").write_text(traceback.format_exc())
        return {**base, "status": "failed", "error": _one_line(exc),
                "wall_s": time.perf_counter() - t0}  # fmt: skip


def run_pairs(run: RunSpec, folder: Path | str) -> dict[str, Any]:
    """One evaluation of image pairs (a ``pairs`` study's run) into `folder`, replaced.

    Returns:
        The run's result: ``status``, ``error``, ``pairs`` (`summary_row` of the
        evaluation), timings and where it ran. The flights' images are deleted after.
    """
    from replay.runs.cross_date import evaluate_pairs

    assert run.pairs is not None  # noqa: S101 (a pairs study's run)
    folder = Path(folder)
    t0 = time.perf_counter()
    base: dict[str, Any] = {"run": run.run_id, "index": run.index, "values": run.values,
                            "host": socket.gethostname(), "pid": os.getpid()}  # fmt: skip
    args: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in run.pairs.items()}
    try:
        with _run_folder(folder), _single_thread():
            result = evaluate_pairs(out=folder / "pairs", **args)
        for cam in (folder / "pairs").glob("*/flight_*/mav0/cam0"):
            shutil.rmtree(cam, ignore_errors=True)
        return {**base, "status": "ok", "error": "", "pairs": summary_row(result),
                "wall_s": time.perf_counter() - t0}  # fmt: skip
    except Exception as exc:
        (folder / "error.txt").write_text(traceback.format_exc())
        return {**base, "status": "failed", "error": _one_line(exc),
                "wall_s": time.perf_counter() - t0}  # fmt: skip


@contextmanager
def _run_folder(folder: Path) -> Iterator[None]:
    """A fresh `folder` whose log.txt takes the run's log (not the console, which has a bar)."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    log = logging.FileHandler(folder / "log.txt")
    log.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    roots = [logging.getLogger(n) for n in ("geonav", "factors", "replay")]
    console = {r.name: list(r.handlers) for r in roots}
    levels = {r.name: r.level for r in roots}
    for r in roots:
        for h in console[r.name]:
            r.removeHandler(h)
        r.addHandler(log)
        r.setLevel(min(r.getEffectiveLevel(), logging.INFO))
    try:
        yield
    finally:
        for r in roots:
            r.removeHandler(log)
            r.setLevel(levels[r.name])
            for h in console[r.name]:
                r.addHandler(h)
        log.close()


def summary_row(result: dict[str, Any]) -> dict[str, Any]:
    """An `evaluate_pairs` result in brief (its first encoder): pooled and per place, rounded.

    The localizer's ``cross_date``, ``cross_date_as_shipped`` and ``same_date`` figures,
    the navigation's (``nav_cross_date``, ``nav_same_date``) where it ran, and per place its
    co-registration, success, RMSE, NEES and navigation; ``total_s``.
    """
    enc = result["encoders"][0]
    o = result["overall"][enc]

    def r(v: float) -> float | None:
        return None if not math.isfinite(v) else round(v, 3)

    def rounded(table: dict[str, Any]) -> dict[str, Any]:
        return {k: r(v) if isinstance(v, float) else v for k, v in table.items()}

    out = {key: rounded(o[key]) for key in ("cross_date", "cross_date_as_shipped", "same_date")}
    out |= {key: rounded(o[key]) for key in ("nav_cross_date", "nav_same_date") if key in o}
    out["places"] = {
        name: {
            "coregistration_px": [round(v, 2) for v in p["coregistration_px"]],
            "success_rate": r(p[enc]["cross_date"]["success_rate"]),
            "rmse_m": r(p[enc]["cross_date"]["rmse_m"]),
            "nees_cross_date_calibration": r(
                p[enc]["cross_date"].get("nees_cross_date_calibration", math.nan)
            ),
            "as_shipped_rmse_m": r(p[enc]["cross_date_as_shipped"]["rmse_m"]),
            "nav_rmse_m": r(p[enc].get("nav_cross_date", {}).get("rmse_m", math.nan)),
            "nav_nees": r(p[enc].get("nav_cross_date", {}).get("nees_mean", math.nan)),
            "same_date_rmse_m": r(p[enc]["same_date"]["rmse_m"]),
        }
        for name, p in result["places"].items()
    }
    out["total_s"] = result["total_s"]
    return out


def _navigate(run: RunSpec, made: dict[str, Any], folder: Path) -> dict[str, Any]:
    from geonav.config import from_dict
    from geonav.localize.calibration_store import cross_date_model
    from geonav.nav.fix_model import cross_date_settings
    from replay.runs.nav import nav_flight
    from replay.runs.nav_settings import NavSettings
    from replay.sim.flight import SimConfig, simulate_flight

    map_dir = made["map"]
    sim = from_dict(SimConfig, run.sim, "study", "sim.flight")
    nav = from_dict(NavSettings, run.nav, "study", "nav")
    t0 = time.perf_counter()
    flight = simulate_flight(map_dir, folder / "flight", sim, live_ortho=made["live_ortho"])
    sim_s = time.perf_counter() - t0
    cfg = nav.navigator
    if nav.calibration == "cross-date":
        cfg = cross_date_settings(cfg, cross_date_model(map_dir))
    t0 = time.perf_counter()
    both = run.modes == ("online", "offline") or run.modes == ("offline", "online")
    first = "online" if "online" in run.modes else "offline"
    nav_flight(
        map_dir,
        flight,
        folder / first,
        mode=first,
        config=cfg,
        faults=nav.faults,
        start_offset_m=nav.start_offset_m,
        offline_out=folder / "offline" if both else None,
        threads=1,
        max_frames=nav.max_frames,
    )
    nav_s = time.perf_counter() - t0
    shutil.rmtree(flight / "mav0" / "cam0", ignore_errors=True)  # the images: most of it
    metrics = {m: json.loads((folder / m / "metrics.json").read_text()) for m in run.modes}
    return {"metrics": metrics, "sim_s": sim_s, "nav_s": nav_s}
