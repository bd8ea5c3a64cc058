"""`geonav map build | train | calibrate`: the reference map, its codes and calibration.

Each takes ``--config FILE`` (its ``[map.build]``, ``[map.train]`` or ``[map.calibrate]``
table) and records what it ran with in MAP/config.toml, beside the map's parts (not one
of them: the manifest's checksums do not cover it).
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from replay.cli.args import (
    Parser,
    add_gsd_option,
    count,
    field_of_view,
    heading,
    image_size,
    non_negative,
    positive,
    positive_int,
    preset_names,
    progress,
)
from replay.cli.configfile import CONFIG_TOML, Section

if TYPE_CHECKING:
    from replay.cli.settings import MapBuildSettings, MapCalibrateSettings, MapTrainSettings


def _build_settings() -> type[MapBuildSettings]:
    from replay.cli.settings import MapBuildSettings

    return MapBuildSettings


def _train_settings() -> type[MapTrainSettings]:
    from replay.cli.settings import MapTrainSettings

    return MapTrainSettings


def _calibrate_settings() -> type[MapCalibrateSettings]:
    from replay.cli.settings import MapCalibrateSettings

    return MapCalibrateSettings


BUILD = Section("map.build", _build_settings)
TRAIN = Section("map.train", _train_settings)
CALIBRATE = Section("map.calibrate", _calibrate_settings)


# -- commands -----------------------------------------------------------------------------------


def _cmd_map_build(args: argparse.Namespace) -> None:
    from geonav.errors import InputError
    from geonav.refmap.store import build_map

    s = BUILD.resolve(args)
    if (args.path is None) == (args.area is None):
        raise InputError("geonav map build: give --path PATH or --area POLYGON (one of them)")
    out = build_map(
        args.ortho,
        args.path,
        args.out,
        altitude_m=s.altitude_m,
        grid_config=s.grid,
        camera=s.nadir_camera,
        ortho_crs=s.ortho_crs,
        cache_views=s.cache_views,
        overwrite=args.overwrite,
        progress=progress(args),
        area_file=args.area,
        track_spacing_m=s.track_spacing_m,
    )
    BUILD.write(Path(out) / CONFIG_TOML, s)
    print(out)


def _cmd_map_train(args: argparse.Namespace) -> None:
    from geonav.config import ConfigError
    from geonav.map_train import train_map

    s = TRAIN.resolve(args)
    if s.preset not in preset_names():  # --preset is checked by argparse: the file
        raise ConfigError(
            args.config, "map.train.preset", f"expected one of {preset_names()}, got {s.preset!r}"
        )
    config = Path(args.map) / CONFIG_TOML
    others = TRAIN.read_others(config)  # storing the codes replaces the map folder
    out = train_map(
        args.map,
        encoder_kind=s.encoder,
        preset=s.preset,
        epochs=s.epochs,
        code_dtype=s.code_dtype,
        workdir=args.workdir,
        resume=args.resume,
        device=s.device,
        threads=s.threads,
        progress=progress(args),
        max_steps=s.max_steps,
        max_train_views=s.max_train_views,
        select=s.select,
        calibration_views=s.calibration_views,
        input_norm=s.input_norm,
        code_dim=s.code_dim,
        encoder_file=args.encoder_file,
        tiles=_tiles(args),
    )
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, rank 0 writes the map
        TRAIN.write(Path(out) / CONFIG_TOML, s, others)
    print(out)


def _tiles(args: argparse.Namespace) -> Any:
    """A Ray tile encoder when --workers or --address asks for one, else None."""
    if args.workers is None and args.address is None:
        return None
    from replay.cluster import RayTileEncoder

    workers = args.workers or os.cpu_count() or 1
    return RayTileEncoder(workers, args.address, progress=progress(args))


def _cmd_map_calibrate(args: argparse.Namespace) -> None:
    from geonav.map_calibrate import calibrate_map

    if args.pairs is not None:
        _cross_date(args)
        return
    s = CALIBRATE.resolve(args)
    cal = calibrate_map(
        args.map, views=s.views, altitude_spread_m=s.altitude_spread_m, threads=s.threads
    )
    assert cal is not None  # noqa: S101 (strict)
    CALIBRATE.write(Path(args.map) / CONFIG_TOML, s)
    view = (
        f"{cal.view_fraction:.2f} over {cal.view_length_m:.2f} m"
        if cal.view_fraction > 0
        else "none"
    )
    print(
        f"{args.map}: {cal.accepted}/{cal.views} fixes accepted, covariance scale "
        f"{cal.cov_scale:.4g}, heading variance scale {cal.yaw_var_scale:.3g} "
        f"({cal.yaw_var_scale_given_altitude:.3g} given the altitude error, "
        f"{math.degrees(cal.yaw_per_altitude_rad_per_m):.2f} deg/m); error model: "
        f"beta {cal.coloured_fraction:.2f}, decorrelation {cal.decorrelation_along_per_m:.2f} "
        f"/m along, {cal.decorrelation_cross_per_m:.1f} /m across, view part {view}"
    )


def _cross_date(args: argparse.Namespace) -> None:
    from geonav.localize.calibration_store import stored_calibration
    from geonav.refmap.store import ReferenceMap
    from replay.runs.cross_date_calibrate import calibrate_cross_date, pair_places

    work = args.work or Path(args.map).with_name(Path(args.map).name + ".cross_date")
    places = pair_places(args.pairs, work, args.map, gsd_m=args.gsd)
    model, rows = calibrate_cross_date(args.map, places, work, progress=progress(args))
    refmap = ReferenceMap.open(args.map)
    try:
        same = stored_calibration(refmap)
    finally:
        refmap.close()
    against = f" (same date: {same.cov_scale:.4g})" if same is not None else ""
    for name, r in rows.items():
        print(f"  {name}: {r['accepted']}/{r['frames']} fixes accepted, RMSE {r['rmse_m']:.2f} m")
    print(
        f"{args.map}: cross-date model from {len(model.places)} places, covariance scale "
        f"{model.cov_scale:.4g}{against}, beta {model.coloured_fraction:.2f}, decorrelation "
        f"{model.decorrelation_per_m:.3f} /m, registration sigma {model.bias_sigma_m:.2f} m; "
        "geonav nav --calibration cross-date uses it"
    )


# -- parsers ------------------------------------------------------------------------------------


def add_command(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add `map build`, `map train` and `map calibrate` to the `geonav` subcommands."""
    mp = sub.add_parser("map", help="reference maps", parents=[common])
    msub = mp.add_subparsers(dest="map_command", required=True, parser_class=Parser)
    _add_build(msub, common)
    _add_train(msub, common)
    _add_calibrate(msub, common)


def _add_build(msub: Any, common: argparse.ArgumentParser) -> None:
    build = msub.add_parser(
        "build",
        parents=[common],
        help="lay the reference grid along a path (or over an area) and write MAP/",
        description="Lay reference poses every SPACING metres along the path and every SPACING "
        "metres across it out to +-LATERAL (paper III-A: 0.5 m and 5 m give 42 poses per "
        "metre), check every view (WxH pixels over HFOV, from ALTITUDE) lies on the "
        "orthophoto, and write MAP/manifest.json with the grid and the camera, and "
        "MAP/config.toml with the settings. Views are rendered on demand (or "
        "cached with --cache).",
    )
    inputs = build.add_argument_group("inputs")
    inputs.add_argument(
        "--ortho", type=Path, required=True, help="GeoTIFF, or PNG/JPEG/BMP + world file"
    )
    BUILD.option(
        inputs,
        "--ortho-crs",
        key="ortho_crs",
        metavar="CRS",
        help="CRS of an orthophoto whose file has none (EPSG code, WKT, PROJ)",
    )
    inputs.add_argument(
        "--path",
        type=Path,
        default=None,
        help="planned path: GeoJSON LineString (WGS84), KML, GPX, or CSV x,y / lat,lon",
    )
    inputs.add_argument(
        "--area",
        type=Path,
        default=None,
        metavar="POLYGON",
        help="instead of --path, cover a region: a GeoJSON Polygon (WGS84) or a CSV of its "
        "vertices, with parallel tracks at --heading (default: the polygon's long axis) "
        "joined into one path",
    )
    algo = build.add_argument_group("algorithm")
    BUILD.add_config_option(algo)
    BUILD.option(
        algo,
        "--altitude",
        key="altitude_m",
        type=positive("altitude in metres"),
        help="camera height above ground, metres (default: %(default)s)",
    )
    BUILD.option(
        algo,
        "--camera",
        key="camera",
        type=image_size,
        metavar="WxH",
        help="the reference views' size in px; the map's encoder takes this size, and the "
        "autoencoder needs multiples of 32 (default: %(default)s)",
    )
    BUILD.option(
        algo,
        "--hfov",
        key="hfov_deg",
        type=field_of_view,
        metavar="DEG",
        help="their horizontal field of view, degrees; a narrower one gives a smaller "
        "footprint, for a small orthophoto (default: %(default)s)",
    )
    BUILD.option(
        algo,
        "--spacing",
        key="grid.spacing_m",
        type=positive("spacing in metres"),
        help="grid step along and across the path, metres (default: %(default)s)",
    )
    BUILD.option(
        algo,
        "--lateral",
        key="grid.lateral_m",
        type=non_negative,
        help="largest lateral offset, metres (default: %(default)s)",
    )
    BUILD.option(
        algo,
        "--heading",
        key="grid.heading_deg",
        type=heading,
        metavar="tangent|DEG",
        help="view heading: the path tangent, or constant degrees CCW from east",
    )
    BUILD.option(
        algo,
        "--track-spacing",
        key="track_spacing_m",
        type=positive("spacing in metres"),
        metavar="M",
        help="with --area: distance between tracks, metres (default: 2 LATERAL + SPACING, "
        "the corridors abutting)",
    )
    output = build.add_argument_group("output")
    output.add_argument("--out", type=Path, required=True, help="map folder to write")
    BUILD.option(
        output,
        "--cache",
        key="cache_views",
        action="store_true",
        help="also render every view to views.npy",
    )
    output.add_argument("--overwrite", action="store_true", help="replace an existing MAP")
    build.set_defaults(func=_cmd_map_build)


def _add_train(msub: Any, common: argparse.ArgumentParser) -> None:
    train = msub.add_parser(
        "train",
        parents=[common],
        help="fit the encoder on the map's views and store their codes",
        description="Fit PCA on the map's own reference views (on edges: the best measured "
        "on real imagery, of the same date or years older than the flight) or train the "
        "paper's autoencoder on them (--encoder ae, torch; the default on an area map); "
        "export the encoder, encode every reference view "
        "with it and store the codes in MAP (int8, or float16), "
        "and the settings in MAP/config.toml.",
    )
    inputs = train.add_argument_group("inputs")
    inputs.add_argument("map", type=Path, help="map folder (geonav map build)")
    inputs.add_argument(
        "--encoder-file",
        type=Path,
        default=None,
        metavar="FILE_OR_MAP",
        help="encode with this encoder instead of fitting one: an .onnx or .npz file, or a "
        "map folder with codes (its encoder; the same camera size). The training options "
        "are then not used",
    )
    algo = train.add_argument_group("algorithm")
    TRAIN.add_config_option(algo)
    TRAIN.option(
        algo,
        "--encoder",
        key="encoder",
        choices=["ae", "pca"],
        help="ae (the paper's autoencoder, --preset) or pca (PCA of the views, on edges: "
        "the best measured on real imagery of the same or other dates; with --input-norm "
        "unit the raw-pixel baseline) (default: pca on a corridor map, ae on an area map, "
        "whose whole-map search needs the autoencoder's codes)",
    )
    TRAIN.option(
        algo,
        "--preset",
        key="preset",
        choices=preset_names(),
        help="autoencoder preset (geonav.codes.config.PRESETS) (default: %(default)s)",
    )
    TRAIN.option(
        algo, "--epochs", key="epochs", type=positive_int, help="override the preset's epochs"
    )
    TRAIN.option(
        algo,
        "--input-norm",
        key="input_norm",
        choices=["unit", "lcn", "grad"],
        help="input preprocessing: unit (v / 255), lcn (local contrast), grad (locally "
        "normalised gradient magnitude: edges, for maps years older than the flight) "
        "(default: the preset's for ae, grad for pca)",
    )
    TRAIN.option(
        algo,
        "--code-dim",
        key="code_dim",
        type=positive_int,
        help="code length (default: the preset's for ae, 256 for pca)",
    )
    TRAIN.option(
        algo,
        "--calibration-views",
        key="calibration_views",
        type=count,
        help="live views that calibrate the fix covariance afterwards (geonav map calibrate); "
        "0 skips it (default: %(default)s)",
    )
    TRAIN.option(algo, "--device", key="device", help="cpu or cuda (default: cuda if present)")
    TRAIN.option(
        algo,
        "--threads",
        key="threads",
        type=positive_int,
        help="onnxruntime threads when encoding the map (default: %(default)s)",
    )
    tiles = train.add_argument_group(
        "tiles", "encode the map tile by tile as Ray tasks (replay.cluster.RayTileEncoder)"
    )
    tiles.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="encode on an embedded local Ray of this many workers (default: in this process)",
    )
    tiles.add_argument(
        "--address",
        default=None,
        help="encode on the Ray cluster at ray://HOST:PORT or HOST:PORT (its nodes need "
        "geonav, and MAP and its orthophoto at the same path)",
    )
    output = train.add_argument_group("output")
    TRAIN.option(
        output,
        "--code-dtype",
        key="code_dtype",
        choices=["float16", "int8"],
        help="how codes are stored (default: %(default)s)",
    )
    output.add_argument(
        "--workdir", type=Path, default=None, help="checkpoints (default: MAP.train beside the map)"
    )
    output.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    train.set_defaults(func=_cmd_map_train)


def _add_calibrate(msub: Any, common: argparse.ArgumentParser) -> None:
    cal = msub.add_parser(
        "calibrate",
        parents=[common],
        help="(re)calibrate a trained map's fix covariance",
        description="Render live views between the grid points of the map's held-out "
        "stations under the six lighting conditions with sensor effects, taken from up to "
        "--altitude-spread off the map's altitude; localize them as the navigator does and "
        "store in MAP's manifest the covariance scale that makes their NEES right, the "
        "heading variance scale and how the heading errs with the altitude, and the model of "
        "how consecutive fixes' errors correlate (from sequences of views as a flight sees "
        "them, and from pairs of views a few centimetres apart, as at rest). geonav map "
        "train runs this at the "
        "end; run it again after changing the map's codes or to calibrate with more views. "
        "With --pairs, fit instead the map's cross-date fix error model on other places "
        "imaged on two dates: a map of each place from its older image (this map's camera, "
        "altitude and grid, its encoder fitted as this map's was), a simulated flight over "
        "its newer one, the localizer on every frame; the covariance scale, the "
        "correlation of the fix errors along the flight and the maps' registration error "
        "go into MAP's manifest for geonav nav --calibration cross-date.",
    )
    inputs = cal.add_argument_group("inputs")
    inputs.add_argument("map", type=Path, help="map folder with codes (geonav map train)")
    inputs.add_argument(
        "--pairs",
        type=Path,
        default=None,
        metavar="DIR",
        help="fit the cross-date model on the image pairs DIR/A/NAME, DIR/B/NAME (or "
        "DIR/PLACE/im1.png, im2.png, the older date first): other places than the map's",
    )
    add_gsd_option(inputs)
    inputs.add_argument(
        "--work",
        type=Path,
        default=None,
        metavar="DIR",
        help="with --pairs: where the places' maps, flights and runs go (default: "
        "MAP.cross_date beside the map)",
    )
    algo = cal.add_argument_group("algorithm")
    CALIBRATE.add_config_option(algo)
    CALIBRATE.option(
        algo,
        "--views",
        key="views",
        type=count,
        help="live views at random poses (plus up to 900 in sequences, 300 in turns and "
        "750 in pairs) (default: %(default)s)",
    )
    CALIBRATE.option(
        algo,
        "--altitude-spread",
        key="altitude_spread_m",
        type=non_negative,
        metavar="M",
        help="take the views up to this far above or below the map's altitude, m; 0: at "
        "the map's altitude (default: %(default)s, the simulator's altitude wobble)",
    )
    CALIBRATE.option(
        algo,
        "--threads",
        key="threads",
        type=positive_int,
        help="onnxruntime threads (default: %(default)s)",
    )
    cal.set_defaults(func=_cmd_map_calibrate)
