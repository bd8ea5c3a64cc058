"""The kernel localizer of paper III-C and its outlier rejection (III-D), over a map.

`Localizer.localize` takes one live image and a predicted station: it turns and magnifies
the image to the references' heading and scale, encodes it, compares the code with the
codes of the map's window around the station (`geonav.localize.kernel`: weights, threshold,
weighted mean, covariance, rejection) and finds the heading by rotating the live image
(`geonav.localize.heading`); then both stages again from the rotation nearest that heading
(`LocalizerConfig.heading_passes`). The result is a `LocalizerFix` with per-stage timings.

Speed: the live image is normalised once (`Encoder.normalise`, the costly half of an
encoder), and the normalised image is what turns for the heading search. The rotated
images do not depend on the best reference, so with `single_batch` they are encoded in
one batch with the live image itself (the 0 deg rotation *is* the live image, so it is
not encoded twice: 11 images for the paper's -5..5 deg).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt

from geonav.codes.encoder import Encoder
from geonav.geo.path import PathPolyline
from geonav.localize.config import LocalizerConfig
from geonav.localize.fixes import FixStatus, LocalizerFix
from geonav.localize.heading import HeadingFix, heading_from_codes, rotate_images
from geonav.localize.kernel import (
    kernel_weights,
    localize_weights,
    nan_cov,
    nan_xy,
    null_by_search_size,
    null_peak_weight,
    path_axes_R_world,
)
from geonav.refmap.store import ReferenceMap

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

ALTITUDE_SCALE_RANGE = (0.5, 2.0)
"""Magnification of a live image to the map's altitude is clipped to this range [-]."""


def _ms(t0: int, t1: int) -> float:
    return (t1 - t0) / 1e6


class Localizer:
    """The kernel localizer over a reference map.

    Args:
        refmap: An opened map with codes (`geonav map train`).
        encoder: The encoder of those codes; default the map's own.
        config: Localizer settings.
        threads: onnxruntime threads when the map's encoder is opened here.
    """

    def __init__(
        self,
        refmap: ReferenceMap,
        encoder: Encoder | None = None,
        config: LocalizerConfig | None = None,
        threads: int = 1,
    ) -> None:
        self.refmap = refmap
        self.encoder = encoder if encoder is not None else refmap.encoder(threads=threads)
        self.config = (config or LocalizerConfig()).for_map(
            refmap.altitude_m, refmap.grid.config.spacing_m
        )
        """The settings, scaled to the map (`LocalizerConfig.for_map`), with the map's
        null peak (`LocalizerConfig.null_quantile`) in `min_peak_weight`."""
        self.search_nulls: dict[int, float] = {}
        """On an area map, the peak a fix found by a search of up to N references must beat,
        by N (`null_by_search_size`; at least `null_peak_weight`); empty elsewhere (a
        corridor's null is taken against the whole map already)."""
        self.null_peak_weight = math.nan
        """The peak a fix must beat on this map (`LocalizerConfig.null_quantile` and
        `null_margin`, or the same quantile of its turned null where the map has one,
        whichever is higher; NaN: not computed)."""
        q = self.config.null_quantile
        if q is not None and refmap.has_codes:
            far = refmap.camera.footprint_m(refmap.altitude_m)[1]
            self.null_peak_weight = null_peak_weight(
                refmap.codes(),
                refmap.null_positions,
                far,
                q,
                margin=self.config.null_margin,
                per_view=self._window_size(refmap) if refmap.is_area else None,
            )
            turned = refmap.manifest.get("encoder", {}).get("turned_null_peaks")
            if turned:  # the map's ground at every heading (geonav.map_train.turned_null)
                self.null_peak_weight = max(
                    self.null_peak_weight, float(np.quantile(np.asarray(turned), q))
                )
            if self.null_peak_weight >= 1.0 - 1e-6:  # unit codes: no peak can beat it
                logger.warning(
                    "%s: the map's views are too alike to tell apart (its null peak is "
                    "%.3f >= 1): no frame can get a fix; a larger reference footprint "
                    "(geonav map build --hfov) or another encoder may",
                    refmap.root,
                    self.null_peak_weight,
                )
            if refmap.is_area:  # a wider search must beat the null of its own size
                self.search_nulls = self._search_nulls(refmap, far, q)
            if math.isfinite(self.null_peak_weight):
                self.config = replace(
                    self.config,
                    min_peak_weight=max(self.config.min_peak_weight, self.null_peak_weight),
                )
        cam = refmap.camera
        self._hw = (cam.height_px, cam.width_px)
        self.path: PathPolyline | None = (
            refmap.path if refmap.manifest.get("path", {}).get("world_xy") is not None else None
        )
        angles = np.asarray(self.config.heading_angles_deg, dtype=np.float64)
        self._angles_deg = angles
        self._angles_rad = np.radians(angles)
        self._nonzero = angles != 0.0
        self.last_weights: FloatArray = np.zeros(0)
        """Kernel weights over the window of the last call (for displays)."""

    def localize(
        self,
        live_u8: npt.ArrayLike,
        station_m: float,
        t_ns: int = 0,
        search_half_m: float | None = None,
        yaw_offset_rad: float = 0.0,
        altitude_m: float | None = None,
    ) -> LocalizerFix:
        """Localize a live image in the window around a predicted station.

        With `search_half_m` wider than the window, the search has stages on the one
        encoding of the live image: the best reference within +-search_half_m of the
        station (a coarse search, for an uncertain prediction), the usual
        +-`LocalizerConfig.window_half_m` window around that reference's station, then
        the same window around the station of the fix it gave. The kernel's thresholded
        mean leans toward whichever side its window keeps, so the fix is taken where a
        prediction at it would take it.

        Args:
            live_u8: The live image, uint8 (H, W) at the map camera's size.
            station_m: Predicted along-track station [m].
            t_ns: Frame time [ns].
            search_half_m: Half length of the coarse search [m]; None or not wider than
                the window: no coarse stage.
            yaw_offset_rad: The predicted heading minus the path tangent, CCW [rad]: the
                live image is first turned by it to look as the references do (their
                heading is the tangent), and the heading found includes it. Kernel
                weights fall fast with a heading difference (a few degrees cost accuracy,
                a turn's tens lose the fix), so a navigator that knows its heading gives it.
            altitude_m: The camera's height above the ground when the image was taken
                (predicted or measured) [m]: the image is also magnified by altitude_m /
                the map's altitude (clipped to `ALTITUDE_SCALE_RANGE`), to the
                references' scale. None: taken at the map's altitude.
        """
        t0 = time.perf_counter_ns()
        half = self.config.window_half_m
        coarse = None
        if search_half_m is not None and search_half_m > half:
            coarse = self.refmap.window(station_m, search_half_m)
        window = self.refmap.window(station_m, half)
        return self._run(
            live_u8, window, t_ns, float(station_m), t0, coarse, yaw_offset_rad, altitude_m
        )

    def localize_window(
        self,
        live_u8: npt.ArrayLike,
        window: slice,
        t_ns: int = 0,
        station_m: float = math.nan,
    ) -> LocalizerFix:
        """Localize a live image against an explicit window of the map (a slice).

        Args:
            live_u8: The live image, uint8 (H, W).
            window: Reference indices to compare (step 1).
            t_ns: Frame time [ns].
            station_m: The station the window stands for, recorded as given [m].
        """
        return self._run(live_u8, window, t_ns, station_m, time.perf_counter_ns())

    def _search_nulls(self, refmap: ReferenceMap, far_m: float, q: float) -> dict[int, float]:
        """`search_nulls`: sizes a window times 4^j up to the whole map, never decreasing."""
        k, n = self._window_size(refmap), len(refmap)
        sizes = [k * 4**j for j in range(64) if k * 4 ** (j - 1) < n]
        nulls = null_by_search_size(
            refmap.codes(), refmap.null_positions, far_m, q, sizes, margin=self.config.null_margin
        )
        out, floor = {}, self.null_peak_weight
        for size in sorted(nulls):
            floor = max(floor, nulls[size]) if math.isfinite(nulls[size]) else floor
            out[size] = floor
        return out

    def search_null(self, references: int) -> float:
        """The peak a search of this many references must beat (`search_nulls`)."""
        for size, null in self.search_nulls.items():
            if references <= size:
                return null
        return self.null_peak_weight

    def _window_size(self, refmap: ReferenceMap) -> int:
        """References in a window of the map (its middle station's)."""
        st = refmap.grid.station_m
        w = refmap.window(float(st[len(st) // 2]), self.config.window_half_m)
        return max(1, w.stop - w.start)

    def _tangent(self, xy: FloatArray, fallback: float) -> float:
        if self.path is None or not np.all(np.isfinite(xy)):
            return fallback
        station, _ = self.path.project(xy)
        return float(self.path.tangent_yaw_at(station)[0])

    def _run(
        self,
        live_u8: npt.ArrayLike,
        window: slice,
        t_ns: int,
        station_m: float,
        t0: int,
        coarse: slice | None = None,
        yaw_offset_rad: float = 0.0,
        altitude_m: float | None = None,
    ) -> LocalizerFix:
        cfg = self.config
        live = np.asarray(live_u8)
        if live.dtype != np.uint8 or live.shape != self._hw:
            raise ValueError(f"live image must be uint8 {self._hw}, got {live.dtype} {live.shape}")
        offset = float(yaw_offset_rad) if math.isfinite(yaw_offset_rad) else 0.0
        scale = 1.0
        if altitude_m is not None and math.isfinite(altitude_m) and altitude_m > 0:
            scale = float(np.clip(altitude_m / self.refmap.altitude_m, *ALTITUDE_SCALE_RANGE))
        if offset != 0.0 or scale != 1.0:
            # turning the image CCW by the offset undoes a CCW yaw offset
            turn = np.array([math.degrees(offset)])
            live = rotate_images(live, turn, cfg.heading_border, scale)[0]
        if coarse is not None and coarse.stop <= coarse.start:
            window = coarse  # nothing to search: OFF_MAP below
            coarse = None
        start, stop, step = window.indices(len(self.refmap))
        if step != 1:
            raise ValueError(f"window must be a contiguous slice, got {window}")
        stop = max(start, stop)
        tm: dict[str, float] = dict.fromkeys(
            ("window", "rotate", "encode", "heading_encode", "codes", "kernel", "heading", "rest"),
            0.0,
        )
        t1 = time.perf_counter_ns()
        tm["window"] = _ms(t0, t1)
        base: dict[str, Any] = {
            "t_ns": int(t_ns),
            "window": (start, stop),
            "station_m": station_m,
            "timings_ms": tm,
            "yaw_offset_rad": offset,
            "scale": scale,
        }
        if stop == start:
            tm["total"] = _ms(t0, time.perf_counter_ns())
            return LocalizerFix(
                status=FixStatus.OFF_MAP,
                world_xy=nan_xy(),
                yaw_rad=math.nan,
                cov_xy_m2=nan_cov(),
                std_yaw_rad=math.nan,
                cov_along_cross_m2=nan_cov(),
                **base,
            )
        heading = cfg.heading
        rot_codes: npt.NDArray[np.float32] | None = None
        if heading and cfg.single_batch:
            ta = time.perf_counter_ns()
            normed = self.encoder.normalise(live[None])
            tb = time.perf_counter_ns()
            rotated = rotate_images(normed[0], self._angles_deg[self._nonzero], cfg.heading_border)
            batch = np.concatenate([normed, rotated])
            tc = time.perf_counter_ns()
            codes = self.encoder.encode_normalised(batch)
            td = time.perf_counter_ns()
            tm["rotate"], tm["encode"] = _ms(tb, tc), _ms(ta, tb) + _ms(tc, td)
            y = codes[0]
            rot_codes = np.empty((len(self._angles_deg), codes.shape[1]), np.float32)
            rot_codes[~self._nonzero] = y
            rot_codes[self._nonzero] = codes[1:]
        else:
            ta = time.perf_counter_ns()
            normed = self.encoder.normalise(live[None])
            y = self.encoder.encode_normalised(normed)[0]
            tm["encode"] = _ms(ta, time.perf_counter_ns())
        ta = time.perf_counter_ns()
        if coarse is not None:  # the best reference of the wide search centres the window
            c0, c1, _ = coarse.indices(len(self.refmap))
            wc = kernel_weights(self.refmap.codes(slice(c0, c1)), y)
            best = c0 + int(np.argmax(np.where(np.isfinite(wc), wc, -np.inf)))
            station_best = float(self.refmap.grid.station_m[best])
            start, stop, _ = self.refmap.window(station_best, cfg.window_half_m).indices(
                len(self.refmap)
            )
            base["window"] = (start, stop)
            base["search_window"] = (c0, c1)
        grid = self.refmap.grid

        def kernel(
            lo: int, hi: int, code: npt.NDArray[np.float32]
        ) -> tuple[npt.NDArray[np.float32], FloatArray, Any]:
            codes = self.refmap.codes(slice(lo, hi))
            wk = kernel_weights(codes, code)
            return (
                codes,
                wk,
                localize_weights(
                    wk, grid.world_xyyaw[lo:hi], cfg, ref_station_m=grid.station_m[lo:hi]
                ),
            )

        tb = time.perf_counter_ns()
        Y, w, kf = kernel(start, stop, y)
        if coarse is not None and self.path is not None and np.all(np.isfinite(kf.world_xy)):
            # Once more around the fix itself, as a prediction there would have it.
            station_fix = float(self.path.project(kf.world_xy)[0][0])
            s0, s1, _ = self.refmap.window(station_fix, cfg.window_half_m).indices(len(self.refmap))
            if (s0, s1) != (start, stop) and s1 > s0:
                start, stop = s0, s1
                base["window"] = (start, stop)
                Y, w, kf = kernel(start, stop, y)
        tc = time.perf_counter_ns()
        tm["codes"], tm["kernel"] = _ms(ta, tb), _ms(tb, tc)
        if coarse is not None and self.search_nulls and kf.status is FixStatus.OK:
            c0, c1 = base["search_window"]
            if not w[kf.best] > self.search_null(c1 - c0):  # the best of many, elsewhere
                kf = replace(kf, status=FixStatus.LOW_PEAK)

        hf: HeadingFix | None = None
        usable = kf.best >= 0 and kf.status is not FixStatus.DEGENERATE_COV
        if heading and usable:
            beta = float(grid.world_xyyaw[start + kf.best, 2])
            if rot_codes is None:
                ta = time.perf_counter_ns()
                angles = self._angles_deg[self._nonzero]
                rotated = rotate_images(normed[0], angles, cfg.heading_border)
                tb = time.perf_counter_ns()
                enc = self.encoder.encode_normalised(rotated)
                tc = time.perf_counter_ns()
                tm["rotate"], tm["heading_encode"] = _ms(ta, tb), _ms(tb, tc)
                rot_codes = np.empty((len(self._angles_deg), enc.shape[1]), np.float32)
                rot_codes[~self._nonzero] = y
                rot_codes[self._nonzero] = enc
            ta = time.perf_counter_ns()
            hf = heading_from_codes(
                rot_codes, self._angles_rad, Y[kf.best], beta + offset, cfg.heading_estimator
            )
            turned: int | None = None  # the rotation whose code the position stage took
            for _ in range(cfg.heading_passes - 1):
                if not math.isfinite(hf.theta_rad):
                    break
                k = int(np.argmin(np.abs(self._angles_rad - hf.theta_rad)))
                if k == turned or (turned is None and not self._nonzero[k]):
                    break
                turned = k
                Y2, w2, kf2 = kernel(start, stop, rot_codes[k])
                if kf2.best < 0 or kf2.status is FixStatus.DEGENERATE_COV:
                    break
                Y, w, kf = Y2, w2, kf2
                beta = float(grid.world_xyyaw[start + kf.best, 2])
                hf = heading_from_codes(
                    rot_codes, self._angles_rad, Y[kf.best], beta + offset, cfg.heading_estimator
                )
            tm["heading"] = _ms(ta, time.perf_counter_ns())
        self.last_weights = w

        ta = time.perf_counter_ns()
        tangent = self._tangent(kf.world_xy, kf.tangent_yaw_rad)
        if math.isfinite(tangent):
            R = path_axes_R_world(tangent)
            cov_ac = R @ kf.cov_xy_m2 @ R.T
        else:
            cov_ac = kf.cov_along_cross_m2
        finite = np.where(np.isfinite(w), w, -np.inf)
        k = min(cfg.top_k, len(w))
        top = np.argsort(-finite, kind="stable")[:k]
        fix_kw: dict[str, Any] = {}
        if hf is not None:
            fix_kw = {"heading_angles_rad": hf.angles_rad, "heading_weights": hf.weights}
        tm["rest"] = _ms(ta, time.perf_counter_ns())
        tm["total"] = _ms(t0, time.perf_counter_ns())
        fix = LocalizerFix(
            status=kf.status,
            world_xy=kf.world_xy,
            yaw_rad=hf.yaw_rad if hf is not None else math.nan,
            cov_xy_m2=kf.cov_xy_m2,
            std_yaw_rad=hf.std_yaw_rad if hf is not None else math.nan,
            cov_along_cross_m2=cov_ac,
            tangent_yaw_rad=tangent,
            best_index=start + kf.best if kf.best >= 0 else -1,
            top_index=start + top,
            top_weight=w[top],
            **base,
            **fix_kw,
        )
        logger.debug(
            "t=%d window %d:%d -> %s xy=%s yaw=%s (%.2f ms)",
            t_ns,
            start,
            stop,
            fix.status.value,
            fix.world_xy,
            fix.yaw_rad,
            tm["total"],
        )
        return fix
