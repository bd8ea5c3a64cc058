"""`geonav study`: a grid expanded, run on Ray (embedded and at an address), interrupted, resumed.

One small procedural world and PCA map (built once here), flights of a few seconds.
Each study holds runs that fail (a flight past the end of the map's path), so a failure
recorded beside the runs that go on is part of every table compared. The sequential run
in this process (no Ray) is the reference every Ray run must reproduce, timings aside.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.map_train import train_map
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import build_map
from geonav.world.build import write_world
from replay.study.runner import run_study
from replay.study.spec import read_study
from replay.study.tasks import TIMING_KEYS
from tests.conftest import geonav, one_line_exit_2, sigint_default

GEONAV = [sys.executable, "-m", "replay.cli"]
RAY = str(Path(sys.executable).parent / "ray")
NOT_COMPARED = {*TIMING_KEYS, "executor", "workers"}


@pytest.fixture(scope="module")
def small_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("studyworld")
    files = write_world(d / "w.tif", size_m=(200.0, 140.0), seed=6)
    with Orthophoto.open(files.ortho) as o:
        line = PathPolyline.from_waypoints(read_waypoints(files.path), o.world)
        length = min(30.0, line.length_m)
        crs_xy = o.world.crs_from_world(line.point_at(np.linspace(0.0, length, 8)))
    short = d / "path.csv"
    short.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in crs_xy.tolist()))
    m = build_map(files.ortho, short, d / "map", grid_config=GridConfig(0.5, 4.0))
    train_map(m, encoder_kind="pca", input_norm="unit", calibration_views=60)
    return m


STUDY = """
[study]
name = "t"

[world]
map = "{map}"

[sim.flight.trajectory]
cruise_speed_mps = 2.0
start_station_m = 5.0
end_station_m = 15.0
hover_s = 1.0

[variants.plain]
[variants.past_the_end.sim.flight.trajectory]
end_station_m = 999.0

[grid.sim.flight]
seed = [0, 1]
condition = ["noon", "evening"]
"""


def _study(tmp_path: Path, small_map: Path, text: str = STUDY) -> Path:
    f = tmp_path / "study.toml"
    f.write_text(text.format(map=small_map))
    return f


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "results.csv").open() as f:
        return list(csv.DictReader(f))


def _same(a: Any, b: Any) -> bool:
    """Equal, numbers to 1e-9 relative (BLAS's thread count may move the last digits)."""
    if isinstance(a, dict) and isinstance(b, dict):
        keys = (set(a) | set(b)) - NOT_COMPARED
        return all(_same(a.get(k), b.get(k)) for k in keys)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    for x, y in ((a, b), (b, a)):
        if isinstance(x, str):
            try:
                x = float(x)
            except ValueError:
                return a == b
            if isinstance(y, str):
                y = float(y) if y else math.nan
        if isinstance(x, float) or isinstance(y, float):
            fx, fy = float(x), float(y)
            return (math.isnan(fx) and math.isnan(fy)) or math.isclose(fx, fy, rel_tol=1e-9)
    return bool(a == b)


def _tables_equal(a: Path, b: Path) -> None:
    ra, rb = _rows(a), _rows(b)
    assert len(ra) == len(rb)
    for x, y in zip(ra, rb, strict=True):
        assert _same(x, y), (x, y)
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert _same(sa, sb)


@pytest.fixture(scope="module")
def reference(small_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The study run one after the other in this process."""
    d = tmp_path_factory.mktemp("reference")
    out = d / "out"
    run_study(_study(d, small_map), out, sequential=True)
    return out


def test_a_study_file_expands_into_runs_and_bad_ones_get_one_line(
    small_map: Path, tmp_path: Path
) -> None:
    study = read_study(_study(tmp_path, small_map))
    assert study.axes == ("variant", "sim.flight.seed", "sim.flight.condition")
    assert len(study.runs) == 8 and len(study.worlds) == 1
    assert study.runs[5].values == {"variant": "past_the_end", "sim.flight.seed": 0,
                                    "sim.flight.condition": "evening"}  # fmt: skip
    assert study.runs[5].sim["trajectory"]["end_station_m"] == 999.0
    assert study.runs[5].sim["condition"] == "evening" and study.runs[0].sim["seed"] == 0
    # a run's name is what it runs, not its place: the axes reordered, the same names
    swapped = STUDY.replace('seed = [0, 1]\ncondition = ["noon", "evening"]',
                            'condition = ["noon", "evening"]\nseed = [0, 1]')  # fmt: skip
    assert swapped != STUDY
    (tmp_path / "b").mkdir()
    again = read_study(_study(tmp_path / "b", small_map, swapped))
    assert {r.run_id for r in again.runs} == {r.run_id for r in study.runs}
    assert len({r.run_id for r in study.runs}) == 8
    # [zip]: lists taken together, one axis beside the grid's
    zipped = STUDY + '[zip.sim.flight]\nimu_preset = ["adis16448", "icm20602"]\n'
    zipped += "[zip.sim.flight.trajectory]\ncruise_speed_mps = [2.0, 3.0]\n"
    (tmp_path / "z").mkdir()
    z = read_study(_study(tmp_path / "z", small_map, zipped))
    assert len(z.runs) == 16 and z.axes[-2:] == (
        "sim.flight.imu_preset", "sim.flight.trajectory.cruise_speed_mps"
    )  # fmt: skip
    pairs = {(r.sim["imu_preset"], r.sim["trajectory"]["cruise_speed_mps"]) for r in z.runs}
    assert pairs == {("adis16448", 2.0), ("icm20602", 3.0)}
    # bad studies: one line, exit 2, naming the file and the key
    bad = tmp_path / "bad.toml"
    for text, key in (
        (
            STUDY + "\n[grid.nav.navigator]\nno_such_setting = [1]\n",
            "nav.navigator.no_such_setting",
        ),
        (STUDY.replace("seed = [0, 1]", "seed = 3"), "grid.sim.flight.seed"),
        (STUDY + "\n[grid.sim.flight.trajectory]\ncruise_speed_mps = []\n", "cruise_speed_mps"),
        (STUDY + "\n[extra]\n", "extra"),
        (STUDY.replace("[world]", "[world]\nseed = 1"), "world.seed"),
        (zipped.replace("[2.0, 3.0]", "[2.0]"), "zip"),
        (
            zipped.replace('imu_preset = ["adis16448", "icm20602"]', "seed = [0, 1]"),
            "sim.flight.seed",
        ),
    ):
        bad.write_text(text.format(map=small_map))
        one_line_exit_2(geonav("study", bad, "--list"), "bad.toml", key)
    one_line_exit_2(geonav("study", tmp_path / "none.toml", "--out", tmp_path / "o"), "none.toml")
    one_line_exit_2(geonav("study", _study(tmp_path, small_map)), "--out")
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "x").write_text("")
    one_line_exit_2(geonav("study", _study(tmp_path, small_map), "--out", taken), "not a study")


def test_the_sequential_reference_is_right_and_records_its_failures(reference: Path) -> None:
    rows = _rows(reference)
    assert [int(r["index"]) for r in rows] == list(range(8))
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] == "failed"]
    assert {r["variant"] for r in ok} == {"plain"} and len(ok) == 4
    assert {r["variant"] for r in failed} == {"past_the_end"} and len(failed) == 4
    assert all("within the path" in r["error"] for r in failed)
    # every flight navigated against its own ground truth, online and offline
    for r in ok:
        assert int(r["online_frames_with_pose"]) > 0.8 * int(r["frames"])
        assert float(r["online_rmse_m"]) < 1.0 and float(r["offline_rmse_m"]) < 1.0  # a 30 m map
    # the pooled RMSE is the runs' frame-weighted RMS
    s = json.loads((reference / "summary.json").read_text())
    n = np.array([int(r["online_frames_with_pose"]) for r in ok])
    e = np.array([float(r["online_rmse_m"]) for r in ok])
    assert s["online"]["rmse_m"] == pytest.approx(math.sqrt(np.sum(n * e**2) / n.sum()))
    assert s["runs"] == 8 and s["runs_failed"] == 4 and s["complete"] is True
    assert set(s["by"]) == {"variant", "sim.flight.seed", "sim.flight.condition"}
    assert s["by"]["variant"]["past_the_end"]["runs_ok"] == 0
    assert (reference / "report.md").read_text().count("failed: ") == 4
    assert (reference / "plots.png").stat().st_size > 10_000
    # the flights' images are not kept; their runs are
    run = reference / "runs" / ok[0]["run"]
    assert (run / "online" / "trajectory.tum").is_file() and (run / "offline").is_dir()
    assert not (run / "flight" / "mav0" / "cam0").exists()


def test_an_embedded_ray_study_is_the_sequential_one(
    small_map: Path, reference: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    res = subprocess.run(
        [*GEONAV, "study", _study(tmp_path, small_map), "--out", out, "--workers", "2"],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    _tables_equal(out, reference)
    rows = _rows(out)
    # the runs ran in Ray's worker processes, two of them
    pids = {r["pid"] for r in rows if r["status"] == "ok"}
    assert len(pids) == 2, pids
    assert json.loads((out / "summary.json").read_text())["executor"] == "ray"
    # run again without --resume: refused; with it, nothing is left to do
    one_line_exit_2(geonav("study", _study(tmp_path, small_map), "--out", out), "--resume")
    before = (out / "results.csv").read_text()
    assert geonav("study", _study(tmp_path, small_map), "--out", out, "--resume").returncode == 0
    assert (out / "results.csv").read_text() == before


def _results(out: Path) -> dict[str, str]:
    return {p.parent.name: p.read_text() for p in (out / "runs").glob("*/result.json")}


@pytest.mark.parametrize("how", ["sigint", "kill"])
def test_an_interrupted_study_resumes_with_each_run_done_once(
    small_map: Path, reference: Path, tmp_path: Path, how: str
) -> None:
    study = _study(tmp_path, small_map)
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [*GEONAV, "study", study, "--out", out, "--workers", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        preexec_fn=sigint_default,
    )  # fmt: skip
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        done = _results(out) if (out / "runs").is_dir() else {}
        if sum('"ok"' in t for t in done.values()) >= 1:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the study ended before it could be interrupted"
    if how == "sigint":
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 130, err[-2000:]
        assert err.strip().splitlines()[-1] == "geonav: interrupted"
        assert "--resume finishes it" in err
        assert len(_rows(out)) == len(_results(out))  # the table of what finished
    else:
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)
    finished = _results(out)
    assert 1 <= len(finished) < 8
    res = geonav("study", study, "--out", out, "--resume")
    assert res.returncode == 0, res.stderr[-3000:]
    after = _results(out)
    assert len(after) == 8
    # each run done once: the finished results untouched (their worker's pid, their time)
    assert all(after[k] == v for k, v in finished.items())
    _tables_equal(out, reference)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_for_port(port: int, proc: subprocess.Popen[bytes], log: Path) -> None:
    """Until the cluster's client server listens on `port` (or its start fails)."""
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:
        assert proc.poll() is None, log.read_text()[-2000:]
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 1.0):
            return
        time.sleep(0.5)
    raise AssertionError(f"no Ray client server on port {port}: {log.read_text()[-2000:]}")


def test_a_study_runs_on_a_ray_cluster_at_its_address(small_map: Path, tmp_path: Path) -> None:
    text = STUDY.replace("[variants.plain]\n", "").split("[variants.past_the_end")[0]
    text += '\n[grid.sim.flight]\nseed = [0]\ncondition = ["noon", "evening"]\n'
    study = _study(tmp_path, small_map, text)
    reference = tmp_path / "reference"
    run_study(study, reference, sequential=True)
    client, gcs = _port(), _port()
    # the cluster and its client both with Ray's token authentication (the token where
    # `ray start` keeps it)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token"}
    token = subprocess.run([RAY, "get-auth-token", "--generate"], capture_output=True,
                           timeout=60, check=False, env=env)  # fmt: skip
    assert token.returncode == 0, token.stderr[-2000:]
    # in the foreground (--block) in a session of its own: stopped by killing that session,
    # not by `ray stop`, which would stop every Ray on the machine (other tests' too)
    log = tmp_path / "ray_start.log"
    with log.open("w") as f:
        head = subprocess.Popen(
            [RAY, "start", "--head", "--block", "--num-cpus", "2", "--node-ip-address",
             "127.0.0.1", "--port", str(gcs), "--ray-client-server-port", str(client),
             "--include-dashboard", "false", "--disable-usage-stats"],
            stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True,
        )  # fmt: skip
    try:
        _wait_for_port(client, head, log)
        out = tmp_path / "out"
        res = subprocess.run(
            [*GEONAV, "study", study, "--out", out, "--address", f"ray://127.0.0.1:{client}"],
            capture_output=True, text=True, timeout=600, check=False, env=env,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr[-3000:]
        _tables_equal(out, reference)
        assert json.loads((out / "summary.json").read_text())["executor"].startswith("ray://")
        # beside that cluster, a study with no --address starts its own Ray (not joining it)
        own = tmp_path / "own"
        res = subprocess.run([*GEONAV, "study", study, "--out", own], capture_output=True,
                             text=True, timeout=600, check=False, env=env)  # fmt: skip
        assert res.returncode == 0, res.stderr[-3000:]
        _tables_equal(own, reference)
        assert json.loads((own / "summary.json").read_text())["executor"] == "ray"
        # a map encoded tile by tile on the cluster: the same store as the one made here
        again = build_map(small_map.parent / "w.tif", small_map.parent / "path.csv",
                          tmp_path / "again", grid_config=GridConfig(0.5, 4.0))  # fmt: skip
        res = subprocess.run(
            [*GEONAV, "map", "train", again, "--encoder-file", small_map, "--address",
             f"ray://127.0.0.1:{client}", "--calibration-views", "0", "--quiet"],
            capture_output=True, text=True, timeout=600, check=False, env=env,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr[-3000:]
        made, tiled = (json.loads((m / "manifest.json").read_text()) for m in (small_map, again))
        assert tiled["encoder"]["encoded_in_tiles"]
        assert tiled["parts"]["codes.npy"] == made["parts"]["codes.npy"]
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(timeout=60)
        time.sleep(2.0)  # the session's other processes
        with contextlib.suppress(ProcessLookupError):
            os.killpg(head.pid, signal.SIGKILL)
    # nothing listening there any more: one line (after Ray Client's retries, made short)
    quick = {**env, "RAY_CLIENT_INITIAL_CONNECTION_TIMEOUT_S": "1",
             "RAY_CLIENT_MAX_CONNECTION_TIMEOUT_S": "2"}  # fmt: skip
    res = subprocess.run(
        [*GEONAV, "study", study, "--out", tmp_path / "o2", "--address", f"ray://127.0.0.1:{client}"],
        capture_output=True, text=True, timeout=120, check=False, env=quick,
    )  # fmt: skip
    one_line_exit_2(res, "--address", "no Ray cluster")
