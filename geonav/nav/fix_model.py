"""The fixes' error model: how the navigator turns a localizer fix into what the graph takes.

`FixModel` holds the map's calibration (`geonav.localize.calibration_store`) resolved
against the navigator's settings: the scales of a fix's position covariance and heading
variance, the correlation model of consecutive fixes' errors (the part carried as a
Gauss-Markov error state, `factors.fix_error`, its decorrelation with motion along and
across the path, the view part shared by views from nearly the same pose), the growth of
the covariance with the de-rotation angle, and the coupling of the heading to the altitude.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from geonav.localize.calibration_store import FixCalibration
from geonav.localize.cross_date_model import CROSS_DATE_RHO_MAX, CrossDateModel
from geonav.localize.error_model import fix_kappa, turn_factor
from geonav.localize.fixes import LocalizerFix
from geonav.nav.navigator_config import NavigatorConfig

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

FIX_COLOURED_FRACTION = 0.9
"""Correlated part of the fix error for maps calibrated without sequences [-]."""
FIX_VIEW_LENGTH_M = 0.1
"""Motion over which the view part of a fix's error decorrelates, for maps calibrated
without view pairs [m]."""
FIX_CORRELATION_M = 0.3
"""Fix error correlation length for maps calibrated without sequences [m] (the lag-one
correlation of fix errors half a metre apart is 0.1-0.4 on the demo and turku flights)."""
Scaled = tuple[FloatArray, float, float, float, float]
"""A fix as the graph takes it: xy cov, yaw, yaw sigma, rho_prev, rho_view."""


@dataclass(frozen=True, slots=True)
class FixModel:
    """The fixes' error model of one run (see the module docstring)."""

    config: NavigatorConfig
    """The navigator's settings (floors and caps)."""
    cov_scale: float
    """Scale of a fix's position covariance [-]."""
    yaw_var_scale: float
    """Scale of a fix's heading variance [-]."""
    yaw_per_z_rad_per_m: float
    """The heading's error per metre of altitude error [rad/m]; NaN: not coupled."""
    decorrelation_per_m: tuple[float, float]
    """(a, c): consecutive errors correlate as exp(-(a |along| + c |across|)) [1/m]."""
    coloured_fraction: float
    """The correlated part of a fix's error variance [-]."""
    turn_scale_rad: float
    """The de-rotation angle over which the position covariance doubles [rad]; NaN: none."""
    view_fraction: float
    """The part of the error variance views from nearly the same pose share [-]."""
    view_length_m: float
    """Motion over which that part decorrelates [m]."""

    @classmethod
    def resolve(
        cls,
        cfg: NavigatorConfig,
        cal: FixCalibration | None,
        angles: tuple[float, ...],
        root: str = "",
    ) -> FixModel:
        """The model from the map's calibration (None: none), unless the settings give it.

        Args:
            cfg: The navigator's settings (its None fields defer to the calibration).
            cal: The map's calibration, or None.
            angles: The heading search of this run [deg] (warned about when the
                calibration used another).
            root: The map folder, for the warning.
        """
        cov_scale = cfg.cov_scale or (cal.cov_scale if cal is not None else 1.0)
        yaw_cal = cal.yaw_var_scale if cal is not None else math.nan
        if cal is not None and cal.heading_angles_deg and cal.heading_angles_deg != angles:
            logger.warning(
                "%s: the heading variance scale was calibrated with the heading search %s "
                "deg, this run searches %s deg: its yaw covariance may be off",
                root,
                ",".join(f"{a:g}" for a in cal.heading_angles_deg),
                ",".join(f"{a:g}" for a in angles),
            )
        yaw_per_z = math.nan
        if cfg.heading_altitude_coupling and cal is not None:
            k, given = cal.yaw_per_altitude_rad_per_m, cal.yaw_var_scale_given_altitude
            if math.isfinite(k) and math.isfinite(given):
                yaw_per_z, yaw_cal = k, given
        yaw_var_scale = cfg.yaw_var_scale or (yaw_cal if math.isfinite(yaw_cal) else 1.0)
        model = (math.nan, math.nan, math.nan)
        if cal is not None:
            model = (
                cal.decorrelation_along_per_m,
                cal.decorrelation_cross_per_m,
                cal.coloured_fraction,
            )
        if not all(math.isfinite(r) for r in model):  # calibrated before sequences were
            model = (1.0 / FIX_CORRELATION_M, 1.0 / FIX_CORRELATION_M, FIX_COLOURED_FRACTION)
        decorrelation = cfg.fix_decorrelation_per_m or model[:2]
        coloured = cfg.fix_coloured_fraction or model[2]
        turn_scale = cal.turn_scale_rad if cal is not None else math.nan
        view_cal = (cal.view_fraction, cal.view_length_m) if cal is not None else (0.0, math.nan)
        view_fraction = (
            cfg.fix_view_fraction
            if cfg.fix_view_fraction is not None
            else (view_cal[0] if math.isfinite(view_cal[0]) else 0.0)
        )
        view_length = cfg.fix_view_length_m or (
            view_cal[1] if math.isfinite(view_cal[1]) and view_cal[1] > 0 else FIX_VIEW_LENGTH_M
        )
        return cls(
            config=cfg,
            cov_scale=cov_scale,
            yaw_var_scale=yaw_var_scale,
            yaw_per_z_rad_per_m=yaw_per_z,
            decorrelation_per_m=(float(decorrelation[0]), float(decorrelation[1])),
            coloured_fraction=coloured,
            turn_scale_rad=turn_scale,
            view_fraction=view_fraction,
            view_length_m=view_length,
        )

    def kappa(self, x: float | None) -> float:
        """`fix_kappa`, capped at `fix_inflation_max`; 1 for an unknown x."""
        if x is None:
            return 1.0
        return min(self.config.fix_inflation_max, fix_kappa(x, self.coloured_fraction))

    def scaled(
        self, fix: LocalizerFix, x: float | None = None, moved_m: float | None = None
    ) -> Scaled | None:
        """The fix as the graph takes it (xy cov, yaw, yaw sigma, rho_prev, rho_view) or None.

        None when it cannot be used. `x` is its decorrelation from the previous used fix
        (`_decorrelation`), `moved_m` the predicted distance from it (None: unknown). The
        view part of the error is chained with rho_view = exp(-moved / `view_length_m`)
        (0 when unknown; NaN without the view model). The position covariance grows with
        the de-rotation angle (`geonav.localize.error_model.turn_factor`). The position's
        correlation is carried as an error state (rho_prev = min(exp(-x), `fix_rho_max`), 0
        when unknown); the heading's variance is multiplied by the sum of the correlations
        with its predecessors (`_kappa`).
        """
        cfg = self.config
        kappa = self.kappa(x)
        rho = 0.0 if x is None else min(cfg.fix_rho_max, math.exp(-x))
        turn = turn_factor(float(fix.yaw_offset_rad), self.turn_scale_rad)
        cov = turn * self.cov_scale * np.asarray(fix.cov_xy_m2, dtype=np.float64)
        cov = 0.5 * (cov + cov.T)
        w, v = np.linalg.eigh(cov)
        if not np.all(np.isfinite(w)):
            return None
        cov = (v * np.maximum(w, cfg.min_std_m**2)) @ v.T
        yaw, std_yaw = float(fix.yaw_rad), float(fix.std_yaw_rad)
        if math.isfinite(yaw) and math.isfinite(std_yaw):
            std_yaw = max(
                cfg.min_std_yaw_rad,
                std_yaw * math.sqrt(kappa * self.yaw_var_scale),
            )
        else:
            yaw, std_yaw = math.nan, math.nan
        rho_view = math.nan
        if self.view_fraction > 0:
            rho_view = 0.0
            if moved_m is not None:
                rho_view = min(cfg.fix_view_rho_max, math.exp(-moved_m / self.view_length_m))
        return cov, yaw, std_yaw, rho, rho_view


def cross_date_settings(cfg: NavigatorConfig, model: CrossDateModel) -> NavigatorConfig:
    """The navigator's settings with a cross-date fix error model in place of the map's.

    Its covariance scale; its null margin and map bias where they were fitted; where they
    were, its coloured fraction and decorrelation (c = a: the flights it was fitted on are
    straight), no view state, and the error state's correlation allowed up to
    `CROSS_DATE_RHO_MAX`.
    """
    cfg = replace(cfg, cov_scale=model.cov_scale)
    if math.isfinite(model.null_margin):
        cfg = replace(cfg, localizer=replace(cfg.localizer, null_margin=model.null_margin))
    if math.isfinite(model.bias_sigma_m):
        cfg = replace(cfg, map_bias_sigma_m=model.bias_sigma_m)
    if not model.correlated:
        return cfg
    a = model.decorrelation_per_m
    return replace(
        cfg,
        fix_coloured_fraction=model.coloured_fraction,
        fix_decorrelation_per_m=(a, a),
        fix_view_fraction=0.0,
        fix_rho_max=max(cfg.fix_rho_max, CROSS_DATE_RHO_MAX),
    )
