"""Reference codes in the map folder: quantised, memory-mapped, verified.

`write_codes` adds an encoder and the codes of every reference view to a map
folder built by `geonav map build`, rewriting the folder atomically (a
temporary sibling holding the old parts and the new ones, then a rename)::

    MAP/encoder.onnx | MAP/encoder_pca.npz   the encoder (its sha256 in the manifest)
    MAP/codes.npy                            (N, D) float16, or int8: D bytes a view

Codes are L2-normalised before quantisation, so an int8 code needs no scale: it is
read back as q / |q|. float16 keeps about three significant digits of every inner
product and int8 about two; `bench/encoder.py` measures what that does to the kernel.
Maps written with a per-vector scale (``code_scale.npy``, code = q * scale / 127) are
still read.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError
from geonav.files import atomic_dir, sha256_file

logger = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]
MANIFEST = "manifest.json"
"""The map folder's manifest: format, camera, grid, georeference, parts and their sha256."""
CODE_DTYPES = ("float16", "int8")
CODES = "codes.npy"
SCALE = "code_scale.npy"
ENCODER_FILES = {"ae": "encoder.onnx", "pca": "encoder_pca.npz"}


def quantise(codes: npt.ArrayLike, dtype: str) -> npt.NDArray[Any]:
    """Codes (N, D) float, L2-normalised -> the stored array.

    int8 stores round(127 * c / max|c|) per vector and no scale: a unit code is its
    quantised vector over that vector's norm (`dequantise`).
    """
    c = np.asarray(codes, dtype=np.float32)
    if dtype == "float16":
        return c.astype(np.float16)
    if dtype == "int8":
        peak = np.abs(c).max(axis=1)
        safe = np.where(peak > 0, peak, 1.0)[:, None]
        return np.clip(np.rint(c / safe * 127.0), -127, 127).astype(np.int8)
    raise ValueError(f"dtype must be one of {CODE_DTYPES}, got {dtype!r}")


def dequantise(stored: npt.ArrayLike, scale: npt.ArrayLike | None = None) -> F32:
    """Inverse of `quantise`, float32 (N, D).

    int8 rows are read over their norm (the codes are unit vectors), or times
    ``scale / 127`` where a map stored a per-vector scale.
    """
    s = np.asarray(stored)
    x = s.astype(np.float32)
    if scale is not None:
        return x * (np.asarray(scale, np.float32)[:, None] / np.float32(127.0))
    if s.dtype == np.int8:
        norm = np.linalg.norm(x, axis=-1, keepdims=True)
        out: F32 = (x / np.where(norm > 0, norm, 1.0)).astype(np.float32)
        return out
    return x


def write_codes(
    map_dir: Path | str,
    encoder_file: Path | str,
    encoder_kind: str,
    codes: npt.ArrayLike,
    dtype: str = "float16",
    info: dict[str, Any] | None = None,
) -> Path:
    """Store an encoder and the codes of every reference view in a map folder, atomically.

    A calibration the map held (same date or cross-date) was of the codes replaced, and is
    dropped.

    Args:
        map_dir: A map folder (`geonav map build`).
        encoder_file: The encoder to store (``.onnx`` for ae, ``.npz`` for pca).
        encoder_kind: ``ae`` or ``pca``.
        codes: (N, D) L2-normalised codes of the map's N reference views, grid order.
        dtype: ``float16`` or ``int8``.
        info: Extra facts for the manifest (preset, training history, timings).

    Returns:
        The map folder.
    """
    root = Path(map_dir)
    manifest = json.loads((root / MANIFEST).read_text())
    c = np.asarray(codes, dtype=np.float32)
    n = int(manifest["num_references"])
    if c.ndim != 2 or len(c) != n:
        raise ValueError(f"codes must be ({n}, D) for this map, got {c.shape}")
    if encoder_kind not in ENCODER_FILES:
        raise ValueError(f"encoder_kind must be one of {sorted(ENCODER_FILES)}")
    stored = quantise(c, dtype)
    parts: dict[str, str] = {
        k: v
        for k, v in manifest["parts"].items()
        if k not in (CODES, SCALE, *ENCODER_FILES.values())
    }
    with atomic_dir(root, overwrite=True) as tmp:
        for name in [*parts, MANIFEST]:
            _link_or_copy(root / name, tmp / name)
        if manifest.get("views_cache"):
            _link_or_copy(root / manifest["views_cache"], tmp / manifest["views_cache"])
        enc_name = ENCODER_FILES[encoder_kind]
        shutil.copyfile(encoder_file, tmp / enc_name)
        np.save(tmp / CODES, stored)
        parts[CODES] = sha256_file(tmp / CODES)
        enc_sha = sha256_file(tmp / enc_name)
        parts[enc_name] = enc_sha
        manifest["parts"] = parts
        manifest["encoder"] = {
            "kind": encoder_kind,
            "file": enc_name,
            "sha256": enc_sha,
            "code_dim": int(c.shape[1]),
            "normalisation": "l2",
            **(info or {}),
        }
        stale = manifest.pop("calibration", None)
        manifest["codes"] = {
            "file": CODES,
            "dtype": dtype,
            "scale_file": None,
            "bytes_per_reference": int(stored.itemsize * c.shape[1]),
        }
        (tmp / MANIFEST).unlink()
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    if stale:
        logger.warning(
            "%s: its calibration (%s) was of the codes now replaced: dropped (geonav map "
            "calibrate MAP makes a new one)",
            root,
            ", ".join(k for k in ("same date", "cross-date") if _has(stale, k)),
        )
    logger.info(
        "stored %d codes (%s, D=%d) and the %s encoder in %s",
        n,
        dtype,
        c.shape[1],
        encoder_kind,
        root,
    )
    return root


def _has(calibration: dict[str, Any], kind: str) -> bool:
    """Does a manifest's calibration hold the same-date or the cross-date part?"""
    return "cov_scale" in calibration if kind == "same date" else "cross_date" in calibration


def _link_or_copy(src: Path, dst: Path) -> None:
    """Hard-link (same file system, no copy of a large array) or copy."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def check_encoder(root: Path, manifest: dict[str, Any]) -> None:
    """Refuse a map whose stored encoder does not match the manifest's hash."""
    enc = manifest.get("encoder")
    if not enc:
        return
    path = root / enc["file"]
    if not path.is_file():
        raise InputError(f"{path}: missing part of the map (the encoder)")
    if sha256_file(path) != enc["sha256"]:
        raise InputError(
            f"{path}: encoder sha256 does not match the manifest (the codes were made by "
            "another encoder)"
        )
    if manifest.get("codes") is None:
        raise InputError(f"{root / MANIFEST}: has an encoder but no codes")
    if not isinstance(manifest["codes"].get("dtype"), str) or (
        manifest["codes"]["dtype"] not in CODE_DTYPES
    ):
        raise InputError(f"{root / MANIFEST}: codes dtype must be one of {CODE_DTYPES}")
