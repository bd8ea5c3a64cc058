"""The `geonav` command as a user runs it: outputs on success, one-line errors on bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from geonav.geo.ortho import Orthophoto
from replay.flight.reader import Flight
from tests.conftest import geonav


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("world") / "w.tif"
    res = geonav("world", "synth", "--out", out, "--size-m", "200x150", "--seed", "3", "-q")
    assert res.returncode == 0, res.stderr
    return out


def test_help_explains_every_command() -> None:
    for cmd in ([], ["world", "synth"], ["render"], ["map", "build"], ["demo"]):
        res = geonav(*cmd, "--help")
        assert res.returncode == 0 and "usage: geonav" in res.stdout
    assert "counter-clockwise from east" in geonav("render", "--help").stdout


def test_version_prints_geonav_and_the_package_version() -> None:
    from importlib.metadata import version

    res = geonav("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"geonav {version('geonav')}"


def test_help_groups_the_flags_into_inputs_algorithm_output_and_faults() -> None:
    out = geonav("nav", "--help").stdout
    for title in ("inputs:", "algorithm:", "output:", "faults:"):
        assert title in out, title
    assert out.index("--map") < out.index("--keyframe-dt") < out.index("--blackout")
    assert out.index("--blackout") < out.index("--overwrite")
    assert "(default: 0.2)" in out  # the dataclass's default, shown lazily
    train = geonav("map", "train", "--help").stdout
    assert "--config FILE" in train and "(default: cpu)" in train


def test_help_of_every_command_imports_no_torch() -> None:
    code = (
        "import contextlib, io, sys\n"
        "from replay.cli.main import build_parser\n"
        "for argv in (['map', 'train'], ['map', 'build'], ['map', 'calibrate'], ['nav'],\n"
        "             ['localize'], ['eval'], ['sim', 'flight'], ['demo']):\n"
        "    with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        "        build_parser().parse_args([*argv, '--help'])\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_map_train_negative_epochs_is_one_line_exit_2(tmp_path: Path) -> None:
    res = geonav("map", "train", tmp_path / "map", "--epochs", "-1")
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr
    assert lines[0].startswith("geonav: error: ") and "--epochs" in lines[0] and ">= 1" in lines[0]


def test_render_wholly_off_the_orthophoto_is_one_line_exit_2_and_writes_nothing(
    world: Path, tmp_path: Path
) -> None:
    res = geonav("render", "--ortho", world, "--at", "0,0,0", "--out", tmp_path / "v.png")
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr
    assert "wholly off the orthophoto" in lines[0] and str(world) in lines[0]
    assert not (tmp_path / "v.png").exists()
    # Half off the map is still a view (with a warning).
    with Orthophoto.open(world) as ortho:
        (x0, y0), _ = ortho.georef.crs_from_px([[-0.5, -0.5], [0.0, 0.0]])
    res = geonav("render", "--ortho", world, "--at", f"{x0},{y0},0", "--out", tmp_path / "v.png")
    assert res.returncode == 0 and "no map data" in res.stderr, res.stderr


def test_world_synth_writes_ortho_height_and_path(world: Path) -> None:
    assert world.with_name("w.height.tif").is_file()
    lines = world.with_name("w.path.csv").read_text().splitlines()
    assert lines[0] == "x,y" and len(lines) >= 3
    with Orthophoto.open(world) as ortho:
        assert ortho.has_height and ortho.gsd_m == pytest.approx(0.15, rel=1e-3)
        assert (ortho.width_px, ortho.height_px) == (1333, 1000)


def test_render_and_map_build(world: Path, tmp_path: Path) -> None:
    x, y = world.with_name("w.path.csv").read_text().splitlines()[1].split(",")
    ref = geonav("render", "--ortho", world, "--at", f"{x},{y},30", "--out", tmp_path / "v.png")
    assert ref.returncode == 0, ref.stderr
    live = geonav(
        "render",
        "--ortho",
        world,
        "--at",
        f"{x},{y},30",
        "--condition",
        "sunset",
        "--out",
        tmp_path / "live.png",
    )
    assert live.returncode == 0, live.stderr
    a = cv2.imread(str(tmp_path / "v.png"), cv2.IMREAD_UNCHANGED)
    b = cv2.imread(str(tmp_path / "live.png"), cv2.IMREAD_UNCHANGED)
    assert a.shape == b.shape == (160, 320) and a.dtype == np.uint8
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 5

    res = geonav(
        "map",
        "build",
        "--ortho",
        world,
        "--path",
        world.with_name("w.path.csv"),
        "--out",
        tmp_path / "map",
        "--spacing",
        "1",
        "--lateral",
        "2",
    )
    assert res.returncode == 0, res.stderr
    manifest = json.loads((tmp_path / "map" / "manifest.json").read_text())
    per_station = manifest["grid"]["lateral_per_station"]
    assert per_station == 5
    assert manifest["num_references"] == manifest["grid"]["num_stations"] * per_station


def _bad_cases(world: Path, tmp: Path) -> list[tuple[list[str | Path], str, str]]:
    cv2.imwrite(str(tmp / "plain.png"), np.zeros((50, 50), np.uint8))
    (tmp / "empty.csv").write_text("")
    (tmp / "one.csv").write_text("x,y\n580100,6697900\n")
    (tmp / "nan.csv").write_text("x,y\n580100,6697900\n580120,nan\n")
    path = world.with_name("w.path.csv")
    build = ["map", "build", "--ortho", world, "--out", tmp / "out"]
    return [
        (
            ["render", "--ortho", tmp / "nope.tif", "--at", "0,0,0", "--out", tmp / "out.png"],
            "nope.tif",
            "no such orthophoto",
        ),
        (
            ["render", "--ortho", tmp / "plain.png", "--at", "0,0,0", "--out", tmp / "out.png"],
            "plain.png",
            "found neither",
        ),
        (["render", "--ortho", world, "--at", "0,0", "--out", tmp / "out.png"], "--at", "X,Y,YAW"),
        (
            [
                "render",
                "--ortho",
                world,
                "--at",
                "0,0,0",
                "--altitude",
                "0",
                "--out",
                tmp / "out.png",
            ],
            "--altitude",
            "positive",
        ),
        ([*build, "--path", tmp / "empty.csv"], "empty.csv", "empty"),
        ([*build, "--path", tmp / "one.csv"], "one.csv", "at least 2"),
        ([*build, "--path", tmp / "nan.csv"], "nan.csv", "finite"),
        ([*build, "--path", tmp / "missing.geojson"], "missing.geojson", ""),
        ([*build, "--path", path, "--altitude", "-3"], "--altitude", "positive"),
        ([*build, "--path", path, "--ortho-crs", "EPSG:999999"], "EPSG:999999", "known CRS"),
        (
            ["map", "build", "--ortho", tmp / "plain.png", "--path", path, "--out", tmp / "out"],
            "plain.png",
            "neither",
        ),
        (
            ["demo", "--out", tmp / "out", "--calibration-views", "-3"],
            "--calibration-views",
            ">= 0",
        ),
    ]


def test_bad_input_is_one_line_exit_2_and_writes_nothing(world: Path, tmp_path: Path) -> None:
    for argv, names, says in _bad_cases(world, tmp_path):
        res = geonav(*argv)
        assert res.returncode == 2, (argv, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1, res.stderr
        assert names in lines[0] and says in lines[0], lines[0]
        assert "Traceback" not in res.stderr
        assert not (tmp_path / "out").exists() and not (tmp_path / "out.png").exists()
        assert not list(tmp_path.glob(".out*"))


def test_path_leaving_the_map_fails_clearly(world: Path, tmp_path: Path) -> None:
    (tmp_path / "far.csv").write_text("x,y\n580100,6697900\n580400,6697900\n")
    res = geonav(
        "map", "build", "--ortho", world, "--path", tmp_path / "far.csv", "--out", tmp_path / "m"
    )
    assert res.returncode == 2
    assert "leaves the map" in res.stderr
    # The world's east edge is 200 m from its west edge; views reach 20 m ahead.
    station = float(res.stderr.split("station ")[1].split(" m")[0])
    assert 75.0 < station < 81.0
    assert not (tmp_path / "m").exists()


def test_demo_writes_a_contact_sheet(tmp_path: Path) -> None:
    res = geonav(
        "demo",
        "--out",
        tmp_path / "demo",
        "--size-m",
        "200x150",
        "-q",
        "--epochs",
        "1",
        "--train-views",
        "200",
        "--train-steps",
        "2",
        "--path-m",
        "60",
        "--calibration-views",
        "60",
    )
    assert res.returncode == 0, res.stderr
    sheet = cv2.imread(str(tmp_path / "demo" / "contact_sheet.png"), cv2.IMREAD_UNCHANGED)
    assert sheet is not None and sheet.shape[1] > 8 * 160  # 8 columns of half-size views
    assert "contact_sheet" in res.stdout and "per metre" in res.stdout
    manifest = json.loads((tmp_path / "demo" / "map" / "manifest.json").read_text())
    assert manifest["encoder"]["kind"] == "ae" and manifest["codes"]["dtype"] == "int8"
    assert (tmp_path / "demo" / "flights" / "evening" / "mav0" / "cam0" / "data.csv").is_file()
    assert (tmp_path / "demo" / "flights" / "noon_groundtruth.tum").is_file()
    # The localizer alone, online and offline navigation, the recording and the headline.
    runs = tmp_path / "demo" / "runs"
    for run in ("localize_noon", "nav_noon_online", "nav_evening_offline"):
        assert (runs / run / "metrics.json").is_file(), run
    assert (runs / "nav_noon_online" / "replay.rrd").stat().st_size > 0
    assert (runs / "report.md").is_file()
    headline = (tmp_path / "demo" / "headline.md").read_text()
    assert headline.count("\n| ") == 3 and "| noon |" in headline and "| evening |" in headline
    assert "| other_date |" in headline
    # Two steps of training give no fix on the other worlds: no cross-date model, said so.
    assert "other_date: no cross-date model" in headline and "no cross-date model" in res.stderr
    assert "cross_date" not in manifest.get("calibration", {})
    other = Flight.open(tmp_path / "demo" / "flights" / "other_date").meta.source["live_ortho"]
    assert Path(other).name == "world_epoch1.tif"  # flown over the world's other date
    assert "| evening |" in res.stdout
