"""The code store: codes written, reopened memory-mapped, windowed, and every refusal."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from geonav.codes.encoder import PcaEncoder
from geonav.errors import InputError
from geonav.geo.ortho import write_geotiff
from geonav.localize.calibration_store import (
    cross_date_model,
    store_cross_date_model,
    stored_calibration,
)
from geonav.localize.cross_date_model import CrossDateModel
from geonav.map_train import train_map
from geonav.refmap.codestore import dequantise, quantise, write_codes
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from tests.conftest import textured


@pytest.fixture
def tiny_map(tmp_path: Path) -> Path:
    ortho = tmp_path / "tiny.tif"
    x0, y0 = 580000.0, 6697000.0
    write_geotiff(ortho, textured(800, 1100, seed=5), "EPSG:32634", (0.15, 0, x0, 0, -0.15, y0))
    path = tmp_path / "path.csv"
    path.write_text(f"x,y\n{x0 + 55},{y0 - 60}\n{x0 + 110},{y0 - 60}\n")
    return build_map(ortho, path, tmp_path / "map", grid_config=GridConfig(0.5, 2.0))


def test_quantisation_round_trip() -> None:
    rng = np.random.default_rng(0)
    c = rng.normal(size=(50, 64)).astype(np.float32)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    for dtype, tol in (("float16", 1e-3), ("int8", 1.0 / 127)):
        stored = quantise(c, dtype)
        assert np.abs(dequantise(stored) - c).max() <= tol * np.abs(c).max()
    assert quantise(c, "int8").dtype == np.int8 and quantise(c, "int8").nbytes == c.size
    # A map written with a per-vector scale (code = q * scale / 127) reads back the same.
    q = quantise(c, "int8")
    scale = np.abs(c).max(axis=1)
    assert np.abs(dequantise(q, scale) - c).max() <= np.abs(c).max() / 127
    with pytest.raises(ValueError, match="dtype"):
        quantise(c, "int4")


@pytest.mark.parametrize("dtype", ["float16", "int8"])
def test_pca_codes_stored_memory_mapped_and_windowed(tiny_map: Path, dtype: str) -> None:
    train_map(tiny_map, encoder_kind="pca", code_dtype=dtype, calibration_views=0)
    m = ReferenceMap.open(tiny_map)
    try:
        assert m.has_codes and isinstance(m._codes, np.memmap)
        manifest = m.manifest
        assert manifest["encoder"]["kind"] == "pca" and manifest["codes"]["dtype"] == dtype
        sl = m.window(20.0, 4.0)
        inside = np.flatnonzero(np.abs(m.grid.station_m - 20.0) <= 4.0)
        assert np.array_equal(np.arange(len(m))[sl], inside)
        codes = m.codes(sl)
        assert codes.shape == (len(inside), m.encoder().code_dim)
        assert np.allclose(np.linalg.norm(codes, axis=1), 1.0, atol=0.02)
        # The stored code of a view is what the map's encoder makes of it now.
        again = m.encoder().encode(m.views(inside[:5]))
        assert np.abs(again - codes[:5]).max() < (1e-3 if dtype == "float16" else 0.02)
        # Codes discriminate: each view's best match over the window is itself.
        sims = codes @ m.encoder().encode(m.views(inside)).T
        assert (np.argmax(sims, axis=0) == np.arange(len(inside))).mean() > 0.95
    finally:
        m.close()


def _store(tiny_map: Path) -> Path:
    train_map(tiny_map, encoder_kind="pca", calibration_views=0)  # the store, not the NEES
    return tiny_map


def test_refuses_a_tampered_array(tiny_map: Path) -> None:
    root = _store(tiny_map)
    codes = np.load(root / "codes.npy")
    codes[3, 0] += 1
    np.save(root / "codes.npy", codes)
    with pytest.raises(InputError, match=r"codes\.npy: sha256 differs"):
        ReferenceMap.open(root)


def test_refuses_a_missing_part(tiny_map: Path) -> None:
    root = _store(tiny_map)
    (root / "codes.npy").unlink()
    with pytest.raises(InputError, match=r"codes\.npy: missing part"):
        ReferenceMap.open(root)


def test_refuses_a_newer_format(tiny_map: Path) -> None:
    root = _store(tiny_map)
    m = json.loads((root / "manifest.json").read_text())
    m["format_version"] = 999
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(InputError, match="newer"):
        ReferenceMap.open(root)


def test_refuses_an_encoder_whose_hash_does_not_match(tiny_map: Path, tmp_path: Path) -> None:
    root = _store(tiny_map)
    views = np.random.default_rng(1).integers(0, 255, (40, 160, 320), dtype=np.uint8)
    PcaEncoder.fit(views, code_dim=8).save(tmp_path / "other.npz")
    shutil.copyfile(tmp_path / "other.npz", root / "encoder_pca.npz")
    with pytest.raises(InputError, match="encoder sha256 does not match"):
        ReferenceMap.open(root)


def test_a_write_killed_halfway_leaves_the_old_map(
    tiny_map: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    before = sorted(p.name for p in tiny_map.iterdir())
    real_save = np.save

    def dying_save(file: object, arr: object, *a: object, **k: object) -> None:
        if str(file).endswith("codes.npy"):
            real_save(file, arr)  # type: ignore[arg-type]
            raise KeyboardInterrupt("killed halfway")
        real_save(file, arr, *a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(np, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        write_codes(tiny_map, _pca_file(tiny_map), "pca", np.ones((len(_grid(tiny_map)), 4)))
    monkeypatch.undo()
    assert sorted(p.name for p in tiny_map.iterdir()) == before
    assert not [p for p in tiny_map.parent.iterdir() if p.name.startswith(".map.")]
    m = ReferenceMap.open(tiny_map)  # the map as it was: valid, no codes
    assert not m.has_codes
    m.close()


def test_a_partial_folder_never_opens_as_a_store(tiny_map: Path, tmp_path: Path) -> None:
    # What a SIGKILL leaves: the temporary sibling, without its manifest or with parts missing.
    root = _store(tiny_map)
    partial = tmp_path / ".map.xyz.tmp"
    shutil.copytree(root, partial)
    (partial / "code_scale.npy").unlink(missing_ok=True)
    (partial / "codes.npy").unlink()
    with pytest.raises(InputError):
        ReferenceMap.open(partial)
    (partial / "manifest.json").unlink()
    with pytest.raises(InputError, match=r"manifest\.json"):
        ReferenceMap.open(partial)


def _grid(root: Path) -> np.ndarray:
    return np.load(root / "station_m.npy")


def _pca_file(root: Path) -> Path:
    views = np.random.default_rng(2).integers(0, 255, (20, 160, 320), dtype=np.uint8)
    return PcaEncoder.fit(views, code_dim=4).save(root.parent / "pca.npz")


def test_new_codes_drop_the_calibration_of_the_old(
    tiny_map: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # A covariance scale fitted on one encoder's codes says nothing of another's.
    root = _store(tiny_map)
    store_cross_date_model(root, CrossDateModel(cov_scale=0.05))
    assert cross_date_model(root).cov_scale == 0.05
    with caplog.at_level("WARNING", logger="geonav.refmap.codestore"):
        write_codes(root, _pca_file(root), "pca", np.ones((len(_grid(root)), 4)))
    assert "cross-date" in caplog.text and "dropped" in caplog.text
    assert "calibration" not in json.loads((root / "manifest.json").read_text())
    with pytest.raises(InputError, match="no cross-date calibration"):
        cross_date_model(root)
    m = ReferenceMap.open(root)
    try:
        assert stored_calibration(m) is None
    finally:
        m.close()
