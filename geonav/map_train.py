"""`geonav map train`: fit an encoder on a map's own reference views and store the codes.

The reference views are rendered from the map's orthophoto (seeded by the grid
itself, nothing random), split by station into training and held-out
validation views, the encoder is fitted (the autoencoder with torch, or PCA),
exported (ONNX for the autoencoder), every reference view is encoded with the
exported encoder exactly as the flight will encode its live images
(onnxruntime, no torch), and the codes are written into the map folder.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.codes.config import PRESETS, AutoencoderConfig
from geonav.codes.encoder import (
    INPUT_NORMS,
    Encoder,
    OnnxEncoder,
    PcaEncoder,
    fit_whitening,
    open_encoder,
)
from geonav.errors import InputError
from geonav.imaging.camera import NadirCamera
from geonav.localize.calibration import CALIBRATION_VIEWS
from geonav.localize.calibration_views import live_renderer
from geonav.map_calibrate import VAL_BLOCK_STATIONS, calibrate_map, split_train_val
from geonav.map_encode import (
    TileEncoder,
    check_encoder_fits,
    encode_all,
    encoder_file_kind,
    encoder_from,
    turned_null,
)
from geonav.refmap.codestore import write_codes
from geonav.refmap.retrieval import HeldOutRetrieval
from geonav.refmap.store import VIEWS_IN_MEMORY_BYTES, ReferenceMap, ViewsOnDemand

logger = logging.getLogger(__name__)

PCA_PIXELS = 40 * 80
"""The PCA baseline works on views shrunk to about this many pixels (40 x 80 for the
default 320 x 160 camera), keeping the camera's aspect ratio."""
PCA_INPUT_NORM = "grad"
"""The PCA encoder's input unless told otherwise: edges (locally normalised gradient
magnitude), which match across dates where raw grey values do not (docs/results.md
sections 7 and 17)."""
PCA_CODE_DIM = 256
"""The PCA encoder's code length unless told otherwise."""


def default_encoder(refmap: ReferenceMap) -> str:
    """The encoder `train_map` fits when none is named: ``pca`` or ``ae``.

    PCA on edges on a corridor map: it matches real imagery of other dates, and real
    photos of the same date, far better than the autoencoder (docs/results.md sections
    15.1, 17, 18 and 26). The `cpu` autoencoder on an area map, whose whole-map search PCA
    on edges cannot make over repeating fields (its null lies above every peak, section 25).
    """
    return "ae" if refmap.is_area else "pca"


def pca_small_hw(camera: NadirCamera) -> tuple[int, int]:
    """The (height, width) the PCA baseline shrinks a map's views to [px].

    About `PCA_PIXELS` pixels with the camera's aspect ratio, never more than the view
    has: (40, 80) for the default 320 x 160 camera (and for 256 x 128).
    """
    h, w = camera.height_px, camera.width_px
    k = min(1.0, math.sqrt(PCA_PIXELS / (h * w)))
    return max(1, round(h * k)), max(1, round(w * k))


def autoencoder_config(
    root: Path,
    camera: NadirCamera,
    preset: str,
    epochs: int | None = None,
    input_norm: str | None = None,
    code_dim: int | None = None,
) -> AutoencoderConfig:
    """The preset's `AutoencoderConfig` with the overrides, for the map's camera size.

    Raises:
        InputError: An unknown preset, or a camera the preset's network cannot take (its
            width and height must be multiples of the network's step, 2 ** len(channels));
            the message names the map folder and the sizes allowed.
    """
    if preset not in PRESETS:
        raise InputError(f"--preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    cfg = PRESETS[preset]
    step = 2 ** len(cfg.channels)
    w, h = camera.width_px, camera.height_px
    if w % step or h % step:
        near = f"{max(step, w // step * step)}x{max(step, h // step * step)}"
        raise InputError(
            f"{root}: the {preset!r} autoencoder takes views whose width and height are "
            f"multiples of {step} px, and the map's camera is {w}x{h}; rebuild the map with "
            f"geonav map build --camera WxH (e.g. {near}), or use --encoder pca"
        )
    overrides: dict[str, Any] = {"input_hw": (h, w)}
    if epochs is not None:
        overrides["epochs"] = epochs
    if input_norm is not None:
        overrides["input_norm"] = input_norm
    if code_dim is not None:
        overrides["code_dim"] = code_dim
    try:
        return replace(cfg, **overrides)
    except ValueError as exc:
        raise InputError(f"{root}: cannot train the {preset!r} autoencoder: {exc}") from None


def train_map(
    map_dir: Path | str,
    encoder_kind: str | None = None,
    preset: str = "cpu",
    epochs: int | None = None,
    code_dtype: str = "int8",
    workdir: Path | str | None = None,
    resume: bool = False,
    device: str | None = None,
    threads: int = 2,
    progress: bool = False,
    max_steps: int | None = None,
    max_train_views: int | None = None,
    select: str = "retrieval",
    calibration_views: int = CALIBRATION_VIEWS,
    input_norm: str | None = None,
    code_dim: int | None = None,
    encoder_file: Path | str | None = None,
    tiles: TileEncoder | None = None,
) -> Path:
    """Train the map's encoder, store its codes and calibrate the fix covariance.

    Args:
        map_dir: A map folder (`geonav map build`).
        encoder_kind: ``ae`` (the paper's autoencoder) or ``pca`` (PCA of the views, on
            edges unless `input_norm` says otherwise, `PCA_INPUT_NORM`: the best measured
            across dates); None: `default_encoder`.
        preset: Autoencoder preset (`geonav.codes.config.PRESETS`), built for the map
            camera's view size (`autoencoder_config`).
        epochs: Override the preset's epochs.
        code_dtype: ``int8`` (D bytes a view) or ``float16`` (2 D).
        workdir: Checkpoints go here (default: ``<MAP>.train`` beside the map).
        resume: Continue from the checkpoint in `workdir`.
        device: ``cpu``, ``cuda`` or None for automatic.
        threads: onnxruntime threads when encoding the map.
        progress: Show progress bars.
        max_steps: Stop training after this many optimizer steps (tests).
        max_train_views: Fit on at most this many of the training views, evenly spread
            along the path (a quick model for a long map); every view is still encoded.
        select: How the autoencoder's epoch is chosen: ``retrieval`` (the highest best-match
            rate of live views rendered between the grid points of the held-out stations,
            `geonav.refmap.retrieval.HeldOutRetrieval`) or ``loss`` (the lowest validation loss).
            Reconstruction loss keeps falling while the codes' discrimination does not, so
            the default is retrieval.
        calibration_views: Live views (held-out stations, six lighting conditions) that
            calibrate the localizer's covariance (`geonav.localize.calibration`); 0 skips it.
        input_norm: The encoder's input preprocessing (`geonav.codes.encoder.INPUT_NORMS`);
            None: the preset's for ``ae``, `PCA_INPUT_NORM` for ``pca`` (``unit`` is the
            raw-pixel baseline).
        code_dim: Length of the codes; None: the preset's for ``ae``, `PCA_CODE_DIM` for
            ``pca``.
        encoder_file: Encode with this encoder instead of fitting one: an ``.onnx`` or
            ``.npz`` file, or a map folder with codes (its encoder; the same camera size).
            `encoder_kind` and the training arguments are then not used.
        tiles: Encode the references tile by tile with this (`geonav.map_encode`,
            `replay.cluster.RayTileEncoder`); None: all in this process.

    Returns:
        The map folder.

    Raises:
        InputError: Bad arguments, or a map camera the autoencoder cannot take.
    """
    root = Path(map_dir)
    if select not in ("retrieval", "loss"):
        raise InputError(f"--select: expected retrieval or loss, got {select!r}")
    if input_norm is not None and input_norm not in INPUT_NORMS:
        raise InputError(f"--input-norm: expected one of {INPUT_NORMS}, got {input_norm!r}")
    if code_dim is not None and code_dim < 1:
        raise InputError(f"--code-dim: expected a positive integer, got {code_dim}")
    enc_from = None if encoder_file is None else encoder_from(encoder_file)
    refmap = ReferenceMap.open(root)
    try:
        if encoder_kind is None and enc_from is None:
            encoder_kind = default_encoder(refmap)
            logger.info(
                "%s: fitting %s, the default for %s map (--encoder %s for the other)",
                root,
                "PCA on edges" if encoder_kind == "pca" else "the cpu autoencoder",
                "an area" if refmap.is_area else "a corridor",
                "ae" if encoder_kind == "pca" else "pca",
            )
        _train_map(
            refmap,
            encoder_kind or "file",
            preset,
            epochs,
            code_dtype,
            workdir,
            resume,
            device,
            threads,
            progress,
            max_steps,
            max_train_views,
            select,
            input_norm,
            code_dim,
            enc_from,
            tiles,
        )
    finally:
        refmap.close()
    if calibration_views > 0 and int(os.environ.get("RANK", "0")) == 0:
        calibrate_map(root, calibration_views, threads=threads, strict=False)
    return root


def _train_map(
    refmap: ReferenceMap,
    encoder_kind: str,
    preset: str,
    epochs: int | None,
    code_dtype: str,
    workdir: Path | str | None,
    resume: bool,
    device: str | None,
    threads: int,
    progress: bool,
    max_steps: int | None,
    max_train_views: int | None,
    select: str,
    input_norm: str | None = None,
    code_dim: int | None = None,
    encoder_file: Path | None = None,
    tiles: TileEncoder | None = None,
) -> Path:
    root = refmap.root
    cfg = None
    if encoder_file is not None:
        encoder_kind = "file"
    elif encoder_kind == "ae":  # refuse a camera the network cannot take before rendering
        cfg = autoencoder_config(root, refmap.camera, preset, epochs, input_norm, code_dim)
    t0 = time.perf_counter()
    views: Any = ViewsOnDemand(refmap)  # rendered as encoded: too many to hold at once
    fits = len(refmap) * refmap.camera.width_px * refmap.camera.height_px <= VIEWS_IN_MEMORY_BYTES
    if fits and (encoder_kind == "ae" or tiles is None):  # training needs them all anyway
        views = refmap.views(np.arange(len(refmap)), progress=progress)
    render_s = time.perf_counter() - t0
    station = refmap.grid.station_m
    info: dict[str, Any] = {"render_s": render_s, "num_views": len(views)}
    t0 = time.perf_counter()
    encoder: Encoder
    with tempfile.TemporaryDirectory() as tmp:
        if encoder_file is not None:  # another map's, or one fitted elsewhere
            encoder = open_encoder(encoder_file, threads=threads)
            check_encoder_fits(encoder, refmap, encoder_file)
            enc_file, encoder_kind = encoder_file, encoder_file_kind(encoder_file)
            info["preset"] = "file"
            info["encoder_from"] = str(encoder_file)
        elif encoder_kind == "pca":
            train, _ = split_train_val(station, 0.1, seed=0, block_stations=VAL_BLOCK_STATIONS)
            pca = PcaEncoder.fit(
                views[np.flatnonzero(train)[:: max(1, int(train.sum()) // 8000)]],
                code_dim=code_dim or PCA_CODE_DIM,
                small_hw=pca_small_hw(refmap.camera),
                norm=input_norm or PCA_INPUT_NORM,
            )
            enc_file = pca.save(Path(tmp) / "encoder_pca.npz")
            encoder = pca
            info["preset"] = "pca"
            info["input_norm"] = pca.norm
        elif cfg is not None:
            enc_file, train_info = _train_ae(
                refmap,
                views,
                max_train_views,
                preset,
                cfg,
                workdir,
                resume,
                device,
                progress,
                max_steps,
                Path(tmp),
                select,
            )
            info.update(train_info)
            if int(os.environ.get("RANK", "0")) != 0:
                return root  # under torchrun, rank 0 alone encodes and writes the store
            encoder = OnnxEncoder(enc_file, threads=threads)
        else:
            raise InputError(f"--encoder: expected ae or pca, got {encoder_kind!r}")
        info["fit_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if tiles is not None:  # tile by tile, wherever `tiles` runs them
            codes = tiles(refmap, Path(enc_file))
            info["encoded_in_tiles"] = True
        else:
            codes = encode_all(encoder, views, progress=progress)
        info["encode_s"] = time.perf_counter() - t0
        info["codes_per_s"] = len(views) / max(info["encode_s"], 1e-9)
        turned = turned_null(refmap, encoder, codes)
        info["turned_null_peaks"] = [round(float(v), 4) for v in turned]
        return write_codes(root, enc_file, encoder_kind, codes, dtype=code_dtype, info=info)


def _train_ae(
    refmap: ReferenceMap,
    views: npt.NDArray[np.uint8],
    max_train_views: int | None,
    preset: str,
    cfg: AutoencoderConfig,
    workdir: Path | str | None,
    resume: bool,
    device: str | None,
    progress: bool,
    max_steps: int | None,
    tmp: Path,
    select: str,
) -> tuple[Path, dict[str, Any]]:
    """Train `cfg`'s autoencoder (`autoencoder_config`: the map's camera size) on the views."""
    try:
        from geonav.codes.autoencoder import Autoencoder
        from geonav.codes.export import encode_torch, export_onnx
        from geonav.codes.train import train_autoencoder
    except ImportError as exc:  # torch is the train extra
        raise InputError(
            f"training the autoencoder needs torch: pip install 'geonav[train]' ({exc})"
        ) from None
    root, station = refmap.root, refmap.grid.station_m
    train, val = split_train_val(station, cfg.val_fraction, cfg.seed, VAL_BLOCK_STATIONS)
    train_idx, val_idx = np.flatnonzero(train), np.flatnonzero(val)
    if max_train_views is not None and len(train_idx) > max_train_views:
        keep_every = math.ceil(len(train_idx) / max_train_views)  # the same share of val
        train_idx = train_idx[np.linspace(0, len(train_idx) - 1, max_train_views).astype(int)]
        val_idx = val_idx[::keep_every]
    # The whitening is fitted on (a subsample of) the training views' raw codes.
    fit_idx = train_idx[:: max(1, len(train_idx) // 4000)]

    def whitened(model: Autoencoder) -> Callable[[npt.NDArray[np.uint8]], npt.NDArray[np.float32]]:
        w = fit_whitening(encode_torch(model, views[fit_idx], normalise=False))
        return lambda v: encode_torch(model, v, whitening=w)

    score_fn = None
    check = None
    if select == "retrieval" and len(val_idx):
        path = refmap.path
        try:
            check = HeldOutRetrieval.build(
                refmap.grid, path, live_renderer(refmap, cfg.seed), station[val], seed=cfg.seed + 1
            )
        except ValueError as exc:  # a path too short for a +-4 m window: select by loss
            logger.warning("no held-out retrieval check (%s); selecting by validation loss", exc)
        if check is not None:
            ref_views = views[check.ref_index]

            def score_fn(model: Autoencoder) -> float:
                return check.score(whitened(model), ref_views)

    work = Path(workdir) if workdir is not None else root.with_name(root.name + ".train")
    work.mkdir(parents=True, exist_ok=True)
    result = train_autoencoder(
        views[train_idx],
        views[val_idx],
        cfg,
        work,
        resume=resume,
        device=device,
        progress=progress,
        max_steps=max_steps,
        score_fn=score_fn,
    )
    # Whiten the codes with the statistics of the training views (see WhitenedEncoder).
    raw = encode_torch(result.model, views[fit_idx], normalise=False)
    whitening = fit_whitening(raw)
    enc_file = export_onnx(result.model, tmp / "encoder.onnx", cfg.input_hw, whitening=whitening)
    info = {
        "preset": preset,
        "config": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()},
        "history": result.history,
        "best_val_loss": result.best_val_loss,
        "selected_by": "retrieval" if score_fn is not None else "loss",
        "best_epoch": result.best_epoch,
        "held_out_hit_rate": None if math.isnan(result.best_score) else result.best_score,
        "held_out_live_views": 0 if check is None else len(check.live_views),
        "held_out_scores": result.scores,
        "best_step": result.best_step,
        "seconds_per_epoch": result.seconds_per_epoch,
        "whitening": {"fitted_on_views": len(fit_idx), "eps_rel": 1e-3},
        "train_views": len(train_idx),
        "val_views": len(val_idx),
    }
    return enc_file, info
