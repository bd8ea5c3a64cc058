from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geonav.errors import InputError
from geonav.geo.ortho import write_geotiff
from geonav.imaging.render import Renderer
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from tests.conftest import textured


@pytest.fixture
def tiny(tmp_path: Path) -> tuple[Path, Path]:
    """A 150 m x 120 m textured UTM orthophoto and a 40 m path through its middle."""
    ortho = tmp_path / "tiny.tif"
    x0, y0 = 580000.0, 6697000.0
    write_geotiff(ortho, textured(800, 1000, seed=2), "EPSG:32634", (0.15, 0, x0, 0, -0.15, y0))
    path = tmp_path / "path.csv"
    path.write_text(f"x,y\n{x0 + 55},{y0 - 60}\n{x0 + 95},{y0 - 60}\n")
    return ortho, path


def test_build_open_and_views_on_demand_match_the_cache(
    tiny: tuple[Path, Path], tmp_path: Path
) -> None:
    ortho, path = tiny
    cfg = GridConfig(spacing_m=1.0, lateral_m=2.0)
    plain = build_map(ortho, path, tmp_path / "m1", grid_config=cfg)
    cached = build_map(ortho, path, tmp_path / "m2", grid_config=cfg, cache_views=True)
    a, b = ReferenceMap.open(plain), ReferenceMap.open(cached)
    try:
        assert len(a) == len(b) == 41 * 5
        assert a.manifest["num_references"] == len(a)
        assert a.manifest["grid"]["lateral_per_station"] == 5
        idx = [0, 17, len(a) - 1]
        assert np.array_equal(a.views(idx), b.views(idx))
        assert np.array_equal(a.view(17), b.view(17))
        direct = Renderer(a.ortho, a.camera, 40.0).render(a.grid.world_xyyaw[17])
        assert np.array_equal(a.view(17), direct)
        assert a.grid.world_xyyaw[20:25, 2] == pytest.approx(0.0, abs=0.03)  # heading east
    finally:
        a.close()
        b.close()


def test_refusals(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    ortho, path = tiny
    m = build_map(ortho, path, tmp_path / "m", grid_config=GridConfig(1.0, 1.0))
    with pytest.raises(InputError, match="already exists"):
        build_map(ortho, path, m)
    build_map(ortho, path, m, grid_config=GridConfig(1.0, 1.0), overwrite=True)

    np.save(m / "station_m.npy", np.zeros(3))
    with pytest.raises(InputError, match="sha256 differs"):
        ReferenceMap.open(m)
    build_map(ortho, path, m, grid_config=GridConfig(1.0, 1.0), overwrite=True)
    (m / "lateral_index.npy").unlink()
    with pytest.raises(InputError, match="missing part"):
        ReferenceMap.open(m)
    build_map(ortho, path, m, grid_config=GridConfig(1.0, 1.0), overwrite=True)
    manifest = json.loads((m / "manifest.json").read_text())
    manifest["format_version"] = 99
    (m / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match="newer"):
        ReferenceMap.open(m)
    with pytest.raises(InputError, match=r"manifest\.json"):
        ReferenceMap.open(tmp_path)


def test_failed_build_leaves_nothing(
    tiny: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ortho, path = tiny

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("killed halfway")

    monkeypatch.setattr(Renderer, "render_batch", boom)
    with pytest.raises(RuntimeError, match="killed halfway"):
        build_map(ortho, path, tmp_path / "m", cache_views=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["path.csv", "tiny.tif"]


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("x,y\n", "at least 2"),
        ("x,y\n580050,6696940\n", "at least 2"),
        ("x,y\n580050,nan\n580060,6696940\n", "finite"),
        ("", "empty"),
    ],
)
def test_bad_paths(tiny: tuple[Path, Path], tmp_path: Path, content: str, match: str) -> None:
    ortho, _ = tiny
    bad = tmp_path / "bad.csv"
    bad.write_text(content)
    with pytest.raises(InputError, match=match) as err:
        build_map(ortho, bad, tmp_path / "m")
    assert "bad.csv" in str(err.value)
    assert not (tmp_path / "m").exists()


def test_bad_altitude(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    ortho, path = tiny
    for alt in (0.0, -5.0, float("nan")):
        with pytest.raises(InputError, match="altitude"):
            build_map(ortho, path, tmp_path / "m", altitude_m=alt)
