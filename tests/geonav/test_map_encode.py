"""Encoding a map in tiles on Ray, and with another map's encoder: the same store."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geonav.errors import InputError
from geonav.geo.ortho import write_geotiff
from geonav.map_encode import ENCODE_BATCH, encoder_from, tile_ranges
from geonav.map_train import train_map
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, ViewsOnDemand, build_map
from replay.cluster import RayTileEncoder
from tests.conftest import geonav, one_line_exit_2, textured

GEONAV = [sys.executable, "-m", "replay.cli"]


def _port() -> int:
    """A loopback port nothing listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _map(tmp_path: Path, name: str) -> Path:
    ortho = tmp_path / "t.tif"
    x0, y0 = 580000.0, 6697000.0
    if not ortho.exists():
        write_geotiff(ortho, textured(700, 1000, seed=4), "EPSG:32634", (0.15, 0, x0, 0, -0.15, y0))
    path = tmp_path / "path.csv"
    path.write_text(f"x,y\n{x0 + 50},{y0 - 55}\n{x0 + 95},{y0 - 55}\n")
    return build_map(ortho, path, tmp_path / name, grid_config=GridConfig(0.5, 1.0))


def test_tile_ranges_cover_the_map_in_whole_batches() -> None:
    ranges = tile_ranges(1000, 512)
    assert ranges == [(0, 512), (512, 1000)]
    assert tile_ranges(0) == []
    with pytest.raises(ValueError, match="multiple"):
        tile_ranges(10, ENCODE_BATCH + 1)


def test_tiles_on_ray_store_the_codes_of_one_process(tmp_path: Path) -> None:
    first = _map(tmp_path, "a")
    train_map(first, encoder_kind="pca", calibration_views=0)
    second = _map(tmp_path, "b")  # the same map, encoded with a's encoder in 2 tiles on Ray
    train_map(second, encoder_file=first, tiles=RayTileEncoder(2, tile=ENCODE_BATCH),
              calibration_views=0)  # fmt: skip
    a, b = (json.loads((m / "manifest.json").read_text()) for m in (first, second))
    assert a["num_references"] > ENCODE_BATCH  # more than one tile
    # one checksummed store, byte for byte the same codes and encoder
    assert b["parts"]["codes.npy"] == a["parts"]["codes.npy"]
    assert b["encoder"]["sha256"] == a["encoder"]["sha256"]
    assert b["encoder"]["encoded_in_tiles"] and b["encoder"]["encoder_from"].endswith(".npz")
    m = ReferenceMap.open(second)
    try:  # and they are the codes of the views, from the stored encoder
        idx = np.arange(0, len(m), 37)
        again = m.encoder().encode(m.views(idx))
        assert np.abs(again - m.codes(idx)).max() < 0.5 / 127 + 1e-3
        part = ViewsOnDemand(m, 100, 140)
        assert len(part) == 40 and np.array_equal(part[3:5], m.views(np.array([103, 104])))
    finally:
        m.close()
    # the command: --encoder-file and --workers (tiles of 16,384: one here)
    third = _map(tmp_path, "c")
    res = geonav("map", "train", str(third), "--encoder-file", str(first / "encoder_pca.npz"),
                 "--workers", "2", "--calibration-views", "0", "--quiet")  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    c = json.loads((third / "manifest.json").read_text())
    assert c["parts"]["codes.npy"] == a["parts"]["codes.npy"] and c["encoder"]["encoded_in_tiles"]


def test_encoder_from_refuses_what_is_not_an_encoder(tmp_path: Path) -> None:
    bare = _map(tmp_path, "bare")
    with pytest.raises(InputError, match="has no encoder"):
        encoder_from(bare)
    (tmp_path / "x.txt").write_text("no")
    with pytest.raises(InputError, match=r"expected an encoder file \(.onnx or .npz\)"):
        encoder_from(tmp_path / "x.txt")
    res = geonav("map", "train", str(bare), "--encoder-file", str(bare), "--quiet")
    one_line_exit_2(res, str(bare), "has no encoder")
    pca = tmp_path / "other"
    train_map(_map(tmp_path, "other"), encoder_kind="pca", calibration_views=0)
    quick = {
        "RAY_CLIENT_INITIAL_CONNECTION_TIMEOUT_S": "1",
        "RAY_CLIENT_MAX_CONNECTION_TIMEOUT_S": "2",
    }  # Ray Client's retries, made short
    res = subprocess.run(
        [*GEONAV, "map", "train", str(bare), "--encoder-file", str(pca), "--address",
         f"ray://127.0.0.1:{_port()}", "--calibration-views", "0", "--quiet"],
        capture_output=True, text=True, timeout=120, check=False, env={**os.environ, **quick},
    )  # fmt: skip
    one_line_exit_2(res, "--address ray://127.0.0.1:", "no Ray cluster")
    res = geonav("map", "train", str(bare), "--encoder-file", str(pca), "--address",
                 f"127.0.0.1:{_port()}", "--quiet")  # fmt: skip
    one_line_exit_2(res, "--address 127.0.0.1:", "nothing answers there")
