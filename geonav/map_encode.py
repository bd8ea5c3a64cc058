"""Encoding a map's reference views: all at once, in tiles, or with another map's encoder.

`geonav map train` fits an encoder and then encodes every reference view with it. The
views are rendered as they are encoded (`geonav.refmap.store.ViewsOnDemand`) once they
would not fit in memory. A tile is a run of `TILE_REFERENCES` consecutive references
(on an area map, a strip of one track): `encode_tile` encodes one from the map folder
and the encoder's bytes alone, so tiles can be encoded anywhere the map's folder and
orthophoto can be read (`replay.cluster.RayTileEncoder` runs them as Ray tasks), and
their codes, concatenated in order, are the codes `encode_all` gives in one process,
batch for batch.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from geonav.codes.encoder import Encoder, open_encoder
from geonav.errors import InputError
from geonav.localize.kernel import turned_null_peaks
from geonav.refmap.codestore import ENCODER_FILES, MANIFEST
from geonav.refmap.store import ReferenceMap, ViewsOnDemand

ENCODE_BATCH = 256
"""Views encoded at once."""
TILE_REFERENCES = 64 * ENCODE_BATCH
"""References in a tile (a whole number of batches: tiles encode batch for batch as one
process does)."""
TURNED_NULL_VIEWS = 2000
"""Views of the map's ground at random headings behind its turned null (`turned_null`)."""

TileEncoder = Callable[[ReferenceMap, Path], npt.NDArray[np.float32]]
"""Encodes every reference of a map with the encoder in a file, (N, D) float32 codes in
grid order (`replay.cluster.RayTileEncoder`)."""


def encode_all(
    encoder: Encoder,
    views: Any,
    batch: int = ENCODE_BATCH,
    progress: bool = False,
) -> npt.NDArray[np.float32]:
    """Codes of every view, (N, D) float32 (`views`: an array or `ViewsOnDemand`)."""
    out = [
        encoder.encode(views[i : i + batch])
        for i in tqdm(
            range(0, len(views), batch),
            desc="encode",
            unit="batch",
            disable=not progress,
            leave=False,
        )
    ]
    return np.concatenate(out)


def tile_ranges(n: int, tile: int = TILE_REFERENCES) -> list[tuple[int, int]]:
    """The (start, stop) reference ranges of a map of `n` references cut into tiles."""
    if tile < 1 or tile % ENCODE_BATCH:
        raise ValueError(f"tile must be a positive multiple of {ENCODE_BATCH}, got {tile}")
    return [(a, min(a + tile, n)) for a in range(0, n, tile)]


def encode_tile(
    map_dir: str, encoder_bytes: bytes, encoder_name: str, start: int, stop: int
) -> npt.NDArray[np.float32]:
    """Codes of references [start, stop) of the map in `map_dir`, (stop - start, D).

    Args:
        map_dir: The map folder (its grid and orthophoto are read; nothing is written).
        encoder_bytes: The encoder file's contents (`ENCODER_FILES`).
        encoder_name: Its file name (the suffix says which kind it is).
        start: First reference.
        stop: One past the last.
    """
    import cv2

    cv2.setNumThreads(1)  # a tile is one core's work
    with tempfile.TemporaryDirectory() as tmp:
        file = Path(tmp) / Path(encoder_name).name
        file.write_bytes(encoder_bytes)
        encoder = open_encoder(file, threads=1)
        refmap = ReferenceMap.open(map_dir)
        try:
            return encode_all(encoder, ViewsOnDemand(refmap, start, stop))
        finally:
            refmap.close()


def encoder_from(source: Path | str) -> Path:
    """The encoder file that `source` names: a map folder with codes, or the file itself.

    Raises:
        InputError: Neither an encoder file (``.onnx``, ``.npz``) nor a map with one.
    """
    src = Path(source)
    if src.is_dir():
        manifest = src / MANIFEST
        try:
            enc = json.loads(manifest.read_text()).get("encoder") or {}
        except (OSError, ValueError) as exc:
            raise InputError(f"{manifest}: expected a map's manifest ({exc})") from None
        if not enc.get("file"):
            raise InputError(f"{src}: the map has no encoder (run geonav map train on it)")
        src = src / enc["file"]
    if src.suffix not in (".onnx", ".npz") or not src.is_file():
        raise InputError(f"{src}: expected an encoder file (.onnx or .npz) or a map folder")
    return src


def encoder_file_kind(file: Path) -> str:
    """``ae`` or ``pca``, from an encoder file's name."""
    return next(k for k, name in ENCODER_FILES.items() if Path(name).suffix == file.suffix)


def check_encoder_fits(encoder: Encoder, refmap: ReferenceMap, file: Path) -> None:
    """Refuse an encoder that takes images of another size than the map's views."""
    hw = getattr(encoder, "input_hw", None)
    cam = refmap.camera
    if hw is not None and tuple(hw) != (cam.height_px, cam.width_px):
        raise InputError(
            f"{file}: takes {hw[1]}x{hw[0]} px images, and the map's views are "
            f"{cam.width_px}x{cam.height_px} px (rebuild the map with --camera "
            f"{hw[1]}x{hw[0]})"
        )


def turned_null(
    refmap: ReferenceMap,
    encoder: Encoder,
    codes: npt.NDArray[np.float32],
    views: int = TURNED_NULL_VIEWS,
    seed: int = 0,
) -> npt.NDArray[np.float64]:
    """The map's null from its own ground seen at random headings (`turned_null_peaks`).

    `views` poses of the grid (seeded), each turned to a heading drawn uniformly, rendered
    as the references are and encoded; the localizer's peak must beat their
    `LocalizerConfig.null_quantile` too.
    """
    rng = np.random.default_rng([seed, 7])
    j = rng.choice(len(refmap), min(views, len(refmap)), replace=False)
    poses = refmap.grid.world_xyyaw[j].copy()
    poses[:, 2] = rng.uniform(-math.pi, math.pi, len(j))
    turned = encode_all(encoder, refmap.renderer.render_batch(poses))
    far = refmap.camera.footprint_m(refmap.altitude_m)[1]
    where = refmap.null_positions
    return turned_null_peaks(codes, where, turned, where[j], far, seed=seed)
