"""Benchmark of `geonav nav --live`: latency, the per-frame step, and an output that never waits.

One flight (default: the demo's noon flight on the demo map, after `make demo`) is
navigated twice on this machine, one run after the other:

- ``logged``: `geonav nav` online on the logged flight (`replay.runs.nav.nav_flight`), as
  fast as it goes: the per-frame step (median, p95) with the map's heading search (the
  paper's 11 turns unless the settings say otherwise);
- ``live``: `geonav nav --live` on the same flight (`replay.runs.live.nav_live`), played in
  real time (``--source playback``) or served as MAVLink IMU and frames written into a
  folder (``--source mavlink``, `replay.live.serve`, in a process of its own as a vehicle's
  autopilot and camera are), with GPS_INPUT going out over UDP to a pymavlink receiver in
  another process. Reported: the per-frame step again (now beside geonav's own source
  and output threads), the latency from a frame's arrival to its solved state and
  to the first message that carries it (median, p95), frames dropped, the messages the
  receiver decoded (rate in sensor time, the largest gap between two in wall time, and
  the worst step of any frame: a gap no larger than the output period while frames take
  longer is an output that did not wait for them), and the messages' horizontal RMSE
  against the ground truth at their own times beside the logged run's RMSE.

Run: `.venv/bin/python bench/live.py [--map M --flight F] [--source playback|mavlink]
[--frame-delay-ms MS] [--imu-message highres_imu|scaled_imu] [--max-frames N]`. Prints one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from geonav.evaluate import truth_at
from geonav.refmap.store import ReferenceMap
from replay.flight.reader import Flight
from replay.live.serve import serve_flight
from replay.runs.live import nav_live
from replay.runs.nav import nav_flight

ROOT = Path(__file__).resolve().parents[1]
PROCESSES = multiprocessing.get_context("spawn")
"""The receiver and the MAVLink source run in processes of their own, as the autopilot and
the camera do on a vehicle: in this one they would hold the interpreter's lock beside the
navigator."""


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _receive(port: int, done: Any, into: str) -> None:
    """The autopilot's side: decode GPS_INPUT into JSON Lines at `into` until `done`."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
    with open(into, "w") as f:
        while not done.is_set():
            m = conn.recv_match(type="GPS_INPUT", blocking=True, timeout=0.2)
            if m is not None:  # CLOCK_MONOTONIC: one clock for every process
                f.write(json.dumps({**m.to_dict(), "wall_s": time.monotonic()}) + "\n")
    conn.close()


def _serve(delay_s: float, *args: Any, **kwargs: Any) -> None:
    """The vehicle's side: the flight served as MAVLink and frames, after `delay_s`."""
    time.sleep(delay_s)
    serve_flight(*args, **kwargs)


def _steps(run: Path) -> dict[str, float]:
    frames = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    total = np.array([f["timings_ms"]["total"] for f in frames if f["image"] == "ok"])
    return {
        "frames": len(frames),
        "step_ms_median": round(float(np.median(total)), 2),
        "step_ms_p95": round(float(np.percentile(total, 95)), 2),
        "step_ms_max": round(float(np.max(total)), 1),
    }


def _received(
    fixes: list[dict[str, Any]], t_ns: np.ndarray, wall: np.ndarray, err: np.ndarray
) -> dict[str, Any]:
    """What the receiver decoded: count, rate, gaps, accuracy."""
    if len(fixes) < 2:
        return {"gps_input": len(fixes)}
    gaps_ms = 1e3 * np.diff(wall)
    return {
        "gps_input": len(fixes),
        "rate_hz_sensor_time": round((len(t_ns) - 1) / ((t_ns[-1] - t_ns[0]) * 1e-9), 3),
        "gap_wall_ms_max": round(float(np.max(gaps_ms)), 1),
        "gap_wall_ms_median": round(float(np.median(gaps_ms)), 1),
        "rmse_m": round(float(np.sqrt(np.mean(err**2))), 4),
        "horiz_accuracy_m_median": round(float(np.median([g["horiz_accuracy"] for g in fixes])), 4),
    }


def main() -> None:
    """Run the benchmark; print JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", type=Path, default=ROOT / "demo_out" / "map")
    ap.add_argument("--flight", type=Path, default=ROOT / "demo_out" / "flights" / "noon")
    ap.add_argument("--source", choices=("playback", "mavlink"), default="playback")
    ap.add_argument("--frame-delay-ms", type=float, default=0.0)
    ap.add_argument(
        "--imu-message",
        choices=("highres_imu", "scaled_imu"),
        default="highres_imu",
        help="what --source mavlink serves the IMU as",
    )
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--out-rate", type=float, default=10.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        t = time.perf_counter()
        nav_flight(args.map, args.flight, work / "logged", max_frames=args.max_frames)
        logged_s = time.perf_counter() - t
        logged = {**_steps(work / "logged"), "wall_s": round(logged_s, 1)}
        logged["rmse_m"] = json.loads((work / "logged" / "metrics.json").read_text())[
            "rmse_horizontal_m"
        ]
        port = _port()
        done = PROCESSES.Event()
        received = work / "received.jsonl"
        rx = PROCESSES.Process(target=_receive, args=(port, done, str(received)), daemon=True)
        rx.start()
        out = f"udpout:127.0.0.1:{port}"
        t = time.perf_counter()
        if args.source == "playback":
            nav_live(args.map, args.flight, work / "live", mavlink_out=out,
                     frame_delay_ms=args.frame_delay_ms, out_rate_hz=args.out_rate,
                     max_frames=args.max_frames)  # fmt: skip
        else:
            port_in = _port()
            frames = work / "frames"
            frames.mkdir()
            server = PROCESSES.Process(
                target=_serve,
                args=(2.0, args.flight, f"udpout:127.0.0.1:{port_in}", frames),  # 2 s: link open
                kwargs={
                    "frame_delay_s": args.frame_delay_ms * 1e-3,
                    "n_frames": args.max_frames,
                    "imu_message": args.imu_message,
                },
                daemon=True,
            )
            server.start()
            nav_live(args.map, args.flight, work / "live", mavlink_in=f"udpin:127.0.0.1:{port_in}",
                     frames=str(frames), mavlink_out=out, out_rate_hz=args.out_rate,
                     end_after_silence_s=2.0)  # fmt: skip
        live_s = time.perf_counter() - t
        time.sleep(0.5)
        done.set()
        rx.join()
        got = [json.loads(line) for line in received.read_text().splitlines()]
        stats = json.loads((work / "live" / "run.json").read_text())["live_stats"]
        fixes = [g for g in got if g["fix_type"] == 3]
        t_ns = np.array([g["time_usec"] * 1000 for g in fixes], dtype=np.int64)
        refmap = ReferenceMap.open(args.map)
        try:
            world = refmap.ortho.world
            xy = np.array([world.world_from_lonlat(g["lon"] * 1e-7, g["lat"] * 1e-7)[0]
                           for g in fixes]).reshape(-1, 2)  # fmt: skip
        finally:
            refmap.close()
        truth = truth_at(Flight.open(args.flight).read_ground_truth(), t_ns)
        err = np.hypot(*(xy - truth.world_xy).T)
        wall = np.array([g["wall_s"] for g in fixes])
        live = {**_steps(work / "live"), "wall_s": round(live_s, 1)}
        report = {
            "bench": "live",
            "map": str(args.map),
            "flight": str(args.flight),
            "source": args.source,
            "imu_message": args.imu_message if args.source == "mavlink" else None,
            "frame_delay_ms": args.frame_delay_ms,
            "out_rate_hz": args.out_rate,
            "logged": logged,
            "live": {
                **live,
                "step_median_ratio_live_to_logged": round(
                    live["step_ms_median"] / logged["step_ms_median"], 3
                ),
                "frame_to_state_ms_median": stats["frame_to_state_ms_median"],
                "frame_to_state_ms_p95": stats["frame_to_state_ms_p95"],
                "image_to_message_ms_median": stats["image_to_message_ms_median"],
                "image_to_message_ms_p95": stats["image_to_message_ms_p95"],
                "frames_dropped": stats["frames_dropped"],
                "frames_behind_max": stats["frames_behind_max"],
            },
            "received": _received(fixes, t_ns, wall, err),
        }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
