"""The navigator's fix checks: the start-up search, and which fixes it takes once running.

`NavigatorChecks` is the part of `geonav.nav.navigator.Navigator` that decides, with
`geonav.nav.integrity`, which localizer fixes the graph gets:

- searching (no graph yet): the frames of the last `IntegrityConfig.consensus_window_s`
  wait until a kinematic consensus of their fixes (and, with a start pose, agreement
  with it); the graph then starts from the consensus's first fix, and a start-up
  solution that disagrees with its fixes is refused (a new graph, the search goes on);
- running: a fix must agree with its neighbours' innovations (or, coasting, with a
  consensus of them) before it meets the gate; each frame gets its status.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import numpy.typing as npt

from factors.kernel_pose import chi2_quantile
from factors.noise_models import position_cov_enu
from geonav.geo.path import PathPolyline
from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.nav.fix_model import Scaled
from geonav.nav.fuser import Fuser
from geonav.nav.integrity import (
    MAX_CANDIDATES,
    Innovation,
    Innovations,
    kinematic_consensus,
    reach_m,
    startup_consistent,
)
from geonav.nav.keyframe_factors import Keyframe
from geonav.nav.nav_frame import COASTING, LOST, SEARCHING, TRACKING, NavFrame
from geonav.nav.navigator_config import NavigatorConfig, StartPose

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


class NavigatorChecks:
    """The navigator's start-up search and fix checks (a base of `Navigator`)."""

    config: NavigatorConfig
    start: StartPose | None
    localizer: Any
    fuser: Fuser
    fixes: Any
    innovations: Innovations
    startups_refused: int
    _fuser_args: tuple[Any, ...]
    _max_search_m: float
    _pre: list[NavFrame]
    _scaled: dict[int, Scaled]
    _startup: dict[int, tuple[FloatArray, FloatArray]]
    _waiting: dict[int, NavFrame]
    _first_t_ns: int | None
    _last_pushed_ns: int | None
    _last_used_ns: int | None
    _last_added_xy: FloatArray | None
    _map_altitude_m: float

    path: PathPolyline

    def _push(self, nf: NavFrame, scaled: Scaled | None, pred: Any | None) -> list[NavFrame]:
        raise NotImplementedError

    def _bridge(self, t_ns: int) -> None:
        raise NotImplementedError

    def _add_fix(self, nf: NavFrame, scaled: Scaled, pred: Any | None = None) -> int:
        raise NotImplementedError

    def _store(self, kfs: list[Keyframe]) -> list[NavFrame]:
        raise NotImplementedError

    def _agrees(self, nf: NavFrame, scaled: Scaled, pred: Any) -> bool:
        """Running: does the fix agree with its recent neighbours?"""
        assert nf.fix is not None  # noqa: S101
        icfg = self.config.integrity
        pose = pred[0].pose()
        inn = Innovation(
            nf.t_ns,
            np.asarray(nf.fix.world_xy, dtype=np.float64) - np.array([pose.x(), pose.y()]),
            np.asarray(scaled[0], dtype=np.float64)[:2, :2],
            np.asarray(pred[1], dtype=np.float64)[:2, :2],
        )
        loose = reach_m(inn.cov_pred_m2) > self.localizer.config.window_half_m
        if self._coasting(nf.t_ns) and loose:  # re-localisation: a consensus, as at start-up
            ok, check = self.innovations.consensus(inn), "no_consensus"
        else:
            ok, check = bool(self.innovations.agreeing(inn, icfg.agree_window_s)), "disagrees"
        self.innovations.add(inn)
        keep_s = max(icfg.agree_window_s, icfg.consensus_window_s)
        self.innovations.drop_before(nf.t_ns - round(keep_s * 1e9))
        if not ok:
            nf.fix_check = check
        return ok

    def _coasting(self, t_ns: int) -> bool:
        """No fix used for `IntegrityConfig.coast_after_s`."""
        last = self._last_used_ns
        return last is None or (t_ns - last) * 1e-9 > self.config.integrity.coast_after_s

    def _after_step(self, nf: NavFrame, pred: Any) -> None:
        """Running: the frame's status, and the correction moves the kept innovations."""
        if nf.fix_used:
            self._last_used_ns = nf.t_ns
        elif nf.fix is not None and nf.fix.status is FixStatus.OK and not nf.fix_check:
            nf.fix_check = "gate"
        if not self._coasting(nf.t_ns):
            nf.status = TRACKING
        elif nf.cov_enu_m2 is not None:
            far = reach_m(nf.cov_enu_m2) + self.localizer.config.window_half_m
            nf.status = COASTING if far <= self._max_search_m else LOST
        if nf.world_T_body is not None and pred is not None:
            pose = pred[0].pose()
            self.innovations.shift(nf.world_T_body[:2, 3] - np.array([pose.x(), pose.y()]))

    def _near_start(self, nf: NavFrame, scaled: Scaled) -> bool:
        """Searching: could the vehicle be at this fix, given the start and the time since?"""
        if self.start is None or nf.fix is None:
            return True
        dt = 0.0 if self._first_t_ns is None else (nf.t_ns - self._first_t_ns) * 1e-9
        reach2 = self.start.sigma_m**2 + (self.config.max_speed_mps * dt) ** 2
        cov = np.asarray(scaled[0], dtype=np.float64)[:2, :2] + reach2 * np.eye(2)
        r = np.asarray(nf.fix.world_xy, dtype=np.float64) - np.asarray(self.start.world_xy)
        bound = chi2_quantile(self.config.integrity.consensus_probability, 2)
        return float(r @ np.linalg.solve(cov, r)) <= bound

    def _release(self, nf: NavFrame) -> NavFrame:
        """A searching frame leaves the consensus window without a pose."""
        self._scaled.pop(nf.t_ns, None)
        if nf.fix is not None and nf.fix.status is FixStatus.OK and not nf.fix_check:
            nf.fix_check = "no_consensus"
        return nf

    def _start_given(self, nf: NavFrame) -> list[NavFrame]:
        """A start pose with a heading: the graph starts at this frame, on the IMU alone."""
        start = self.start
        assert start is not None and start.yaw_rad is not None  # noqa: S101
        z = self.fuser.factors.altitude_at(nf.t_ns)
        kfs = self.fuser.start_at(
            nf.t_ns,
            start.world_xy,
            start.sigma_m,
            start.yaw_rad,
            start.yaw_sigma_rad,
            z if z is not None else self._map_altitude_m,
        )
        self._waiting[nf.t_ns] = nf
        self._last_pushed_ns = nf.t_ns
        done = self._store(kfs)
        nf.status = COASTING
        if nf.fix is not None and nf.fix.status is FixStatus.OK:
            nf.fix_check = "no_consensus"
        return done

    def _search(self, nf: NavFrame, scaled: Scaled | None) -> list[NavFrame]:
        """Searching: keep the frame until a consensus of fixes starts the graph."""
        if self.start is not None and self.start.yaw_rad is not None:
            return self._start_given(nf)
        icfg = self.config.integrity
        self._pre.append(nf)
        if scaled is not None:
            if not self._near_start(nf, scaled):
                nf.fix_check = "start_disagrees"
            else:
                self._scaled[nf.t_ns] = scaled
                cand = [f for f in self._pre if f.t_ns in self._scaled][-MAX_CANDIDATES:]
                inl = kinematic_consensus(
                    [(f.t_ns - nf.t_ns) * 1e-9 for f in cand],
                    [f.fix.world_xy for f in cand],  # type: ignore[union-attr]
                    [self._scaled[f.t_ns][0] for f in cand],
                    icfg,
                    self.config.max_speed_mps,
                )
                if inl is not None:
                    return self._begin([cand[i] for i in inl])
        out = []
        lo = nf.t_ns - round(icfg.consensus_window_s * 1e9)
        while self._pre and self._pre[0].t_ns < lo:
            out.append(self._release(self._pre.pop(0)))
        self.fuser.stream.drop_before(self._pre[0].t_ns)
        return out

    def _begin(self, agreeing: list[NavFrame]) -> list[NavFrame]:
        """A consensus: the graph starts from its first fix; the frames since are pushed."""
        first, take = agreeing[0].t_ns, {f.t_ns for f in agreeing}
        logger.info(
            "start-up consensus: %d fixes over %.1f s",
            len(agreeing),
            (agreeing[-1].t_ns - first) * 1e-9,
        )
        frames, self._pre = self._pre, []
        out: list[NavFrame] = []
        refused = False
        for f in frames:
            if f.t_ns < first:
                out.append(self._release(f))
                continue
            sc = self._scaled.pop(f.t_ns, None)
            if refused:  # the start-up was refused: the later frames search again
                out += self._search(f, sc)
                continue
            if self.fuser.started:  # the start-up came before the newest frames
                self._bridge(f.t_ns)
                out += self._push(f, sc, self.fuser.predict(f.t_ns))
                continue
            row = -1
            if f.t_ns in take and sc is not None and f.fix is not None:
                row = self._add_fix(f, sc)
                self._startup[f.t_ns] = (np.asarray(f.fix.world_xy), np.asarray(sc[0])[:2, :2])
            elif sc is not None:
                f.fix_check = "no_consensus"
            self._waiting[f.t_ns] = f
            kfs = self.fuser.push(f.t_ns, row)
            self._last_pushed_ns = f.t_ns
            if self.fuser.started:
                out += self._started(kfs)
                refused = self.fuser.n_keyframes == 0
        newest = frames[-1].t_ns
        for f in out:  # online, only the newest frame's pose was known at its own time
            if f.t_ns != newest and f.has_pose:
                f.status = SEARCHING
        return out

    def _fits_startup(self, nf: NavFrame, scaled: Scaled) -> bool:
        """Buffering for start-up: does the fix lie on the consensus's path?"""
        assert nf.fix is not None  # noqa: S101
        icfg = self.config.integrity
        lo = nf.t_ns - round(icfg.consensus_window_s * 1e9)
        prev = [(t, v) for t, v in self._startup.items() if t >= lo][-(MAX_CANDIDATES - 1) :]
        xy = np.asarray(nf.fix.world_xy, dtype=np.float64)
        cov = np.asarray(scaled[0], dtype=np.float64)[:2, :2]
        t_s = [(t - nf.t_ns) * 1e-9 for t, _ in prev] + [0.0]
        ok = (
            kinematic_consensus(
                t_s,
                [v[0] for _, v in prev] + [xy],
                [v[1] for _, v in prev] + [cov],
                icfg,
                self.config.max_speed_mps,
            )
            is not None
        )
        if ok:
            self._startup[nf.t_ns] = (xy, cov)
        else:
            nf.fix_check = "disagrees"
        return ok

    def _started(self, kfs: list[Keyframe]) -> list[NavFrame]:
        """The start-up solution: taken if it agrees with its fixes, else refused (search on)."""
        taken = [kf for kf in kfs if kf.fix >= 0 and kf.t_ns in self._startup]
        solved = [np.asarray(kf.state.pose().translation())[:2] for kf in taken]  # type: ignore[union-attr]
        ok = startup_consistent(
            [self._startup[kf.t_ns][0] for kf in taken],
            [self._startup[kf.t_ns][1] for kf in taken],
            solved,
            self.config.integrity.startup_probability,
        )
        if not ok:
            self.startups_refused += 1
            logger.warning(
                "start-up refused: the solution of %d keyframes disagrees with its %d fixes; "
                "searching on",
                len(kfs),
                len(taken),
            )
            out = [
                self._release(self._waiting.pop(kf.t_ns)) for kf in kfs if kf.t_ns in self._waiting
            ]
            for f in out:
                f.fix_used = False
            self._reset()
            return out
        done = self._store(kfs)
        by_t = {f.t_ns: f for f in done}
        for kf, xy in zip(taken, solved, strict=True):
            if kf.t_ns not in by_t or kf.state is None or kf.cov_pose is None:
                continue
            fxy, cov = self._startup[kf.t_ns]
            track = position_cov_enu(kf.state.pose(), kf.cov_pose)[:2, :2]  # the map's frame
            self.innovations.add(Innovation(kf.t_ns, fxy - xy, cov, track))
        if taken:
            self._last_used_ns = taken[-1].t_ns
        self._startup.clear()
        newest = by_t.get(kfs[-1].t_ns)
        if newest is not None:
            newest.status = TRACKING
        return done

    def _reset(self) -> None:
        """Back to searching with a new graph; the sensor streams are kept."""
        old = self.fuser
        self.fuser = Fuser(*self._fuser_args)
        self.fuser.stream = old.stream
        if old.altitude is not None:
            self.fuser.altitude = old.altitude
            self.fuser.factors.altitude = old.altitude
        self.fixes = self.fuser.fixes
        self._startup.clear()
        self._waiting.clear()
        self.innovations.clear()
        self._last_used_ns = None
        self._last_added_xy = None

    # -- motion between fixes ------------------------------------------------------------------

    def _fix_motion(self, fix: LocalizerFix) -> tuple[float, float] | None:
        """Motion (along, across the path) from the newest fix in the table to `fix` [m].

        Before the graph runs there is no prediction: the start-up fixes are chained over
        the distance between them (their errors are alike, so their difference is nearly
        the motion). None without a previous fix.
        """
        if self._last_added_xy is None:
            return None
        d = np.asarray(fix.world_xy, dtype=np.float64) - self._last_added_xy
        station, _ = self.path.project(self._last_added_xy)
        tangent = float(self.path.tangent_yaw_at(station)[0])
        c, s = math.cos(tangent), math.sin(tangent)
        return float(c * d[0] + s * d[1]), float(-s * d[0] + c * d[1])

    def _motion(self, t_ns: int, pred: Any | None) -> tuple[float, float] | None:
        """Predicted motion (along, across the path) since the last used fix [m], or None."""
        if pred is None or self._last_used_ns is None:
            return None
        v = np.asarray(pred[0].velocity(), dtype=np.float64)[:2]
        xy = np.asarray(pred[0].pose().translation(), dtype=np.float64)[:2]
        station, _ = self.path.project(xy)
        tangent = float(self.path.tangent_yaw_at(station)[0])
        dt = (t_ns - self._last_used_ns) * 1e-9
        da = dt * (math.cos(tangent) * v[0] + math.sin(tangent) * v[1])
        dc = dt * (-math.sin(tangent) * v[0] + math.cos(tangent) * v[1])
        return da, dc
