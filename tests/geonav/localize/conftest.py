"""A small textured map with PCA codes, shared by the localizer's tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from geonav.codes.encoder import PcaEncoder
from geonav.geo.ortho import write_geotiff
from geonav.refmap.codestore import write_codes
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from tests.conftest import textured

SPACING = 0.5
"""Grid spacing of the kernel map [m]."""


@pytest.fixture(scope="module")
def kernel_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 30 m path over a textured orthophoto, grid 0.5 m out to +-2 m, PCA codes."""
    tmp = tmp_path_factory.mktemp("kmap")
    ortho = tmp / "tex.tif"
    x0, y0 = 580000.0, 6697000.0
    write_geotiff(ortho, textured(800, 1000, seed=2), "EPSG:32634", (0.15, 0, x0, 0, -0.15, y0))
    path = tmp / "path.csv"
    path.write_text(f"x,y\n{x0 + 55},{y0 - 60}\n{x0 + 85},{y0 - 60}\n")
    root = build_map(ortho, path, tmp / "map", grid_config=GridConfig(SPACING, 2.0))
    m = ReferenceMap.open(root)
    try:
        views = m.views(np.arange(len(m)))
    finally:
        m.close()
    pca = PcaEncoder.fit(views[::3], code_dim=64)
    write_codes(root, pca.save(tmp / "pca.npz"), "pca", pca.encode(views))
    return root


@pytest.fixture
def refmap(kernel_map: Path) -> Iterator[ReferenceMap]:
    m = ReferenceMap.open(kernel_map)
    yield m
    m.close()
