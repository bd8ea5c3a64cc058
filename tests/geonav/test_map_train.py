"""`geonav map train` with the autoencoder: the epoch is chosen by held-out retrieval."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from geonav.geo.ortho import write_geotiff
from geonav.map_train import train_map
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from tests.conftest import textured


def test_autoencoder_map_is_selected_by_held_out_retrieval(tmp_path: Path) -> None:
    ortho = tmp_path / "t.tif"
    x0, y0 = 580000.0, 6697000.0
    write_geotiff(ortho, textured(800, 1100, seed=5), "EPSG:32634", (0.15, 0, x0, 0, -0.15, y0))
    path = tmp_path / "path.csv"
    path.write_text(f"x,y\n{x0 + 55},{y0 - 60}\n{x0 + 100},{y0 - 60}\n")
    root = build_map(ortho, path, tmp_path / "map", grid_config=GridConfig(0.5, 1.0))
    train_map(
        root,
        encoder_kind="ae",
        preset="tiny",
        epochs=2,
        workdir=tmp_path / "w",
        calibration_views=0,
    )
    m = ReferenceMap.open(root)
    try:
        enc = m.manifest["encoder"]
        assert enc["selected_by"] == "retrieval" and enc["held_out_live_views"] == 300
        scores = [h["score"] for h in enc["history"]]
        assert len(scores) == 2 and all(0.0 <= s <= 1.0 for s in scores)
        assert enc["best_epoch"] == 1 + int(np.argmax(scores))
        assert enc["held_out_hit_rate"] == max(scores)
        codes = m.codes()
        assert codes.shape == (len(m), 32)
        # The stored codes are what the exported encoder gives (to int8's half step).
        assert m.manifest["codes"]["dtype"] == "int8"
        again = m.encoder().encode(m.views(np.arange(0, len(m), 97)))
        assert np.abs(again - codes[::97]).max() < 0.5 / 127 + 1e-3
    finally:
        m.close()
