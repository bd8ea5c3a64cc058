"""A smooth multirotor trajectory along a planned path, with exact rates and specific force.

The vehicle hovers, ramps up to cruise speed, follows the path with rounded turns (slowing
down in tight ones), a seeded lateral wander, altitude and yaw wobble, ramps down and hovers
again. Position and yaw are quintic splines in time, so velocity, acceleration and jerk are
exact and continuous; attitude and body angular rate follow analytically from differential
flatness of a multirotor (thrust along body z); `replay.sim.imu` samples them as an IMU.

Frames: world = ENU [m], body = FLU; ``world_R_body`` maps body vectors into the world.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt
from scipy.interpolate import BSpline, make_interp_spline

from geonav.geo.path import PathPolyline

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

GRAVITY_MPS2: float = 9.81
"""Must match ``gtsam.PreintegrationParams.MakeSharedU(9.81)``; gravity is (0, 0, -9.81)."""


GRID_LATERAL_EXTENT_M: float = 5.0
"""Lateral half-width of the reference grid; the wander must stay inside it [m]."""


MAX_TURN_DEG: float = 170.0
"""Sharper path corners (near U-turns) cannot be rounded tangent-to-tangent."""


_SAMPLE_STEP_S = 0.25  # spacing of the spline's interpolation points [s]


_WOBBLE_PERIODS_S = (20.0, 80.0)  # range of the wobble sinusoids' periods at cruise speed


_TAPER_S = 6.0  # wander fades in/out over this many seconds of cruise distance


_CUT_MARGIN_M = 0.25  # a turn may cut the corner by at most lateral_wander_m + this


_WANDER_TURN_DEG = 15.0  # the wander fades out around turns of at least this much; a real


# path (turku's) bends by a few degrees every few metres, where it would never wander
_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)


def _smoothstep(u: FloatArray) -> FloatArray:
    """0 -> 1 on [0, 1] with first to third derivatives zero at both ends (septic)."""
    u = np.clip(u, 0.0, 1.0)
    out: FloatArray = u**4 * (35.0 + u * (-84.0 + u * (70.0 - 20.0 * u)))
    return out


def _smoothstep_integral(u: FloatArray) -> FloatArray:
    """Integral of _smoothstep from 0 to u, for u in [0, 1] (1/2 at u = 1)."""
    u = np.clip(u, 0.0, 1.0)
    out: FloatArray = u**5 * (7.0 + u * (-14.0 + u * (10.0 - 2.5 * u)))
    return out


_SMOOTHSTEP_PEAK_SLOPE = 35.0 / 16.0


@dataclass(frozen=True, slots=True)
class TrajectoryConfig:
    """How the simulated vehicle flies along the path."""

    cruise_speed_mps: float = 4.6
    """Ground speed on straight parts [m/s]. The default is deliberately not a whole
    number of 0.5 m grid steps per 10 Hz frame: at 5 m/s every frame of the cruise would
    land on the same along-track phase of the reference grid (on turku, 89% of the frames
    within 0.1 m of a reference station), and the fixes would be more accurate than on any
    real flight."""
    accel_time_s: float = 6.0
    """Duration of the smooth speed ramp from hover to cruise, and back at the end [s]."""
    hover_s: float = 3.0
    """Hover at the start (take-off done: at altitude, still) and at the end [s]."""
    altitude_m: float = 40.0
    """Height above the ground plane z = 0 [m]."""
    altitude_wobble_m: float = 0.5
    """Largest smooth deviation from altitude_m [m]."""
    lateral_wander_m: float = 2.5
    """Largest lateral offset from the path on straight parts [m], < GRID_LATERAL_EXTENT_M."""
    yaw_wobble_deg: float = 1.5
    """Largest smooth yaw deviation from the planned heading [deg]."""
    heading_deg: float | None = None
    """None: planned heading = tangent of the rounded path; else this constant yaw, CCW from
    east [deg]."""
    corner_radius_m: float = 15.0
    """Smallest turn radius wanted [m]: curvature rises and falls smoothly through a turn and
    peaks at 1 / corner_radius_m, or lower. Turns are tightened where segments are short or
    where the corner cut would exceed lateral_wander_m + 0.25 m; the vehicle then slows
    down (turn_accel_mps2)."""
    turn_accel_mps2: float = 1.5
    """Largest centripetal acceleration in turns; the vehicle slows down to keep it [m/s^2]."""
    start_station_m: float = 0.0
    """Station of the start (hover) point along the path [m]."""
    end_station_m: float | None = None
    """Station of the end (hover) point [m]; None = path end."""
    duration_s: float | None = None
    """Optional cap on the total flight time [s]; the flight then ends early (with its ramp
    down and hover)."""
    seed: int = 0
    """Seed of the wander, wobble and their phases."""

    def __post_init__(self) -> None:
        positive = ("cruise_speed_mps", "accel_time_s", "altitude_m", "corner_radius_m")
        nonnegative = ("hover_s", "altitude_wobble_m", "yaw_wobble_deg", "start_station_m")
        for name in (*positive, "turn_accel_mps2", *nonnegative, "lateral_wander_m"):
            value, strict = getattr(self, name), name in (*positive, "turn_accel_mps2")
            if not (math.isfinite(value) and (value > 0 or (value == 0 and not strict))):
                raise ValueError(f"{name} must be finite, {'>' if strict else '>='} 0: {value!r}")
        limits = {
            "lateral_wander_m": GRID_LATERAL_EXTENT_M,
            "altitude_wobble_m": self.altitude_m,
            "yaw_wobble_deg": 45.0,
        }
        for name, limit in limits.items():
            if not getattr(self, name) < limit:
                raise ValueError(f"{name} must be < {limit}, got {getattr(self, name)!r}")
        if self.heading_deg is not None and not math.isfinite(self.heading_deg):
            raise ValueError(f"heading_deg must be finite or None, got {self.heading_deg!r}")
        if self.end_station_m is not None and not self.end_station_m > self.start_station_m:
            raise ValueError(f"end_station_m {self.end_station_m!r} must be > start_station_m")
        if self.duration_s is not None and not self.duration_s > 2 * self.hover_s:
            raise ValueError(f"duration_s {self.duration_s!r} must exceed 2 * hover_s")


class _RoundedPath:
    """The polyline with smooth turns, parametrised by its own arc length sigma [m].

    Each turn changes heading by smoothstep(u) * delta over its length: curvature and its first
    two derivatives are zero at both ends, and the turn is tangent to both segments,
    symmetric about the corner's bisector.
    """

    def __init__(self, path: PathPolyline, config: TrajectoryConfig) -> None:
        xy, station = path.world_xy, path.station_m
        seg = np.diff(xy, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        delta = np.angle(np.exp(1j * np.diff(np.arctan2(seg[:, 1], seg[:, 0]))))
        heading = np.arctan2(seg[0, 1], seg[0, 0]) + np.concatenate([[0.0], np.cumsum(delta)])
        big = np.abs(delta) > math.radians(MAX_TURN_DEG)
        if np.any(big):
            raise ValueError(
                f"path turns by more than {MAX_TURN_DEG} deg at vertex {1 + int(np.argmax(big))}"
            )
        max_cut = config.lateral_wander_m + _CUT_MARGIN_M
        min_length = config.cruise_speed_mps * config.accel_time_s / 2  # gentle small turns
        length = np.zeros(len(delta))  # turn length at each interior vertex [m]
        tangent_d = np.zeros(len(xy))  # vertex to tangent point [m]
        for i, dlt in enumerate(np.abs(delta)):
            if dlt < 1e-9:
                continue
            c_d, c_cut = self._unit_turn(dlt)
            wanted = _SMOOTHSTEP_PEAK_SLOPE * dlt * config.corner_radius_m  # peak kappa 1/R
            length[i] = min(max(wanted, min_length), max_cut / c_cut)
            tangent_d[i + 1] = c_d * length[i]
        fit = seg_len / np.maximum(tangent_d[:-1] + tangent_d[1:], 1e-300)
        scale = np.minimum(1.0, np.minimum(np.r_[np.inf, fit], np.r_[fit, np.inf]))
        tangent_d, length = tangent_d * scale, length * scale[1:-1]
        # Pieces: straight (delta 0) and turns, with start point, heading, length.
        p0, h0, dl, ln, st = [], [], [], [], []  # st: polyline station at each piece's start
        for j in range(len(seg)):
            u = seg[j] / seg_len[j]
            pieces = [(xy[j] + tangent_d[j] * u, 0.0, seg_len[j] - tangent_d[j] - tangent_d[j + 1])]
            st.append(station[j] + tangent_d[j])
            if j + 1 < len(seg) and length[j] > 0:
                pieces.append((xy[j + 1] - tangent_d[j + 1] * u, delta[j], length[j]))
                st.append(station[j + 1] - tangent_d[j + 1])
            for start, turn, piece_len in pieces:
                p0.append(start)
                h0.append(heading[j])
                dl.append(turn)
                ln.append(piece_len)
        keep = np.asarray(ln) > 1e-9
        self.p0 = np.asarray(p0)[keep]
        self.h0, self.delta = np.asarray(h0)[keep], np.asarray(dl)[keep]
        self.length = np.asarray(ln)[keep]
        self.sigma0 = np.concatenate([[0.0], np.cumsum(self.length)])
        self.station0 = np.concatenate([np.asarray(st)[keep], [path.length_m]])

    @staticmethod
    def _unit_turn(delta_abs: float) -> tuple[float, float]:
        """Tangent distance and corner cut of a turn of unit length by delta_abs [rad]."""
        u = (_GL_X + 1) / 2
        ang = delta_abs * _smoothstep(u)
        end_x, end_y = np.cos(ang) @ _GL_W / 2, np.sin(ang) @ _GL_W / 2
        cut = float(np.sin(delta_abs * _smoothstep(u / 2)) @ _GL_W / 4)
        return float(end_x - end_y / math.tan(delta_abs)), cut

    def evaluate(self, sigma: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World xy (N, 2) [m] and tangent heading (N,) [rad, unwrapped] at sigma (N,)."""
        k = np.clip(np.searchsorted(self.sigma0, sigma, side="right") - 1, 0, len(self.length) - 1)
        ln, dl, h0 = self.length[k], self.delta[k], self.h0[k]
        u = np.clip((sigma - self.sigma0[k]) / ln, 0.0, 1.0)
        x = u[:, None] * (_GL_X[None] + 1) / 2  # quadrature nodes on [0, u]
        ang = h0[:, None] + dl[:, None] * _smoothstep(x)
        w = (ln * u / 2)[:, None] * _GL_W[None]
        xy = self.p0[k] + np.stack([(np.cos(ang) * w).sum(1), (np.sin(ang) * w).sum(1)], axis=1)
        return xy, h0 + dl * _smoothstep(u)

    def bump(self, sigma: FloatArray, i: int, ramp_m: FloatArray | float) -> FloatArray:
        """1 over piece i, fading smoothly to 0 over ramp_m before and after it."""
        a, b = self.sigma0[i], self.sigma0[i + 1]
        return _smoothstep((sigma - a + ramp_m) / ramp_m) * (1 - _smoothstep((sigma - b) / ramp_m))


def _wobble(
    rng: np.random.Generator, sigma: FloatArray, span: FloatArray, wavelength_m: FloatArray
) -> FloatArray:
    """Seeded sum of three sinusoids at sigma, scaled so that max |.| over span is 1."""
    lam = rng.uniform(wavelength_m[0], wavelength_m[1], size=3)
    phase, weight = rng.uniform(0, 2 * np.pi, size=3), rng.uniform(0.5, 1.0, size=3)

    f = (weight * np.sin(2 * np.pi * np.r_[sigma, span][:, None] / lam + phase)).sum(1)
    return f[: len(sigma)] / max(float(np.abs(f[len(sigma) :]).max()), 1e-12)


def _schedule(
    rounded: _RoundedPath, cfg: TrajectoryConfig, turns: list[int], sig_a: float, sig_b: float
) -> tuple[FloatArray, FloatArray, float]:
    """Interpolation times (N,) [s], the arc length reached at each (N,) [m], and the end's."""
    cruise = cfg.cruise_speed_mps
    # Speed along sigma: cruise, slowed for each turn over about accel_time_s before and after.
    sigma = np.linspace(sig_a, sig_b, max(int((sig_b - sig_a) / 0.05), 16) + 1)
    speed = np.full_like(sigma, cruise)
    for i in turns:
        kappa_peak = _SMOOTHSTEP_PEAK_SLOPE * abs(rounded.delta[i]) / rounded.length[i]
        v_turn = min(cruise, math.sqrt(cfg.turn_accel_mps2 / kappa_peak))
        if v_turn < cruise:
            ramp = 0.5 * (cruise + v_turn) * cfg.accel_time_s
            speed *= 1 - (1 - v_turn / cruise) * rounded.bump(sigma, i, ramp)
    # Pseudo-time tau(sigma) at full speed profile; real time warps it with the ramps.
    dtau = np.diff(sigma) * 0.5 * (1 / speed[1:] + 1 / speed[:-1])
    tau = np.concatenate([[0.0], np.cumsum(dtau)])
    # Real time: hover, ramp (time ramp_s) to speed fraction g_max, cruise, ramp, hover.
    tau_nat = float(tau[-1])
    ramp_s, g_max = cfg.accel_time_s, min(1.0, tau_nat / cfg.accel_time_s)
    tau_eff = tau_nat / g_max  # tau that would pass at g_max, from ramp start to ramp end
    avail = math.inf if cfg.duration_s is None else cfg.duration_s - 2 * cfg.hover_s
    if ramp_s + tau_eff > avail:  # capped: end early, same peak acceleration if possible
        if avail >= 2 * ramp_s:
            g_max, tau_eff = 1.0, avail - ramp_s
        else:
            ramp_s = tau_eff = avail / 2
            g_max = min(ramp_s / cfg.accel_time_s, tau_nat / ramp_s)
    tau_total = g_max * tau_eff
    t1 = 2 * cfg.hover_s + ramp_s + tau_eff
    sigma_of_tau = make_interp_spline(tau, sigma, k=3)
    sig_b = float(sigma_of_tau(tau_total))
    # Interpolation points in time.
    t = np.linspace(0.0, t1, math.ceil(t1 / _SAMPLE_STEP_S) + 1)
    t_up, t_down = cfg.hover_s, cfg.hover_s + tau_eff
    u_down = np.clip((t - t_down) / ramp_s, 0.0, 1.0)
    tau_t = g_max * (
        ramp_s * _smoothstep_integral((t - t_up) / ramp_s)
        + np.clip(t - t_up - ramp_s, 0.0, tau_eff - ramp_s)
        + ramp_s * (u_down - _smoothstep_integral(u_down))
    )
    sig_t = np.clip(sigma_of_tau(np.minimum(tau_t, tau_total)), sig_a, sig_b)
    return t, sig_t, sig_b


class Motion(Protocol):
    """What the simulator samples: a `Trajectory`, or one behind a hand-held start."""

    t0_s: float
    t1_s: float

    def world_t_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """Body position in the world (N, 3) [m]."""

    def velocity_world(self, t_s: npt.ArrayLike) -> FloatArray:
        """World-frame velocity (N, 3) [m/s]."""

    def yaw(self, t_s: npt.ArrayLike) -> FloatArray:
        """Heading, CCW from east, continuous (N,) [rad]."""

    def world_R_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """Body attitude (N, 3, 3)."""

    def omega_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """Exact body angular rate (N, 3) [rad/s]."""

    def specific_force_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """Ideal accelerometer reading in the body frame (N, 3) [m/s^2]."""


class Trajectory:
    """A C^4-smooth trajectory: position and yaw are quintic splines in time.

    Attitude follows from differential flatness: thrust t = a + g e_z along body z, and the
    yaw psi is the heading for which body y is perpendicular to (cos psi, sin psi, 0) (the
    ZXY-Euler yaw; it differs from atan2(R10, R00) by O(roll * pitch)).

    Attributes:
        path: The planned path the trajectory follows.
        config: The configuration it was built with.
        t0_s: Start time (0) [s].
        t1_s: End time [s].
    """

    def __init__(self, path: PathPolyline, config: TrajectoryConfig, spline: BSpline) -> None:
        self.path, self.config = path, config
        self._splines = [spline, *(spline.derivative(nu) for nu in (1, 2, 3))]
        self.t0_s, self.t1_s = float(spline.t[0]), float(spline.t[-1])

    @classmethod
    def along(cls, path: PathPolyline, config: TrajectoryConfig) -> Trajectory:
        """Plan a flight along a path.

        Args:
            path: Planned path in the world frame.
            config: Speeds, wander and timing.

        Raises:
            ValueError: Stations outside the path, or a corner sharper than MAX_TURN_DEG.
        """
        cfg, cruise = config, config.cruise_speed_mps
        end_station = path.length_m if cfg.end_station_m is None else cfg.end_station_m
        if not cfg.start_station_m < end_station <= path.length_m + 1e-9:
            raise ValueError(
                f"stations [{cfg.start_station_m}, {end_station}] must be increasing and within "
                f"the path [0, {path.length_m:.3f}] m"
            )
        rounded = _RoundedPath(path, cfg)
        sig_a = float(np.interp(cfg.start_station_m, rounded.station0, rounded.sigma0))
        sig_b = float(np.interp(end_station, rounded.station0, rounded.sigma0))
        turns = [int(i) for i in np.flatnonzero(rounded.delta != 0)]
        t, sig_t, sig_b = _schedule(rounded, cfg, turns, sig_a, sig_b)
        # Wander (lateral), altitude and yaw wobble: functions of sigma, fading out at both ends.
        rng = np.random.default_rng(cfg.seed)
        wavelength = np.asarray(_WOBBLE_PERIODS_S) * cruise
        taper = _TAPER_S * cruise
        start = _smoothstep((sig_t - sig_a) / taper)
        end = _smoothstep((sig_b - sig_t) / taper)
        ends = start * end
        span = np.linspace(sig_a, sig_b, 4001)
        lat_env = ends.copy()
        for i in turns:  # wander fades out around real turns, not around small bends
            if abs(float(rounded.delta[i])) >= math.radians(_WANDER_TURN_DEG):
                lat_env *= 1 - rounded.bump(sig_t, i, taper)
        walk = [_wobble(rng, sig_t, span, wavelength) for _ in range(3)]
        # Hovering, the vehicle holds a seeded offset from the path (lateral and yaw), as a
        # real one would: not exactly on a reference pose. Weights sum to <= 1: |lat| <= L.
        hover_lat, hover_yaw = rng.uniform(-0.5, 0.5, 2), rng.uniform(-1.0, 1.0, 2)
        hold = np.stack([1 - start, start * (1 - end)])
        lateral = cfg.lateral_wander_m * (lat_env * walk[0] + hover_lat @ hold)
        xy, tangent_yaw = rounded.evaluate(sig_t)
        xy = xy + lateral[:, None] * np.stack([-np.sin(tangent_yaw), np.cos(tangent_yaw)], 1)
        z = cfg.altitude_m + cfg.altitude_wobble_m * ends * walk[1]
        yaw = tangent_yaw if cfg.heading_deg is None else 0 * t + math.radians(cfg.heading_deg)
        yaw = yaw + math.radians(cfg.yaw_wobble_deg) * (ends * walk[2] + hover_yaw @ hold)
        still = [(1, np.zeros(4)), (2, np.zeros(4))]
        spline = make_interp_spline(t, np.column_stack([xy, z, yaw]), k=5, bc_type=(still, still))
        logger.debug(
            "trajectory: %.1f s, sigma %.1f..%.1f m, %d turns", t[-1], sig_a, sig_b, len(turns)
        )
        return cls(path, cfg, spline)

    def _eval(self, t_s: npt.ArrayLike, nu: int) -> FloatArray:
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if t.ndim != 1 or np.any(t < self.t0_s - 1e-9) or np.any(t > self.t1_s + 1e-9):
            raise ValueError(f"times must be (N,) within [{self.t0_s}, {self.t1_s}] s")
        out: FloatArray = self._splines[nu](np.clip(t, self.t0_s, self.t1_s))
        return out

    def world_t_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """Body position in the world, (N,) times [s] -> (N, 3) [m]."""
        return self._eval(t_s, 0)[:, :3]

    def velocity_world(self, t_s: npt.ArrayLike) -> FloatArray:
        """World-frame velocity (N, 3) [m/s]."""
        return self._eval(t_s, 1)[:, :3]

    def yaw(self, t_s: npt.ArrayLike) -> FloatArray:
        """Flat-output yaw, CCW from east, unwrapped (continuous, not wrapped to pi) (N,) [rad]."""
        return self._eval(t_s, 0)[:, 3]

    def _attitude(self, t_s: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """world_R_body (N, 3, 3), its time derivative (N, 3, 3), thrust vector (N, 3)."""
        d0, d2, d3 = self._eval(t_s, 0), self._eval(t_s, 2), self._eval(t_s, 3)
        psi, dpsi = d0[:, 3], self._eval(t_s, 1)[:, 3]
        thrust = d2[:, :3] + np.array([0.0, 0.0, GRAVITY_MPS2])
        jerk = d3[:, :3]

        def unit_and_rate(w: FloatArray, dw: FloatArray) -> tuple[FloatArray, FloatArray]:
            norm = np.linalg.norm(w, axis=1, keepdims=True)
            e = w / norm
            return e, (dw - e * np.sum(e * dw, axis=1, keepdims=True)) / norm

        z_b, dz_b = unit_and_rate(thrust, jerk)
        x_c = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], axis=1)
        dx_c = dpsi[:, None] * np.stack([-np.sin(psi), np.cos(psi), np.zeros_like(psi)], axis=1)
        w = np.cross(z_b, x_c)
        y_b, dy_b = unit_and_rate(w, np.cross(dz_b, x_c) + np.cross(z_b, dx_c))
        x_b = np.cross(y_b, z_b)
        dx_b = np.cross(dy_b, z_b) + np.cross(y_b, dz_b)
        return np.stack([x_b, y_b, z_b], axis=2), np.stack([dx_b, dy_b, dz_b], axis=2), thrust

    def world_R_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """Body attitude (N, 3, 3): columns are body x (forward), y (left), z (up) in world."""
        return self._attitude(t_s)[0]

    def omega_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """Exact body angular rate, vee(R^T dR/dt), in the body frame (N, 3) [rad/s]."""
        rot, drot, _ = self._attitude(t_s)
        skew = np.einsum("nki,nkj->nij", rot, drot)
        skew = 0.5 * (skew - np.swapaxes(skew, 1, 2))
        return np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], axis=1)

    def specific_force_body(self, t_s: npt.ArrayLike) -> FloatArray:
        """What an ideal accelerometer reads: R^T (a - g_vec), in the body frame (N, 3) [m/s^2]."""
        rot, _, thrust = self._attitude(t_s)
        return np.einsum("nki,nk->ni", rot, thrust)
