"""Live runs: sensor streams in (a played log or MAVLink), the state out to an autopilot."""
