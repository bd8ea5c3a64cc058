"""`geonav map build --camera WxH --hfov DEG`: the map's reference camera, and the encoders
that `geonav map train` fits for it."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from geonav.codes.encoder import PcaEncoder
from geonav.errors import InputError
from geonav.geo.ortho import write_geotiff
from geonav.imaging.camera import NadirCamera
from geonav.map_train import train_map
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from tests.conftest import geonav, one_line_exit_2, textured

X0, Y0 = 580000.0, 6697000.0
"""Top-left corner of the orthophoto (EPSG:32634); it is 150 m wide and 105 m tall."""


def _main_exit_2(argv: list[str | Path], capsys: pytest.CaptureFixture[str], *words: str) -> None:
    """`geonav ARGV` in this process (no interpreter start): exit 2, one line naming `words`."""
    from replay.cli.main import main

    try:
        status = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        status = int(exc.code or 0)
    err = capsys.readouterr().err
    assert status == 2, err
    assert err.count("\n") == 1 and err.startswith("geonav: error: "), err
    for word in words:
        assert word in err, (word, err)


@pytest.fixture(scope="module")
def edge(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """An orthophoto, and a 40 m path 30 m from its south edge: the default camera's views
    (80 m across at 40 m) leave it, those of a 60 deg camera (46 m across) do not."""
    d = tmp_path_factory.mktemp("edge")
    ortho = d / "t.tif"
    write_geotiff(ortho, textured(700, 1000, seed=4), "EPSG:32634", (0.15, 0, X0, 0, -0.15, Y0))
    path = d / "path.csv"
    path.write_text(f"x,y\n{X0 + 40},{Y0 - 75}\n{X0 + 80},{Y0 - 75}\n")
    return ortho, path


@pytest.fixture(scope="module")
def narrow_map(edge: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The edge path's map with a 256x128 camera over 60 deg, built by the CLI."""
    ortho, path = edge
    out = tmp_path_factory.mktemp("narrow") / "map"
    res = geonav("map", "build", "--ortho", ortho, "--path", path, "--out", out,
                 "--lateral", "2", "--camera", "256x128", "--hfov", "60", "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    return out


def _camera(map_dir: Path) -> dict[str, float]:
    return dict(json.loads((map_dir / "manifest.json").read_text())["camera"])


def test_map_build_camera_is_stored_and_its_footprint_checked(
    edge: tuple[Path, Path], narrow_map: Path, tmp_path: Path
) -> None:
    ortho, path = edge
    cam = _camera(narrow_map)
    assert (cam["width_px"], cam["height_px"], cam["hfov_deg"]) == (256, 128, 60.0)
    assert cam["gsd_m"] == pytest.approx(NadirCamera(256, 128, 60.0).gsd_m(40.0))
    m = ReferenceMap.open(narrow_map)
    try:
        assert m.camera == NadirCamera(256, 128, 60.0)
        assert m.view(0).shape == (128, 256)
    finally:
        m.close()
    # The default 90 deg camera's views reach 40 m to the side: off the map.
    res = geonav("map", "build", "--ortho", ortho, "--path", path, "--out", tmp_path / "wide",
                 "--lateral", "2")  # fmt: skip
    one_line_exit_2(res, "leaves the map", "80 m x 40 m")
    assert not (tmp_path / "wide").exists()


def test_map_build_camera_round_trips_through_config_toml(
    edge: tuple[Path, Path], narrow_map: Path, tmp_path: Path
) -> None:
    ortho, path = edge
    table = tomllib.loads((narrow_map / "config.toml").read_text())["map"]["build"]
    assert table["camera"] == "256x128" and table["hfov_deg"] == 60.0
    again = tmp_path / "again"
    res = geonav("map", "build", "--ortho", ortho, "--path", path, "--out", again,
                 "--config", narrow_map / "config.toml", "-q")  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert _camera(again) == {**_camera(narrow_map), "altitude_m": 40.0}
    assert tomllib.loads((again / "config.toml").read_text())["map"]["build"] == table
    # A flag over the file: the default field of view leaves the map again.
    res = geonav("map", "build", "--ortho", ortho, "--path", path, "--out", tmp_path / "wide",
                 "--config", narrow_map / "config.toml", "--hfov", "90")  # fmt: skip
    one_line_exit_2(res, "leaves the map")


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--camera", "320"], "WIDTHxHEIGHT"),
        (["--camera", "0x160"], "at least 1x1"),
        (["--camera", "320x160.5"], "WIDTHxHEIGHT"),
        (["--hfov", "200"], "(0, 180)"),
        (["--hfov", "0"], "(0, 180)"),
        (["--hfov", "wide"], "degrees"),
    ],
)
def test_bad_camera_flags_areone_line_exit_2(
    edge: tuple[Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    flags: list[str],
    says: str,
) -> None:
    ortho, path = edge
    argv: list[str | Path] = ["map", "build", "--ortho", ortho, "--path", path,
                              "--out", tmp_path / "m", *flags]  # fmt: skip
    _main_exit_2(argv, capsys, flags[0], says, repr(flags[1]))
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize(
    ("line", "key", "says"),
    [
        ('camera = "320"', "map.build.camera", "WIDTHxHEIGHT"),
        ("camera = 320", "map.build.camera", "a string"),
        ("hfov_deg = 200.0", "map.build.hfov_deg", "(0, 180)"),
    ],
)
def test_bad_camera_in_a_config_file_names_the_file_and_key(
    edge: tuple[Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    line: str,
    key: str,
    says: str,
) -> None:
    ortho, path = edge
    cfg = tmp_path / "bad.toml"
    cfg.write_text(f"[map.build]\n{line}\n")
    argv: list[str | Path] = ["map", "build", "--ortho", ortho, "--path", path,
                              "--out", tmp_path / "m", "--config", cfg]  # fmt: skip
    _main_exit_2(argv, capsys, str(cfg), key, says)
    assert not (tmp_path / "m").exists()


def _small_map(edge: tuple[Path, Path], out: Path, camera: NadirCamera) -> Path:
    ortho, path = edge
    return build_map(ortho, path, out, grid_config=GridConfig(0.5, 1.0), camera=camera)


def test_pca_map_train_fits_the_map_camera(edge: tuple[Path, Path], tmp_path: Path) -> None:
    root = _small_map(edge, tmp_path / "map", NadirCamera(256, 128, 60.0))
    res = geonav("map", "train", root, "--encoder", "pca", "--calibration-views", "0", "-q")
    assert res.returncode == 0, res.stderr
    m = ReferenceMap.open(root)
    try:
        codes = m.codes()
        assert codes.shape[0] == len(m) and np.isfinite(codes).all()
        enc = m.encoder()
        views = m.views(np.arange(0, len(m), 37))
        assert views.shape[1:] == (128, 256)
        assert np.abs(enc.encode(views) - codes[::37]).max() < 0.5 / 127 + 1e-3  # int8
        # The localizer takes live views at the map camera's size and finds them.
        from geonav.localize.localizer import Localizer

        loc = Localizer(m, enc)
        i = len(m) // 2
        fix = loc.localize(m.view(i), float(m.grid.station_m[i]))
        assert np.hypot(*(fix.world_xy - m.grid.world_xyyaw[i, :2])) < 1.0
        with pytest.raises(ValueError, match=r"\(128, 256\)"):
            loc.localize(np.zeros((160, 320), np.uint8), float(m.grid.station_m[i]))
    finally:
        m.close()


def test_pca_map_train_keeps_a_square_camera_square(
    edge: tuple[Path, Path], tmp_path: Path
) -> None:
    from geonav.map_train import pca_small_hw

    assert pca_small_hw(NadirCamera()) == (40, 80)  # as before the camera was a choice
    assert pca_small_hw(NadirCamera(64, 32)) == (32, 64)  # never enlarged
    root = _small_map(edge, tmp_path / "map", NadirCamera(96, 96, 40.0))
    train_map(root, encoder_kind="pca", calibration_views=0)
    m = ReferenceMap.open(root)
    try:
        enc = m.encoder()
        assert isinstance(enc, PcaEncoder) and enc.small_hw == pca_small_hw(m.camera) == (57, 57)
        assert m.codes().shape[0] == len(m)
    finally:
        m.close()


def test_autoencoder_map_train_exports_the_map_camera_size(
    edge: tuple[Path, Path], tmp_path: Path
) -> None:
    pytest.importorskip("torch")
    from geonav.codes.encoder import OnnxEncoder

    root = _small_map(edge, tmp_path / "map", NadirCamera(256, 128, 60.0))
    train_map(root, encoder_kind="ae", preset="tiny", epochs=1, max_steps=2, select="loss",
              workdir=tmp_path / "w", calibration_views=0)  # fmt: skip
    m = ReferenceMap.open(root)
    try:
        enc = m.encoder()
        assert isinstance(enc, OnnxEncoder) and enc.input_hw == (128, 256)
        assert m.manifest["encoder"]["config"]["input_hw"] == [128, 256]
        codes = m.codes()
        assert codes.shape == (len(m), 32) and np.isfinite(codes).all()
        again = enc.encode(m.views(np.arange(0, len(m), 53)))
        assert np.abs(again - codes[::53]).max() < 0.5 / 127 + 1e-3  # int8
    finally:
        m.close()


def test_autoencoder_refuses_a_camera_not_a_multiple_of_its_step(
    edge: tuple[Path, Path], tmp_path: Path
) -> None:
    root = _small_map(edge, tmp_path / "map", NadirCamera(250, 128, 60.0))
    with pytest.raises(InputError) as info:
        train_map(root, encoder_kind="ae", preset="tiny", calibration_views=0)
    message = str(info.value)
    assert "\n" not in message and str(root) in message
    assert "multiples of 32" in message and "250x128" in message and "224x128" in message
    assert "codes" not in json.loads((root / "manifest.json").read_text())
    # The CLI says it in one line, exit 2.
    res = geonav("map", "train", root, "--encoder", "ae", "--calibration-views", "0")
    one_line_exit_2(res, str(root), "multiples of 32", "--camera")
