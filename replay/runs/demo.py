"""`geonav demo`: the pipeline end to end on the embedded procedural world.

world -> reference map (the first 330 m of its planned path) -> the `cpu` autoencoder
trained on its views (a quick run: a subset of the views, at most 25 steps, model selection
on held-out live views; or PCA on edges), covariance calibration and the codes of every view
-> the map's cross-date fix error model, fitted on two procedural worlds of other seeds
(their epoch 1 flown over their epoch 0, `replay.runs.cross_date_calibrate`) -> a contact
sheet of reference views, live views under the paper's six lighting conditions with sensor
effects and from another date -> simulated flights along the map's path (EuRoC
layout) under noon and evening light, and at noon over the world's other date (its fields,
trees and buildings changed, `geonav.world.synth`'s epoch 1) -> for each flight: the
localizer alone (windows on the truth, as the paper), navigation online (fixed-lag smoother,
with a Rerun recording) and offline (the same pass smoothed in batch), the flight over the
other date under the cross-date model (``geonav nav --calibration cross-date``), the others
under the map's own -> reports and the headline table (``DIR/headline.md``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.files import write_png
from geonav.geo.ortho import Orthophoto
from geonav.imaging.lighting import CONDITIONS, condition_lighting
from geonav.imaging.render import Renderer
from geonav.imaging.sensor import apply_sensor, sensor_preset
from geonav.localize.calibration import CALIBRATION_VIEWS
from geonav.localize.cross_date_model import CrossDateModel
from geonav.map_train import train_map
from geonav.nav.fix_model import cross_date_settings
from geonav.nav.navigator_config import NavigatorConfig
from geonav.refmap.store import ReferenceMap, build_map
from geonav.world.build import write_world
from replay.flight.reader import Flight
from replay.flight.tum import write_tum
from replay.runs.cross_date_calibrate import Place, calibrate_cross_date
from replay.sim.flight import SimConfig, simulate_flight
from replay.sim.trajectory import TrajectoryConfig

logger = logging.getLogger(__name__)


@dataclass
class DemoResult:
    """What the demo wrote, and how long each stage took."""

    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    num_references: int = 0
    path_length_m: float = 0.0
    headline: str = ""
    rows: list[dict[str, object]] = field(default_factory=list)

    def __str__(self) -> str:
        lines = [f"geonav demo: {self.out_dir}"]
        lines += [f"  {name:<14} {path}" for name, path in self.files.items()]
        lines.append(
            f"  reference map: {self.num_references} poses along {self.path_length_m:.0f} m "
            f"({self.num_references / max(self.path_length_m, 1e-9):.1f} per metre)"
        )
        lines += [f"  {name:<14} {s:6.1f} s" for name, s in self.seconds.items()]
        lines.append(f"  {'total':<14} {sum(self.seconds.values()):6.1f} s")
        if self.headline:
            lines += ["", self.headline]
        return "\n".join(lines)


def contact_sheet(
    rows: list[list[npt.NDArray[np.uint8]]],
    column_titles: list[str],
    row_titles: list[str],
    scale: float = 0.5,
) -> npt.NDArray[np.uint8]:
    """Tile greyscale views into one labelled image, uint8 (H, W)."""
    h, w = rows[0][0].shape
    th, tw = round(h * scale), round(w * scale)
    pad, head, side = 4, 22, 70
    sheet = np.full(
        (head + len(rows) * (th + pad), side + len(column_titles) * (tw + pad)), 255, np.uint8
    )
    font = cv2.FONT_HERSHEY_SIMPLEX
    for j, title in enumerate(column_titles):
        cv2.putText(sheet, title, (side + j * (tw + pad) + 2, 15), font, 0.42, 0, 1, cv2.LINE_AA)
    for i, (row, title) in enumerate(zip(rows, row_titles, strict=True)):
        y = head + i * (th + pad)
        cv2.putText(sheet, title, (4, y + th // 2 + 5), font, 0.42, 0, 1, cv2.LINE_AA)
        for j, view in enumerate(row):
            x = side + j * (tw + pad)
            sheet[y : y + th, x : x + tw] = cv2.resize(view, (tw, th), interpolation=cv2.INTER_AREA)
    return sheet


def run_demo(
    out_dir: Path | str,
    size_m: tuple[float, float] = (600.0, 400.0),
    seed: int = 0,
    num_rows: int = 4,
    flight_conditions: tuple[str, ...] = ("noon", "evening"),
    encoder: str = "ae",
    train_epochs: int = 2,
    train_views: int = 6000,
    train_steps: int = 25,
    calibration_views: int = CALIBRATION_VIEWS,
    cross_date_seeds: tuple[int, ...] | None = None,
    path_m: float = 330.0,
    flight_m: tuple[float, float] = (15.0, 315.0),
    progress: bool = False,
) -> DemoResult:
    """Run the demo pipeline into `out_dir` (created; existing demo outputs are replaced).

    `flight_conditions` are flown over the map's own world, then a noon flight over its
    other date (``other_date`` in the headline). `encoder` is ``ae`` (the `cpu`
    autoencoder, better than PCA on edges on the procedural world; `train_epochs`,
    `train_views` and `train_steps` apply to it alone) or ``pca`` (PCA on edges, the default
    of `geonav map train` on a corridor map).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = DemoResult(out)

    t0 = time.perf_counter()
    world = write_world(out / "world" / "world.tif", size_m=size_m, seed=seed)
    other = write_world(out / "world" / "world_epoch1.tif", size_m=size_m, seed=seed, epoch=1)
    result.seconds["world synth"] = time.perf_counter() - t0
    result.files.update(orthophoto=world.ortho, other_date=other.ortho, path=world.path)

    t0 = time.perf_counter()
    map_path = first_metres(world.ortho, world.path, path_m, out / "world" / "map_path.csv")
    map_dir = build_map(world.ortho, map_path, out / "map", overwrite=True, progress=progress)
    result.seconds["map build"] = time.perf_counter() - t0
    result.files["map"] = map_dir

    t0 = time.perf_counter()
    train_map(  # the autoencoder's settings; PCA has none
        map_dir,
        encoder_kind=encoder,
        preset="cpu",
        epochs=train_epochs,
        workdir=out / "map.train",
        progress=progress,
        max_train_views=train_views,
        max_steps=train_steps,
        calibration_views=calibration_views,
    )
    result.seconds["map train"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    seeds = (seed + 1, seed + 2) if cross_date_seeds is None else cross_date_seeds
    if seed in seeds:
        raise InputError(f"cross-date seeds {seeds}: the map's own world (seed {seed}) is one")
    place_m = (min(size_m[0], 400.0), min(size_m[1], 300.0))
    places = procedural_places(out / "cross_date", seeds, place_m, min(path_m, 120.0))
    # the places' autoencoders as quick as the map's, on half as many views
    quick = (
        {"max_steps": train_steps, "max_train_views": train_views // 2} if encoder == "ae" else {}
    )
    model: CrossDateModel | None = None
    try:
        model, _ = calibrate_cross_date(
            map_dir, places, out / "cross_date", condition="noon", seed=seed + 1, training=quick
        )
    except InputError as exc:  # e.g. a map too small for any fix on the places
        logger.warning("no cross-date model: %s; the other date flies on the map's own", exc)
    result.seconds["cross-date"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    refmap = ReferenceMap.open(map_dir)
    try:
        result.num_references = len(refmap)
        result.path_length_m = float(refmap.manifest["path"]["length_m"])
        grid = refmap.grid
        stations = np.linspace(0.1, 0.9, num_rows) * result.path_length_m
        on_path = grid.lateral_index == 0
        idx = [
            int(np.flatnonzero(on_path)[np.argmin(np.abs(grid.station_m[on_path] - s))])
            for s in stations
        ]
        poses = grid.world_xyyaw[idx]
        rng = np.random.default_rng(seed)
        columns: list[list[npt.NDArray[np.uint8]]] = [list(refmap.views(idx))]
        for name in CONDITIONS:
            live = Renderer(
                refmap.ortho,
                refmap.camera,
                refmap.altitude_m,
                lighting=condition_lighting(name),
                chunk_px=256,
            )
            effects = sensor_preset(name)
            columns.append([apply_sensor(live.render(p), effects, rng) for p in poses])
        with Orthophoto.open(other.ortho, world=refmap.ortho.world) as ortho2:
            columns.append(
                list(Renderer(ortho2, refmap.camera, refmap.altitude_m).render_batch(poses))
            )
    finally:
        refmap.close()
    rows = [list(r) for r in zip(*columns, strict=True)]
    sheet = contact_sheet(
        rows,
        ["reference", *CONDITIONS, "other date"],
        [f"s={grid.station_m[i]:.0f} m" for i in idx],
    )
    result.files["contact_sheet"] = write_png(out / "contact_sheet.png", sheet)
    result.seconds["views"] = time.perf_counter() - t0

    from replay.runs.localize import localize_flight
    from replay.runs.nav import nav_flight
    from replay.runs.report import evaluate_runs

    loc_runs = []
    same_date = NavigatorConfig()
    cross_date = same_date if model is None else cross_date_settings(same_date, model)
    flights: list[tuple[str, str, Path | None]] = [(c, c, None) for c in flight_conditions]
    flights.append(("other_date", "noon", other.ortho))
    for name, condition, live_ortho in flights:
        t0 = time.perf_counter()
        length = result.path_length_m
        traj = TrajectoryConfig(
            start_station_m=min(flight_m[0], 0.1 * length),
            end_station_m=min(flight_m[1], length - min(flight_m[0], 0.1 * length)),
        )
        cfg = SimConfig(trajectory=traj, condition=condition, seed=seed)
        flight = simulate_flight(
            map_dir,
            out / "flights" / name,
            cfg,
            overwrite=True,
            progress=progress,
            live_ortho=live_ortho,
        )
        gt = Flight.open(flight).read_ground_truth()
        if gt is not None:
            write_tum(
                out / "flights" / f"{name}_groundtruth.tum",
                gt.t_ns,
                gt.world_t_body,
                gt.world_quat_wxyz_body,
                comment=f"ground truth of the simulated {name} flight",
            )
        result.files[f"flight_{name}"] = flight
        result.seconds[f"sim {name}"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        runs = out / "runs"
        loc = localize_flight(
            map_dir, flight, runs / f"localize_{name}", overwrite=True, progress=progress
        )
        loc_runs.append(loc)
        result.seconds[f"localize {name}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        online = runs / f"nav_{name}_online"
        offline = runs / f"nav_{name}_offline"
        nav_flight(
            map_dir,
            flight,
            online,
            mode="online",
            config=same_date if live_ortho is None else cross_date,
            rrd=online / "replay.rrd",
            offline_out=offline,
            overwrite=True,
            progress=progress,
        )
        result.files[f"nav {name}"] = online
        result.files[f"rrd {name}"] = online / "replay.rrd"
        result.seconds[f"nav {name}"] = time.perf_counter() - t0
        result.rows.append(_row(name, loc, online, offline))
    t0 = time.perf_counter()
    evaluate_runs(loc_runs, out / "runs")
    result.files["report"] = out / "runs" / "report.md"
    result.headline = (
        headline_table(result.rows)
        + "\n\nother_date: "
        + (
            "no cross-date model could be fitted; under the map's own calibration, as the others."
            if model is None
            else f"under the cross-date fix error model fitted on {', '.join(model.places)} "
            f"(covariance scale {model.cov_scale:.3g}); the others under the map's own calibration."
        )
    )
    (out / "headline.md").write_text(result.headline + "\n")
    result.files["headline"] = out / "headline.md"
    result.seconds["eval"] = time.perf_counter() - t0
    return result


def first_metres(ortho: Path, path: Path, length_m: float, out: Path) -> Path:
    """The first `length_m` of a planned path, as a CSV in the orthophoto's CRS."""
    from geonav.geo.path import PathPolyline
    from geonav.geo.waypoints import read_waypoints

    with Orthophoto.open(ortho) as o:
        line = PathPolyline.from_waypoints(read_waypoints(path), o.world)
        length = min(length_m, line.length_m)
        vertices = np.concatenate([line.station_m[line.station_m < length], [length]])
        crs_xy = o.world.crs_from_world(line.point_at(vertices))
    out.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in crs_xy.tolist()))
    return out


def _row(condition: str, loc: Path, online: Path, offline: Path) -> dict[str, object]:
    import json

    def m(p: Path) -> dict[str, object]:
        out: dict[str, object] = json.loads((p / "metrics.json").read_text())
        return out

    return {"condition": condition, "localize": m(loc), "online": m(online), "offline": m(offline)}


def _num(v: object, digits: int = 2) -> str:
    return "-" if not isinstance(v, (int, float)) else f"{v:.{digits}f}"


def headline_table(rows: list[dict[str, object]]) -> str:
    """The demo's headline: localizer alone, online and offline navigation, per flight."""
    lines = [
        "| flight | localizer success % | localizer RMSE m | localizer yaw deg | "
        "online RMSE m | online yaw deg | online NEES | offline RMSE m | offline yaw deg | "
        "frames with pose % | online ms/frame |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        loc, on, off = (r[k] for k in ("localize", "online", "offline"))
        assert isinstance(loc, dict) and isinstance(on, dict) and isinstance(off, dict)  # noqa: S101
        pose = 100.0 * float(on["frames_with_pose"]) / max(1, int(on["frames"]))
        lines.append(
            f"| {r['condition']} | {_num(100 * float(loc['localizer_success_rate']), 1)} | "
            f"{_num(loc.get('localizer_rmse_horizontal_m'))} | "
            f"{_num(loc.get('localizer_rmse_yaw_deg'))} | {_num(on.get('rmse_horizontal_m'))} | "
            f"{_num(on.get('rmse_yaw_deg'))} | {_num(on.get('nees_mean'))} | "
            f"{_num(off.get('rmse_horizontal_m'))} | {_num(off.get('rmse_yaw_deg'))} | "
            f"{_num(pose, 1)} | {_num(on.get('per_frame_ms_median'), 1)} |"
        )
    return "\n".join(lines)


def procedural_places(
    work: Path | str,
    seeds: tuple[int, ...],
    size_m: tuple[float, float] = (400.0, 300.0),
    path_m: float = 120.0,
) -> list[Place]:
    """Procedural worlds of other seeds on their two dates (epochs 0 and 1), for a map.

    Each world's first `path_m` of its planned path is the place's path.
    """
    out = []
    for seed in seeds:
        here = Path(work) / f"world_{seed}"
        a = write_world(here / "epoch0.tif", size_m=size_m, seed=seed)
        b = write_world(here / "epoch1.tif", size_m=size_m, seed=seed, epoch=1)
        path = first_metres(a.ortho, a.path, path_m, here / "path.csv")
        out.append(Place(f"world_{seed}", a.ortho, b.ortho, path))
    return out
