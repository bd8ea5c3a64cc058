"""``--config FILE`` as a user meets it: one-line errors, flags over the file, round trips."""

from __future__ import annotations

import json
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.world.build import write_world
from tests.conftest import geonav, one_line_exit_2


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """A 45 m map (PCA codes, +-2 m across) and a 12 s flight, made with the CLI itself."""
    d = tmp_path_factory.mktemp("tiny")
    files = write_world(d / "w.tif", size_m=(260.0, 180.0), seed=3)
    with Orthophoto.open(files.ortho) as o:
        line = PathPolyline.from_waypoints(read_waypoints(files.path), o.world)
        crs_xy = o.world.crs_from_world(line.point_at(np.linspace(0.0, 45.0, 10)))
    path = d / "path.csv"
    path.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in crs_xy.tolist()))
    m = d / "map"
    r = geonav("map", "build", "--ortho", files.ortho, "--path", path, "--out", m,
               "--lateral", "2", "-q")  # fmt: skip
    assert r.returncode == 0, r.stderr
    r = geonav("map", "train", m, "--encoder", "pca", "--calibration-views", "0", "-q")
    assert r.returncode == 0, r.stderr
    (d / "sim.toml").write_text(
        '[sim.flight]\nimu_preset = "none"\nseed = 1\n\n'
        "[sim.flight.trajectory]\nduration_s = 12.0\nstart_station_m = 5.0\n"
        "lateral_wander_m = 0.5\n"
    )
    flight = d / "flight"
    r = geonav("sim", "flight", "--map", m, "--out", flight, "--config", d / "sim.toml",
               "--imu-noise", "adis16448", "-q")  # fmt: skip
    assert r.returncode == 0, r.stderr
    return m, flight, d


def test_map_folder_config_holds_the_build_and_train_tables(
    tiny: tuple[Path, Path, Path],
) -> None:
    m, _, _ = tiny
    tables = tomllib.loads((m / "config.toml").read_text())
    assert tables["map"]["build"]["grid"] == {"spacing_m": 0.5, "lateral_m": 2.0}
    assert "heading_deg" not in tables["map"]["build"]["grid"]  # None: left out (tangent)
    assert tables["map"]["train"]["encoder"] == "pca"
    assert tables["map"]["train"]["calibration_views"] == 0
    # Not one of the map's checksummed parts: the map still opens.
    manifest = json.loads((m / "manifest.json").read_text())
    assert "config.toml" not in manifest["parts"]


def test_sim_flight_reads_its_table_and_flags_override_it(tiny: tuple[Path, Path, Path]) -> None:
    _, flight, _ = tiny
    from replay.flight.reader import Flight

    source = Flight.open(flight).meta.source
    assert source["trajectory"]["lateral_wander_m"] == 0.5
    assert source["trajectory"]["duration_s"] == 12.0
    assert source["imu_preset"] == "adis16448"  # the flag, over the file's "none"


def test_nav_config_round_trip_reproduces_the_trajectory_byte_for_byte(
    tiny: tuple[Path, Path, Path],
) -> None:
    m, flight, d = tiny
    first, again, changed = d / "nav1", d / "nav2", d / "nav3"
    r = geonav(
        "nav", "--map", m, "--flight", flight, "--out", first, "--keyframe-dt", "0.25",
        "--heading-angles=-4,-2,0,2,4", "--wrong-fixes", "0.1", "--seed", "3",
        "--max-frames", "50", "-q",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    cfg = tomllib.loads((first / "config.toml").read_text())["nav"]
    assert cfg["max_frames"] == 50 and cfg["mode"] == "online"
    assert cfg["faults"]["wrong_fix_fraction"] == 0.1 and cfg["faults"]["seed"] == 3
    assert cfg["navigator"]["fuse"]["keyframe_dt_s"] == 0.25
    assert cfg["navigator"]["localizer"]["heading_angles_deg"] == [-4.0, -2.0, 0.0, 2.0, 4.0]
    r = geonav("nav", "--map", m, "--flight", flight, "--out", again,
               "--config", first / "config.toml", "-q")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (again / "trajectory.tum").read_bytes() == (first / "trajectory.tum").read_bytes()
    assert (again / "config.toml").read_text() == (first / "config.toml").read_text()
    # A flag overrides the file: without the wrong fixes, another track.
    r = geonav("nav", "--map", m, "--flight", flight, "--out", changed,
               "--config", first / "config.toml", "--wrong-fixes", "0", "-q")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (changed / "trajectory.tum").read_bytes() != (first / "trajectory.tum").read_bytes()
    cfg3 = tomllib.loads((changed / "config.toml").read_text())["nav"]
    assert cfg3["faults"]["wrong_fix_fraction"] == 0.0
    assert cfg3["navigator"] == cfg["navigator"] and cfg3["max_frames"] == 50


def test_nav_biased_fixes_flag_round_trips_through_config_toml(tmp_path: Path) -> None:
    from replay.cli.main import build_parser
    from replay.cli.nav import NAV

    parser = build_parser()
    argv = ["nav", "--map", "m", "--flight", "f", "--out", str(tmp_path / "run")]
    s = NAV.resolve(parser.parse_args([*argv, "--biased-fixes", "20,4,2.5", "--seed", "7"]))
    f = s.faults
    assert (f.biased_every_s, f.biased_run_s, f.biased_offset_m, f.seed) == (20.0, 4.0, 2.5, 7)
    NAV.write(tmp_path / "config.toml", s)
    faults = tomllib.loads((tmp_path / "config.toml").read_text())["nav"]["faults"]
    assert faults["biased_every_s"] == 20.0 and faults["biased_run_s"] == 4.0
    assert faults["biased_offset_m"] == 2.5 and faults["seed"] == 7
    again = NAV.resolve(parser.parse_args([*argv, "--config", str(tmp_path / "config.toml")]))
    assert again == s
    # The flag's EVERY_S alone overrides the file's, keeping its run length and offset.
    more = parser.parse_args([*argv, "--config", str(tmp_path / "config.toml"),
                              "--biased-fixes", "30"])  # fmt: skip
    assert NAV.resolve(more).faults == replace(s.faults, biased_every_s=30.0)
    # Left out: no biased fixes, and none written.
    plain = NAV.resolve(parser.parse_args(argv))
    assert plain.faults.biased_every_s is None and not plain.faults.any
    NAV.write(tmp_path / "plain.toml", plain)
    written = tomllib.loads((tmp_path / "plain.toml").read_text())["nav"]
    assert "biased_every_s" not in written.get("faults", {})


def test_localize_config_round_trip_reproduces_the_fixes(tiny: tuple[Path, Path, Path]) -> None:
    m, flight, d = tiny
    first, again = d / "loc1", d / "loc2"
    r = geonav("localize", "--map", m, "--flight", flight, "--out", first, "--window", "3",
               "--no-heading", "--every", "3", "-q")  # fmt: skip
    assert r.returncode == 0, r.stderr
    cfg = tomllib.loads((first / "config.toml").read_text())["localize"]
    assert cfg["every"] == 3 and cfg["localizer"]["window_half_m"] == 3.0
    assert cfg["localizer"]["heading"] is False
    r = geonav("localize", "--map", m, "--flight", flight, "--out", again,
               "--config", first / "config.toml", "-q")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (again / "fixes.csv").read_bytes() == (first / "fixes.csv").read_bytes()


# -- bad config files: one line, exit 2, naming the file and the key, nothing written --------


NAV_BAD = [
    (
        "[nav.navigator.fuse]\nkeyframe_dt = 0.3\n",
        "nav.navigator.fuse.keyframe_dt",
        "keyframe_dt_s",
    ),
    (
        '[nav.navigator.fuse]\nkeyframe_dt_s = "fast"\n',
        "nav.navigator.fuse.keyframe_dt_s",
        "number",
    ),
    ("[nav.navigator.fuse]\nkeyframe_dt_s = -1\n", "nav.navigator.fuse.keyframe_dt_s", "> 0"),
    ('[nav]\nmode = "sideways"\n', "nav.mode", "'online', 'offline'"),
    ("[nav]\ntolerant = 1\n", "nav.tolerant", "true or false"),
    ("[nav]\nstart_xy = [1.0, 2.0, 3.0]\n", "nav.start_xy", "array of 2 numbers"),
    ("[nav.faults]\nwrong_fix_fraction = 1.5\n", "nav.faults.wrong_fix_fraction", "[0, 1)"),
    ("[nav.faults]\nbiased_every_s = -1.0\n", "nav.faults.biased_every_s", "> 0"),
    (
        "[nav.faults]\nbiased_every_s = 3.0\nbiased_run_s = 4.0\n",
        "nav.faults.biased_run_s",
        "overlap",
    ),
    ("[navv]\nmode = 'online'\n", "navv", "[nav]"),
    ("[map.build]\naltitude_m = 30.0\n", "expected a [nav] table", "[map.build]"),
    ("[nav\nmode = 1\n", "line 1", "TOML"),
]


@pytest.mark.parametrize(("text", "key", "says"), NAV_BAD)
def test_bad_config_file_is_one_line_exit_2_naming_file_and_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str, says: str
) -> None:
    from replay.cli.main import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    # The settings are read before any input is opened: these need not exist.
    argv = ["nav", "--map", "m", "--flight", "f", "--out", str(tmp_path / "run")]
    assert main([*argv, "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("geonav: error: "), err
    for word in (str(cfg), key, says):
        assert word in err, (word, err)
    assert not (tmp_path / "run").exists()


def test_unknown_key_lists_the_valid_keys(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[localize.localizer]\nwindow = 3.0\n")
    res = geonav("localize", "--map", tmp_path / "m", "--flight", tmp_path / "f",
                 "--out", tmp_path / "run", "--config", cfg)  # fmt: skip
    one_line_exit_2(res, str(cfg), "localize.localizer.window", "top_k, window_half_m")
    assert "reject_sigma_m" in res.stderr and "top_k" in res.stderr


def test_missing_config_file_isone_line_exit_2(tmp_path: Path) -> None:
    res = geonav("map", "calibrate", tmp_path, "--config", tmp_path / "nope.toml")
    one_line_exit_2(res, "nope.toml", "no such config file")


def test_bad_flag_over_a_config_file_names_the_flag(tmp_path: Path) -> None:
    cfg = tmp_path / "ok.toml"
    cfg.write_text("[localize.localizer]\nreject_sigma_m = 4.0\n")
    res = geonav("localize", "--map", tmp_path / "m", "--flight", tmp_path / "f",
                 "--out", tmp_path / "run", "--config", cfg, "--window", "-1")  # fmt: skip
    one_line_exit_2(res, "--window", "positive")


def test_map_train_preset_from_a_file_must_be_a_preset(tmp_path: Path) -> None:
    cfg = tmp_path / "t.toml"
    cfg.write_text('[map.train]\npreset = "huge"\n')
    res = geonav("map", "train", tmp_path / "m", "--config", cfg)
    one_line_exit_2(res, str(cfg), "map.train.preset", "'cpu'")
