"""`geonav nav --live` on loopback: a flight played or served as MAVLink, messages decoded.

One small procedural world, a PCA map and a 22 s simulated flight. The live runs go
through the command line in their own process; this process serves the flight (MAVLink
IMU and barometer, frames written into a folder: `replay.live.serve`) and decodes what
geonav sends with pymavlink, as an autopilot would. Every position is checked against
the simulator's ground truth at the message's own time.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from geonav.evaluate import truth_at
from geonav.geo.ortho import Orthophoto
from geonav.geo.path import PathPolyline
from geonav.geo.waypoints import read_waypoints
from geonav.map_train import train_map
from geonav.refmap.grid import GridConfig
from geonav.refmap.store import ReferenceMap, build_map
from geonav.world.build import write_world
from replay.flight.reader import Flight
from replay.live.serve import serve_flight
from replay.sim.flight import SimConfig, simulate_flight
from replay.sim.trajectory import TrajectoryConfig
from replay.viz import rerun_paths as P
from tests.conftest import geonav, one_line_exit_2, sigint_default

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # MAVLink 2 must be chosen before this import

GEONAV = [sys.executable, "-m", "replay.cli"]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("liveworld")
    files = write_world(d / "w.tif", size_m=(240.0, 160.0), seed=6)
    with Orthophoto.open(files.ortho) as o:
        line = PathPolyline.from_waypoints(read_waypoints(files.path), o.world)
        length = min(46.0, line.length_m)
        crs_xy = o.world.crs_from_world(line.point_at(np.linspace(0.0, length, 10)))
    short = d / "path.csv"
    short.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in crs_xy.tolist()))
    m = build_map(files.ortho, short, d / "map", grid_config=GridConfig(0.5, 5.0))
    train_map(m, encoder_kind="pca", input_norm="unit", calibration_views=100)
    cfg = SimConfig(
        trajectory=TrajectoryConfig(
            cruise_speed_mps=2.0, start_station_m=6.0, end_station_m=length - 6.0
        ),
        imu_preset="adis16448",
        condition="noon",
        seed=2,
    )
    return m, simulate_flight(m, d / "flight", cfg)


def _wait_for(proc: subprocess.Popen[str], marker: str, timeout_s: float = 120.0) -> list[str]:
    """The child's log lines up to the first that holds `marker` (however long its imports
    take), or to its end or the deadline."""
    assert proc.stderr is not None
    seen, deadline = [], time.monotonic() + timeout_s
    for line in proc.stderr:
        seen.append(line)
        if marker in line or time.monotonic() > deadline:
            break
    return seen


def _wait_for_udp(proc: subprocess.Popen[str], port: int, timeout_s: float = 120.0) -> None:
    """Until a UDP socket is bound to `port` (the child's `udpin:`, however long its imports
    take): what is sent to it after that is kept, not lost. Read from /proc/net/udp, so the
    probe never holds the port itself; without it, 3 s."""
    table = Path("/proc/net/udp")
    if not table.exists():
        time.sleep(3.0)
        return
    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        rows = table.read_text().splitlines()[1:]
        if any(int(r.split()[1].rsplit(":", 1)[1], 16) == port for r in rows):
            return
        time.sleep(0.05)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Receiver(threading.Thread):
    """An autopilot's side of the link: every message decoded, with its arrival time."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
        self.messages: list[dict[str, Any]] = []
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is not None and m.get_type() != "BAD_DATA":
                d = m.to_dict()
                d["_wall"] = time.monotonic()
                self.messages.append(d)
        self.conn.close()

    def of(self, kind: str) -> list[dict[str, Any]]:
        return [m for m in self.messages if m["mavpackettype"] == kind]


class JsonReceiver(threading.Thread):
    """The other end of --json-out: one JSON object per datagram."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = int(self.sock.getsockname()[1])
        self.records: list[dict[str, Any]] = []
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            try:
                self.records.append(json.loads(self.sock.recv(65536)))
            except TimeoutError:
                continue
        self.sock.close()


def _live(*args: object, timeout_s: float = 180.0) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(
        [*GEONAV, "nav", "--live", *map(str, args)],
        capture_output=True, text=True, timeout=timeout_s, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    return res


def _frames(run: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]


def _sigma(cov: list[list[float]]) -> float:
    return math.sqrt(max(np.linalg.eigvalsh(np.array(cov)[:2, :2])))


def _check_states(
    t_ns: np.ndarray,
    xy: np.ndarray,
    sigma_m: np.ndarray,
    flight: Path,
    run: Path,
    rate_hz: float,
    delay_s: float = 0.0,
) -> float:
    """The checks every live run must pass; returns the messages' RMSE against the truth."""
    gt = Flight.open(flight).read_ground_truth()
    truth = truth_at(gt, t_ns)
    err = np.hypot(*(xy - truth.world_xy).T)
    rmse = float(np.sqrt(np.mean(err**2)))
    frames = _frames(run)
    started = [f["t_ns"] for f in frames if f["status"] != "searching"]
    # nothing before the start-up was consistent
    assert started and t_ns[0] >= min(started), (t_ns[0], min(started))
    # each message is a state the run recorded as sent, its sigma the graph's at the frame
    # it was propagated from, grown a little on the IMU since
    # (keyed by microseconds: a message's time_usec is the state's t_ns // 1000)
    sent = {
        r["t_ns"] // 1000: r
        for r in map(json.loads, (run / "outputs.jsonl").read_text().splitlines())
        if r["has_pose"]
    }
    by_t = {f["t_ns"]: f for f in frames if f["has_pose"]}
    fr_t = np.array(sorted(by_t))
    ratio, short = [], []
    for t, s in zip(t_ns.tolist(), sigma_m.tolist(), strict=True):
        r = sent[t // 1000]
        assert s == pytest.approx(_sigma(r["cov_enu_m2"]), rel=1e-3)
        t_snap = r["t_ns"] - round(r["propagated_s"] * 1e9)
        f = by_t[int(fr_t[np.argmin(np.abs(fr_t - t_snap))])]
        ratio.append(s / _sigma(f["cov_enu_m2"]))
        short.append(r["propagated_s"] <= delay_s + 0.25)  # the frame's delay, a step or two
    ratio_a = np.array(ratio)
    assert np.all(ratio_a >= 0.999), ratio_a.min()
    assert np.all(ratio_a[np.array(short)] <= 1.1), np.max(ratio_a[np.array(short)])
    assert np.any(short)  # how many depends on the machine's load: not asserted
    # consistent: errors inside 3 sigma of the horizontal sigma sent (a per-axis bound)
    assert np.mean(err <= 3.0 * np.sqrt(2.0) * sigma_m) >= 0.95
    # the rate in sensor time
    measured = (len(t_ns) - 1) / ((t_ns[-1] - t_ns[0]) * 1e-9)
    assert measured == pytest.approx(rate_hz, rel=0.05)
    return rmse


@pytest.fixture(scope="module")
def logged(world: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> float:
    """The flight's RMSE from `geonav nav` (logged, online): what a live run must match."""
    m, flight = world
    ref = tmp_path_factory.mktemp("logged") / "ref"
    res = subprocess.run([*GEONAV, "nav", "--map", m, "--flight", flight, "--out", ref],
                         capture_output=True, text=True, check=False)  # fmt: skip
    assert res.returncode == 0, res.stderr
    return float(json.loads((ref / "metrics.json").read_text())["rmse_horizontal_m"])


def test_a_played_flight_goes_out_as_odometry_and_delayed_frames_cost_nothing(
    world: tuple[Path, Path], logged: float, tmp_path: Path
) -> None:
    m, flight = world
    rmse = {}
    for delay_ms in (0, 150):
        port = _free_port()
        rx = Receiver(port)
        rx.start()
        run = tmp_path / f"live_{delay_ms}"
        lines = JsonReceiver()
        lines.start()
        _live("--map", m, "--flight", flight, "--out", run, "--rate", 2, "--frame-delay-ms",
              delay_ms, "--mavlink-out", f"udpout:127.0.0.1:{port}", "--mavlink-message",
              "odometry", "--out-rate", 10, "--json-out", f"127.0.0.1:{lines.port}",
              *(["--rrd"] if delay_ms == 0 else []))  # fmt: skip
        time.sleep(0.5)
        rx.done.set()
        rx.join()
        lines.done.set()
        lines.join()
        # the JSON stream: the same states, and the health once a second
        states = [r for r in lines.records if r.get("has_pose")]
        health = [r for r in lines.records if r.get("event") == "health"]
        sent = (run / "outputs.jsonl").read_text().splitlines()
        assert len(states) == len(sent) and len(health) >= 8
        assert states[-1]["t_ns"] == json.loads(sent[-1])["t_ns"]
        odo = rx.of("ODOMETRY")
        assert len(odo) > 100
        t = np.array([o["time_usec"] * 1000 for o in odo], dtype=np.int64)
        # local NED: x north, y east
        xy = np.array([[o["y"], o["x"]] for o in odo])
        sigma = np.array(
            [math.sqrt(max(np.linalg.eigvalsh(np.array([[c[6], c[1]], [c[1], c[0]]]))))
             for c in (o["pose_covariance"] for o in odo)]
        )  # fmt: skip
        rmse[delay_ms] = _check_states(t, xy, sigma, flight, run, 10.0, delay_ms * 1e-3)
        assert {o["frame_id"] for o in odo} == {mavutil.mavlink.MAV_FRAME_LOCAL_NED}
        assert all(o["velocity_covariance"][0] > 0 for o in odo)  # known, not NaN
        assert {o["child_frame_id"] for o in odo} == {mavutil.mavlink.MAV_FRAME_BODY_FRD}
        # the attitude: body forward (FRD x) in NED against the frames' yaw
        q = np.array(odo[-1]["q"])
        w, x, y, z = q
        fwd_ned = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
        yaw_enu = math.atan2(fwd_ned[0], fwd_ned[1])
        last = [f for f in _frames(run) if f["has_pose"]][-1]
        assert math.remainder(yaw_enu - last["yaw_rad"], math.tau) == pytest.approx(0, abs=0.05)
        beats = rx.of("HEARTBEAT")
        assert len(beats) >= 8  # one per sensor second
        # with each, the health: frames waiting, seconds since the last used fix
        behind = [v["value"] for v in rx.of("NAMED_VALUE_INT") if v["name"] == "gn_behind"]
        no_fix = [v["value"] for v in rx.of("NAMED_VALUE_FLOAT") if v["name"] == "gn_nofix_s"]
        assert len(behind) == len(beats) == len(no_fix) and min(behind) >= 0
        assert no_fix[0] == -1.0 and 0.0 <= no_fix[-1] < 1.0  # none at first; tracking at the end
        stats = json.loads((run / "run.json").read_text())["live_stats"]
        assert stats["send_errors"] == 0
        assert stats["states_sent"] == len((run / "outputs.jsonl").read_text().splitlines())
    # the recording: the map, and one fused pose per frame with a pose
    rows: dict[str, int] = {}
    static: set[str] = set()
    for chunk in RrdReader(tmp_path / "live_0" / "replay.rrd").stream():
        path = chunk.entity_path.lstrip("/")
        if chunk.is_static:
            static.add(path)
        else:
            rows[path] = rows.get(path, 0) + chunk.num_rows
    assert {P.ORTHO, P.PATH, P.TRUTH} <= static
    assert rows[P.FUSED_POSE] == sum(f["has_pose"] for f in _frames(tmp_path / "live_0"))
    # the same accuracy as the logged run, and delayed frames as undelayed ones
    assert rmse[0] <= 1.3 * logged + 0.02, (rmse, logged)
    assert rmse[150] <= 1.2 * rmse[0] + 0.02, rmse


def _served_run(
    world: tuple[Path, Path], run: Path, extra: list[Any], **serve: Any
) -> tuple[list[dict[str, Any]], np.ndarray, np.ndarray, np.ndarray]:
    """`geonav nav --live --mavlink-in` into `run` on the flight served (`serve_flight`),
    GPS_INPUT out: its 3-D fixes, their times [ns], world xy [m] and horizontal sigmas."""
    m, flight = world
    port_in, port_out = _free_port(), _free_port()
    rx = Receiver(port_out)
    rx.start()
    frames = run.parent / f"{run.name}_frames"
    frames.mkdir()
    proc = subprocess.Popen(
        [*GEONAV, "nav", "--live", "--map", m, "--flight", flight, "--out", run,
         "--mavlink-in", f"udpin:127.0.0.1:{port_in}", "--frames", frames,
         "--end-after-silence", "2", "--mavlink-out", f"udpout:127.0.0.1:{port_out}", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    _wait_for_udp(proc, port_in)
    sent = serve_flight(flight, f"udpout:127.0.0.1:{port_in}", frames, rate=1.0, **serve)
    _, err = proc.communicate(timeout=120)
    rx.done.set()
    rx.join()
    assert proc.returncode == 0, err[-3000:]
    assert sent > 1000
    gps = [g for g in rx.of("GPS_INPUT") if g["fix_type"] == 3]
    assert len(gps) > 100
    refmap = ReferenceMap.open(m)
    try:
        world_frame = refmap.ortho.world
        xy = np.array(
            [world_frame.world_from_lonlat(g["lon"] * 1e-7, g["lat"] * 1e-7)[0] for g in gps]
        )
    finally:
        refmap.close()
    t = np.array([g["time_usec"] * 1000 for g in gps], dtype=np.int64)
    sigma = np.array([g["horiz_accuracy"] for g in gps])
    return gps, t, xy, sigma


def test_mavlink_imu_and_a_frames_folder_in_gps_input_out(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    _, flight = world
    # a ground station's viewer (a gRPC server) the run streams to as it flies
    station = rr.RecordingStream("station")  # the server lives as long as its stream
    viewer = rr.serve_grpc(grpc_port=_free_port(), recording=station)
    # frames named in UNIX time, 100 ms late: SYSTEM_TIME maps them onto the IMU's clock
    run = tmp_path / "run"
    try:
        gps, t, xy, sigma = _served_run(world, run, ["--rrd", viewer], frame_delay_s=0.1,
                                        unix_names=True)  # fmt: skip
    finally:
        station.disconnect()
    rmse = _check_states(t, xy, sigma, flight, run, 10.0, 0.1)
    assert rmse < 0.5
    assert {g["satellites_visible"] for g in gps} == {0}
    gt = Flight.open(flight).read_ground_truth()
    z = np.interp(t, gt.t_ns, gt.world_t_body[:, 2])
    assert np.sqrt(np.mean((np.array([g["alt"] for g in gps]) - z) ** 2)) < 0.5
    # the velocity and its accuracy: the graph's, grown on the IMU
    v_ne = np.array([[g["vn"], g["ve"]] for g in gps])
    v_true = np.column_stack([np.interp(t, gt.t_ns, gt.velocity_world_mps[:, i]) for i in (1, 0)])
    speed_sigma = np.array([g["speed_accuracy"] for g in gps])
    assert np.all(speed_sigma > 0) and not any(g["ignore_flags"] & 32 for g in gps)
    v_err = np.hypot(*(v_ne - v_true).T)
    inside = np.mean(v_err <= 3.0 * np.sqrt(2.0) * speed_sigma)
    assert inside >= 0.95, (inside, np.median(v_err / speed_sigma))
    stats = json.loads((run / "run.json").read_text())["live_stats"]
    n_cam = len(Flight.open(flight).camera_t_ns)
    assert stats["frames_other_clock"] == 0
    # every frame recorded; one dropped (a machine too busy to keep up) without its image
    frames = _frames(run)
    assert len(frames) == n_cam and stats["frames_dropped"] == sum(
        f["image"] == "dropped" for f in frames
    )


def test_scaled_imu_and_scaled_pressure_in(
    world: tuple[Path, Path], logged: float, tmp_path: Path
) -> None:
    # an autopilot that sends SCALED_IMU (mG, mrad/s, ms) and SCALED_PRESSURE (hPa) only
    _, flight = world
    run = tmp_path / "run"
    gps, t, xy, sigma = _served_run(world, run, [], imu_message="scaled_imu")
    # integers of 1 mG and 1 mrad/s: the accuracy of the logged run still
    rmse = _check_states(t, xy, sigma, flight, run, 10.0)
    assert rmse <= 1.3 * logged + 0.02, (rmse, logged)
    # the altitude from SCALED_PRESSURE's ISA pressure
    gt = Flight.open(flight).read_ground_truth()
    z = np.interp(t, gt.t_ns, gt.world_t_body[:, 2])
    assert np.sqrt(np.mean((np.array([g["alt"] for g in gps]) - z) ** 2)) < 0.5


def test_bad_live_inputs_get_one_line(world: tuple[Path, Path], tmp_path: Path) -> None:
    m, flight = world
    base = ("nav", "--map", m, "--flight", flight, "--out")
    one_line_exit_2(geonav(*base, tmp_path / "a", "--rate", 2), "--rate", "--live")
    one_line_exit_2(
        geonav(
            *base, tmp_path / "b", "--live", "--mavlink-in", "tcp:127.0.0.1:1", "--frames", tmp_path
        ),
        "tcp:127.0.0.1:1",
    )
    one_line_exit_2(
        geonav(
            *base,
            tmp_path / "c",
            "--live",
            "--mavlink-in",
            "udpin:127.0.0.1:9",
            "--frames",
            tmp_path / "nowhere",
        ),
        "nowhere",
    )
    one_line_exit_2(
        geonav(*base, tmp_path / "d", "--live", "--mavlink-in", "udpin:127.0.0.1:9"),
        "--frames",
    )
    one_line_exit_2(
        geonav(*base, tmp_path / "e", "--live", "--mode", "offline"), "online", "offline"
    )
    one_line_exit_2(
        geonav(
            *base, tmp_path / "g", "--live", "--rrd", f"rerun+http://127.0.0.1:{_free_port()}/proxy"
        ),
        "no Rerun viewer",
    )
    # a link that never brings IMU
    port = _free_port()
    res = geonav(*base, tmp_path / "f", "--live", "--mavlink-in", f"udpin:127.0.0.1:{port}",
                 "--frames", tmp_path)  # fmt: skip
    one_line_exit_2(res, "no HIGHRES_IMU or SCALED_IMU")
    assert not (tmp_path / "f").exists()


def test_frames_on_another_clock_are_named_not_navigated(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    m, flight = world
    frames = tmp_path / "frames"
    frames.mkdir()
    port = _free_port()
    proc = subprocess.Popen(
        [*GEONAV, "nav", "--live", "--map", m, "--flight", flight, "--out", tmp_path / "run",
         "--mavlink-in", f"udpin:127.0.0.1:{port}", "--frames", frames,
         "--end-after-silence", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    _wait_for_udp(proc, port)
    # the camera's clock 60 s ahead of the IMU's, not UNIX time: nothing maps it
    for i in range(5):
        (frames / f"{(60 + i) * 10**9}.png").write_bytes(b"")
    serve_flight(flight, f"udpout:127.0.0.1:{port}", tmp_path / "unused", n_frames=30)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("geonav: error: ") and "frames other clock" in last, err
    assert "from the IMU's clock; dropped" in err and "Traceback" not in err


def test_a_live_run_stopped_by_sigint_keeps_what_it_has(
    world: tuple[Path, Path], tmp_path: Path
) -> None:
    m, flight = world
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [*GEONAV, "nav", "--live", "--map", m, "--flight", flight, "--out", run],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default,
    )  # fmt: skip
    seen = _wait_for(proc, "geonav.nav.fuser: start at")
    time.sleep(3.0)  # then some seconds of the 22 s flight
    proc.send_signal(signal.SIGINT)
    _, rest = proc.communicate(timeout=60)
    err = "".join(seen) + rest
    assert proc.returncode == 0, err[-3000:]
    assert "geonav.nav.fuser: start at" in seen[-1], err[-3000:]  # stopped while flying
    frames = _frames(run)
    n_cam = len(Flight.open(flight).camera_t_ns)
    assert 0 < len(frames) < n_cam and any(f["has_pose"] for f in frames)
    assert json.loads((run / "run.json").read_text())["live_stats"]["stopped"] is True
    assert (run / "trajectory.tum").read_text().strip()
