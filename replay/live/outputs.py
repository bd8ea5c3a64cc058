"""Where a live run's state goes: MAVLink to an autopilot, or JSON Lines over UDP.

`MavlinkSink` sends `GPS_INPUT` or `ODOMETRY` (`replay.live.messages`) over any pymavlink
connection string (``udpout:HOST:PORT``, ``tcp:HOST:PORT``, a serial device), a
`HEARTBEAT` once a second whose `system_status` says what the navigator knows (active
while tracking, critical while coasting or lost, standby before the start-up), and a
`STATUSTEXT` whenever the navigator's status changes or the solver recovered, and with
each heartbeat two named values: ``gn_behind`` (camera frames waiting for the
navigator) and ``gn_nofix_s`` (seconds since the last fix the graph used; -1: none yet). A send that
fails (the link went away) is counted and the connection reopened, never raised.
`JsonUdpSink` sends one JSON object per state to ``HOST:PORT`` for anything else.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import socket
import time
from dataclasses import asdict, dataclass
from typing import Any

from geonav.errors import InputError
from geonav.evaluate import json_safe
from replay.live.messages import LiveState, gps_input_fields, json_record, odometry_fields

logger = logging.getLogger(__name__)

MESSAGES = ("gps_input", "odometry")
"""What `MavlinkSink` can send (`--mavlink-message`)."""
SYSTEM_ID = 1
"""geonav's MAVLink system id: the vehicle's (it is an onboard component)."""
COMPONENT_ID = 197
"""MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY."""
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE = {"searching": 3, "tracking": 4, "coasting": 5, "lost": 5}
"""HEARTBEAT system_status per navigator status: STANDBY, ACTIVE, CRITICAL."""
MAV_SEVERITY = {"tracking": 6, "coasting": 4, "lost": 2, "searching": 5, "recovered": 4}
"""STATUSTEXT severity per event: INFO, WARNING, CRITICAL, NOTICE."""


@dataclass(frozen=True, slots=True)
class Health:
    """What the heartbeat carries beside the status."""

    t_ns: int
    """Sensor time [ns]."""
    frames_behind: int
    """Camera frames waiting for the navigator."""
    no_fix_s: float
    """Sensor seconds since the last fix the graph used; NaN: none yet."""


REOPEN_AFTER_S = 1.0
"""A failed connection is reopened no sooner than this after the failure [s]."""


def _mavutil() -> Any:
    os.environ.setdefault("MAVLINK20", "1")  # ODOMETRY is a MAVLink 2 message
    from pymavlink import mavutil

    return mavutil


def open_connection(conn: str, what: str) -> Any:
    """A pymavlink connection, or an `InputError` naming `what` and the string.

    A serial device takes its baud rate after a comma (``/dev/ttyACM0,921600``).
    """
    device, _, baud = conn.rpartition(",")
    kwargs: dict[str, Any] = {"baud": int(baud)} if device and baud.isdigit() else {}
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # pymavlink prints its retries
            return _mavutil().mavlink_connection(
                device if kwargs else conn, source_system=SYSTEM_ID,
                source_component=COMPONENT_ID, dialect="common", retries=1, **kwargs,
            )  # fmt: skip
    except (OSError, ValueError, TypeError) as e:
        raise InputError(f"{what} {conn}: cannot open it ({e})") from None


class MavlinkSink:
    """GPS_INPUT or ODOMETRY, heartbeats and status texts over one MAVLink connection."""

    def __init__(self, conn: str, message: str = "gps_input", world: Any = None) -> None:
        if message not in MESSAGES:
            raise InputError(f"--mavlink-message: expected one of {MESSAGES}, got {message!r}")
        if message == "gps_input" and (world is None or not world.is_geodetic):
            raise InputError(
                "--mavlink-message gps_input: the map has no CRS, so there is no latitude and "
                "longitude to send (use odometry)"
            )
        self.conn_str, self.message, self.world = conn, message, world
        self._conn = open_connection(conn, "--mavlink-out")
        self.sent = 0
        """Messages of `message` sent."""
        self.errors = 0
        """Sends that failed (each followed by a reopen)."""
        self._failed_at = -math.inf

    def _send(self, name: str, fields: dict[str, Any]) -> bool:
        if self._conn is None:
            if time.monotonic() - self._failed_at < REOPEN_AFTER_S:
                return False
            try:
                self._conn = open_connection(self.conn_str, "--mavlink-out")
            except InputError:
                self._failed_at = time.monotonic()
                return False
        try:
            getattr(self._conn.mav, f"{name}_send")(**fields)
            return True
        except OSError as e:
            self.errors += 1
            logger.warning("--mavlink-out %s: %s failed (%s); reopening", self.conn_str, name, e)
            self._close()
            self._failed_at = time.monotonic()
            return False

    def state(self, state: LiveState | None, t_ns: int) -> None:
        """Send the state (None: no pose yet; sent as no fix for GPS_INPUT, nothing else)."""
        if self.message == "gps_input":
            ok = self._send("gps_input", gps_input_fields(state, self.world, t_ns))
        elif state is not None:
            ok = self._send("odometry", odometry_fields(state))
        else:
            return
        self.sent += ok

    def heartbeat(self, status: str, health: Health) -> None:
        """A HEARTBEAT with the status as MAV_STATE, and the health as named values."""
        self._send("heartbeat", {
            "type": MAV_TYPE_ONBOARD_CONTROLLER, "autopilot": MAV_AUTOPILOT_INVALID,
            "base_mode": 0, "custom_mode": 0, "system_status": MAV_STATE.get(status, 0),
        })  # fmt: skip
        boot_ms = int(health.t_ns // 1_000_000) & 0xFFFFFFFF
        self._send("named_value_int", {"time_boot_ms": boot_ms, "name": b"gn_behind",
                                       "value": health.frames_behind})  # fmt: skip
        no_fix = health.no_fix_s if math.isfinite(health.no_fix_s) else -1.0
        self._send("named_value_float", {"time_boot_ms": boot_ms, "name": b"gn_nofix_s",
                                         "value": no_fix})  # fmt: skip

    def text(self, event: str, text: str) -> None:
        """A STATUSTEXT (at most 50 characters)."""
        self._send("statustext", {
            "severity": MAV_SEVERITY.get(event, 6), "text": text[:50].encode("ascii", "replace"),
        })  # fmt: skip

    def _close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except OSError:
                pass

    def close(self) -> None:
        """Close the connection."""
        self._close()


class JsonUdpSink:
    """One JSON object per state (`replay.live.messages.json_record`) to HOST:PORT over UDP."""

    def __init__(self, address: str, world: Any = None) -> None:
        host, _, port = address.rpartition(":")
        try:
            self.address = (host or "127.0.0.1", int(port))
        except ValueError:
            raise InputError(f"--json-out: expected HOST:PORT, got {address!r}") from None
        self.world = world
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0

    def _send(self, obj: dict[str, Any]) -> None:
        try:
            self._sock.sendto(json.dumps(json_safe(obj)).encode(), self.address)
            self.sent += 1
        except OSError:
            self.errors += 1

    def state(self, state: LiveState | None, t_ns: int) -> None:
        """Send the state (or that there is none)."""
        self._send(json_record(state, self.world, t_ns))

    def heartbeat(self, status: str, health: Health) -> None:
        """A line with the status and the health."""
        self._send({"event": "health", "status": status, **asdict(health)})

    def text(self, event: str, text: str) -> None:
        """A line with the event."""
        self._send({"event": event, "text": text})

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()


Sink = MavlinkSink | JsonUdpSink
