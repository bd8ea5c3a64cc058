"""`geonav localize --prior gnss` on a photo set: each photo on its own, around its GNSS.

Each photo (`replay.flight.photos`) is warped into the map's reference camera from its
height above take-off (the ground taken as level with the take-off point), turned by its
gimbal yaw, and localized in a window of +-3 `prior_sigma_m` along the map's path around
the station of its GNSS position. The run folder gets

- ``photos.csv``: ``file,lat_deg,lon_deg,std_east_m,std_north_m,yaw_deg,status`` (WGS84;
  the yaw clockwise from north, as the gimbal's), one row per photo;
- ``photos.geojson``: the same as points, with each photo's GNSS position, its offset from
  it and the heading's difference from the gimbal yaw;
- ``frames.jsonl`` (the `LocalizerFix` of every photo that reached the localizer) and
  ``run.json``.

A photo that cannot be localized gets a status, never an exception (a set where no photo
reaches the localizer is an `InputError` naming what each was): `no_gnss` (no GPS
fix), `no_altitude` (no height above take-off), `not_nadir` (the gimbal more than
`NADIR_TOLERANCE_DEG` off straight down), `outside_map` (its GNSS is more than one sigma
outside the map's corridor: most likely it was taken off the map), `not_covered` (no turn
of the photo covers the reference view), or the localizer's own status
(`geonav.localize.fixes.FixStatus`).
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections import Counter
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from factors.noise_models import wrap_angle
from geonav.errors import InputError
from geonav.evaluate import json_safe
from geonav.files import atomic_dir
from geonav.geo.path import PathPolyline
from geonav.imaging.live_camera import LiveCamera, ReferenceWarp
from geonav.localize.config import LocalizerConfig
from geonav.localize.fixes import LocalizerFix, write_fixes_jsonl
from geonav.localize.localizer import Localizer
from geonav.refmap.store import ReferenceMap
from replay.flight.format import live_camera
from replay.flight.photos import read_photo_table
from replay.flight.reader import Flight

logger = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]

PHOTOS_COLUMNS = ("file", "lat_deg", "lon_deg", "std_east_m", "std_north_m", "yaw_deg", "status")
TURNS_DEG = (0.0, 90.0, 180.0, 270.0)
"""Turns of a photo's image tried against its gimbal yaw (`_best_turn`)."""
NADIR_TOLERANCE_DEG = 5.0
"""A gimbal pitch further than this from -90 deg is not a nadir view."""


def bearing_deg(yaw_rad: float) -> float:
    """A world (ENU) yaw, CCW from east, as a bearing clockwise from north in (-180, 180]."""
    b = 90.0 - math.degrees(yaw_rad)
    return -((-b + 180.0) % 360.0 - 180.0)


def localize_photos(
    map_dir: Path | str,
    flight_dir: Path | str,
    out_dir: Path | str,
    prior_sigma_m: float = 3.0,
    config: LocalizerConfig | None = None,
    threads: int = 2,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Localize each photo of a photo set around its GNSS position and gimbal yaw.

    Raises:
        InputError: Not a photo set, no GNSS, a map without codes or georeference.
    """
    if not (math.isfinite(prior_sigma_m) and prior_sigma_m > 0):
        raise InputError(
            f"--prior-sigma: expected a positive number of metres, got {prior_sigma_m}"
        )
    cfg = config or LocalizerConfig()
    flight = Flight.open(flight_dir)
    table = read_photo_table(flight.root)
    gnss = flight.read_gnss()
    if table is None or gnss is None or flight.camera_info is None:
        raise InputError(
            f"{flight_dir}: not a photo set with GNSS (mav0/cam0/photos.csv and mav0/gnss0; "
            "geonav import photos writes them)"
        )
    refmap = ReferenceMap.open(map_dir)
    try:
        if not refmap.has_codes:
            raise InputError(f"{map_dir}: has no codes yet (run geonav map train)")
        world = refmap.ortho.world
        if not world.is_geodetic:
            raise InputError(
                f"{map_dir}: the map has no CRS; GNSS positions cannot be placed on it"
            )
        try:
            live = live_camera(flight.camera_info, flight.meta.camera_mount)
        except ValueError as e:
            raise InputError(f"{flight.root}: {e}") from None
        warps = {turn: ReferenceWarp(_turned(live, turn), refmap.camera) for turn in TURNS_DEG}
        path = refmap.path
        lateral_m = float(np.max(np.abs(refmap.grid.lateral_index))) * refmap.grid.config.spacing_m
        loc = Localizer(refmap, config=cfg, threads=threads)
        gnss_at = {int(t): i for i, t in enumerate(gnss.t_ns.tolist())}
        rows: list[dict[str, Any]] = []
        fixes: list[LocalizerFix] = []
        for k, t in enumerate(
            tqdm(table.t_ns.tolist(), desc="localize photos", disable=not progress)
        ):
            row: dict[str, Any] = {"file": table.source_file[k], "t_ns": int(t)}
            rows.append(row)
            g = gnss_at.get(int(t))
            if g is None:
                row["status"] = "no_gnss"
                continue
            lat, lon = float(gnss.lat_lon_alt[g, 0]), float(gnss.lat_lon_alt[g, 1])
            gimbal_yaw = float(table.gimbal_yaw_deg[k])
            row.update(gnss_lat_deg=lat, gnss_lon_deg=lon, gimbal_yaw_deg=gimbal_yaw)
            h = float(table.relative_altitude_m[k])
            pitch = float(table.gimbal_pitch_deg[k])
            if not (math.isfinite(h) and h > 0):
                row["status"] = "no_altitude"
                continue
            if math.isfinite(pitch) and abs(pitch + 90.0) > NADIR_TOLERANCE_DEG:
                row["status"] = "not_nadir"
                continue
            gnss_xy = world.world_from_lonlat(lon, lat)[0]
            yaw0 = math.radians(90.0 - gimbal_yaw) if math.isfinite(gimbal_yaw) else math.nan
            views: list[tuple[tuple[float, float], float]] = [
                ((0.0, 0.0), float(path.project(gnss_xy)[0][0]))
            ]
            off_corridor = outside_corridor_m(path, gnss_xy, lateral_m) > prior_sigma_m
            if off_corridor:
                if not math.isfinite(yaw0):
                    row["status"] = "outside_map"
                    continue
                views = view_offsets_m(path, gnss_xy, lateral_m, yaw0, 3.0 * prior_sigma_m)
            frame = flight.frame(k)
            assert frame.image_gray_u8 is not None  # noqa: S101  (strict open: no bad frames)
            found = _best_turn(
                loc, warps, frame.image_gray_u8, h, path, views, gimbal_yaw,
                3.0 * prior_sigma_m, int(t),
            )  # fmt: skip
            if found is None:
                # an offset view that no turn covers: the photo does not reach the map
                row["status"] = "outside_map" if off_corridor else "not_covered"
                continue
            turn, offset, fix = found
            row["image_turn_deg"] = turn
            if any(offset):
                row["view_offset_forward_m"], row["view_offset_left_m"] = offset
                fix = photo_fix_from_offset_view(fix, offset, yaw0)
            fixes.append(fix)
            row["status"] = fix.status.value
            if fix.accepted:
                _fill(row, fix, turn, world, gnss_xy)
        if not fixes:
            counts = Counter(r["status"] for r in rows)
            raise InputError(
                f"{flight_dir}: no photo can be localized on {map_dir} ("
                + ", ".join(f"{n} {status}" for status, n in sorted(counts.items()))
                + ")"
            )
        info = {
            "kind": "localize_photos",
            "map": str(Path(map_dir).resolve()),
            "flight": str(Path(flight_dir).resolve()),
            "prior": "gnss",
            "prior_sigma_m": prior_sigma_m,
            "photos": len(rows),
            "localized": sum(r["status"] == "ok" for r in rows),
            "config": asdict(cfg),
            "map_altitude_m": refmap.altitude_m,
        }
        out = Path(out_dir)
        with atomic_dir(out, overwrite=overwrite) as tmp:
            _write_csv(tmp / "photos.csv", rows)
            (tmp / "photos.geojson").write_text(json.dumps(_geojson(rows), indent=1) + "\n")
            write_fixes_jsonl(tmp / "frames.jsonl", fixes)
            (tmp / "run.json").write_text(json.dumps(json_safe(info), indent=2) + "\n")
    finally:
        refmap.close()
    logger.info("%s: %d photos, %d localized", out, len(rows), info["localized"])
    return out


def outside_corridor_m(path: PathPolyline, world_xy: FloatArray, lateral_m: float) -> float:
    """How far a point lies outside the map's corridor (the path +-`lateral_m`) [m]; 0 inside.

    Past an end of the path the distance along the end's tangent counts in full.
    """
    station = path.project(world_xy)[0]
    d = np.asarray(world_xy, dtype=np.float64).reshape(2) - path.point_at(station)[0]
    yaw = float(path.tangent_yaw_at(station)[0])
    along = abs(d[0] * math.cos(yaw) + d[1] * math.sin(yaw))  # > 0 only past an end
    cross = abs(-d[0] * math.sin(yaw) + d[1] * math.cos(yaw))
    return math.hypot(along, max(cross - lateral_m, 0.0))


def view_offsets_m(
    path: PathPolyline,
    world_xy: FloatArray,
    lateral_m: float,
    yaw_rad: float,
    inset_m: float,
    step_m: float = 1.0,
) -> list[tuple[tuple[float, float], float]]:
    """Views of the map for a photo taken outside its corridor: ((forward, left) [m], station).

    The photo's footprint is larger than the reference camera's, so a photo taken past
    the map's end or beside it may still see the map. Each view is the offset, in the level
    body frame at `yaw_rad`, from the photo's point `world_xy` to a point of the corridor,
    and that point's station: first the point `inset_m` inside the map's ends (the prior's
    window then lies on the map), then `step_m` nearer each, the nearest point of the
    corridor last. `ReferenceWarp` refuses the views the photo does not cover; the first
    it covers is used (`_best_turn`).
    """
    xy = np.asarray(world_xy, dtype=np.float64).reshape(2)
    length = path.length_m
    nearest_s = float(np.clip(path.project(xy)[0][0], 0.0, length))
    inset_s = float(np.clip(nearest_s, min(inset_m, length / 2), max(length - inset_m, length / 2)))
    n = max(1, math.ceil(abs(nearest_s - inset_s) / step_m))
    views = []
    for s in np.linspace(inset_s, nearest_s, n + 1 if nearest_s != inset_s else 1):
        on_path = path.point_at(float(s))[0]
        tangent = float(path.tangent_yaw_at(float(s))[0])
        normal = np.array([-math.sin(tangent), math.cos(tangent)])
        cross = float(np.clip((xy - on_path) @ normal, -lateral_m, lateral_m))
        body = _rot(yaw_rad).T @ (on_path + cross * normal - xy)
        views.append(((float(body[0]), float(body[1])), float(s)))
    return views


OFFSET_SCALE_SIGMA = 0.05
"""Relative uncertainty of an offset view's distance from the photo's nadir [-]: the
height above take-off is not the height above the ground (DJI's relative altitude; the
ground not level)."""


def photo_fix_from_offset_view(
    fix: LocalizerFix, offset_m: tuple[float, float], yaw_prior_rad: float
) -> LocalizerFix:
    """The photo's own fix from the fix of its view `offset_m` from its nadir.

    The offset is turned by the fix's heading (the prior's where it has none) and taken
    off; its uncertainty joins the covariances: the heading's sigma across it and
    `OFFSET_SCALE_SIGMA` along it.
    """
    yaw = fix.yaw_rad if fix.has_heading else yaw_prior_rad
    d = _rot(yaw) @ np.array(offset_m, dtype=np.float64)
    n = float(np.hypot(*d))
    u = d / n if n > 0 else np.zeros(2)
    across = np.array([-u[1], u[0]])
    std_yaw = fix.std_yaw_rad if math.isfinite(fix.std_yaw_rad) else math.radians(5.0)
    added = (OFFSET_SCALE_SIGMA * n) ** 2 * np.outer(u, u) + (std_yaw * n) ** 2 * np.outer(
        across, across
    )
    cov_ac = np.asarray(fix.cov_along_cross_m2, dtype=np.float64)
    if math.isfinite(fix.tangent_yaw_rad):  # the same, in the path's along and cross axes
        r = _rot(fix.tangent_yaw_rad)
        cov_ac = cov_ac + r.T @ added @ r
    return replace(
        fix,
        world_xy=np.asarray(fix.world_xy, dtype=np.float64) - d,
        cov_xy_m2=np.asarray(fix.cov_xy_m2, dtype=np.float64) + added,
        cov_along_cross_m2=cov_ac,
    )


def _rot(yaw_rad: float) -> FloatArray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


def _turned(live: LiveCamera, turn_deg: float) -> LiveCamera:
    """The camera turned about the body's z axis: its image up at `turn_deg` CCW from forward."""
    c, s = math.cos(math.radians(turn_deg)), math.sin(math.radians(turn_deg))
    rz = np.eye(4)
    rz[:2, :2] = [[c, -s], [s, c]]
    return replace(live, body_T_cam=rz @ live.body_T_cam)


def _best_turn(
    loc: Localizer,
    warps: dict[float, ReferenceWarp],
    image_u8: Any,
    altitude_m: float,
    path: PathPolyline,
    views: list[tuple[tuple[float, float], float]],
    gimbal_yaw_deg: float,
    search_half_m: float,
    t_ns: int,
) -> tuple[float, tuple[float, float], LocalizerFix] | None:
    """(turn [deg], view offset [m], fix): the photo under each quarter turn; the best wins.

    A photo's image may be stored turned from what its gimbal yaw says (an EXIF
    orientation dropped by a converter, a gimbal yaw that is the airframe's tail). Each
    turn warps the image as if the camera were turned by it about the body's z axis
    (CCW); the heading prior stays the gimbal yaw, so the fix's heading is that of the
    turned image's up direction and the photo's own up is at the fix's heading plus the
    turn. `views`: ((forward, left) offset from the photo's nadir, station) in order of
    preference (`view_offsets_m`); each turn takes the first its warp covers. None: no
    turn covers any view.
    """
    yaw0 = math.radians(90.0 - gimbal_yaw_deg) if math.isfinite(gimbal_yaw_deg) else None
    best: tuple[float, float, tuple[float, float], LocalizerFix] | None = None
    for turn, warp in warps.items():
        for offset_m, station_m in views:
            try:
                warped = warp(image_u8, altitude_m, offset_m=offset_m)
            except ValueError:
                continue
            station = float(np.clip(station_m, 0.0, path.length_m))
            tangent = float(path.tangent_yaw_at(station)[0])
            yaw_offset = 0.0 if yaw0 is None else wrap_angle(yaw0 - tangent)
            fix = loc.localize(
                warped, station, t_ns, search_half_m=search_half_m, yaw_offset_rad=yaw_offset,
                altitude_m=altitude_m,
            )  # fmt: skip
            peak = float(fix.top_weight[0]) if len(fix.top_weight) else -math.inf
            if best is None or peak > best[0]:
                best = (peak, turn, offset_m, fix)
            break
    return None if best is None else (best[1], best[2], best[3])


def _fill(
    row: dict[str, Any], fix: LocalizerFix, turn_deg: float, world: Any, gnss_xy: Any
) -> None:
    lon, lat = world.lonlat_from_world(fix.world_xy)[0]
    cov = np.asarray(fix.cov_xy_m2)
    d = np.asarray(fix.world_xy) - gnss_xy
    row.update(
        lat_deg=float(lat),
        lon_deg=float(lon),
        std_east_m=math.sqrt(cov[0, 0]),
        std_north_m=math.sqrt(cov[1, 1]),
        offset_east_m=float(d[0]),
        offset_north_m=float(d[1]),
        offset_m=float(np.hypot(*d)),
    )
    if fix.has_heading:
        row["yaw_deg"] = bearing_deg(fix.yaw_rad + math.radians(turn_deg))
        if math.isfinite(row.get("gimbal_yaw_deg", math.nan)):
            row["yaw_minus_gimbal_deg"] = math.degrees(
                wrap_angle(math.radians(row["yaw_deg"] - row["gimbal_yaw_deg"]))
            )


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(PHOTOS_COLUMNS)
        for r in rows:
            w.writerow(
                [r["file"]]
                + [repr(float(r[c])) if c in r else "" for c in PHOTOS_COLUMNS[1:-1]]
                + [r["status"]]
            )


def _geojson(rows: list[dict[str, Any]]) -> dict[str, Any]:
    feats = []
    for r in rows:
        geom = None
        if "lat_deg" in r:
            geom = {"type": "Point", "coordinates": [r["lon_deg"], r["lat_deg"]]}
        props = {k: v for k, v in r.items() if k not in ("lat_deg", "lon_deg")}
        feats.append({"type": "Feature", "geometry": geom, "properties": json_safe(props)})
    return {"type": "FeatureCollection", "features": feats}
