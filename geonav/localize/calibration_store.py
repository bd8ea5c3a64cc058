"""The localizer's covariance calibration as the map stores it, in its manifest.

`FixCalibration` holds the scales `geonav.localize.calibration` fits and the evidence for
them; `store_calibration` writes it under ``calibration`` of the map's manifest and
`stored_calibration` reads it back. A cross-date fix error model (fitted by
`geonav eval --pairs` on other places) lives beside it under ``calibration.cross_date``
(`store_cross_date_model`, `cross_date_model`: a `CrossDateModel`).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from geonav.errors import InputError
from geonav.evaluate import json_safe
from geonav.files import atomic_file
from geonav.imaging.lighting import CONDITIONS
from geonav.localize.cross_date_model import CrossDateModel
from geonav.refmap.store import MANIFEST, ReferenceMap

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FixCalibration:
    """Scales for the localizer's covariances, and the evidence for them."""

    cov_scale: float
    """Multiply the kernel's position covariance by this [-]."""
    yaw_var_scale: float
    """Multiply the heading variance by this [-] (NaN without heading)."""
    nees_raw: float
    """Mean NEES (2 dof) of the accepted fixes with the paper's covariance [-]."""
    accepted: int
    """Accepted fixes among the live views [-]."""
    gross: int
    """Accepted fixes left out for being more than `GROSS_ERROR_M` off
    (`geonav.localize.calibration_views`) [-]."""
    views: int
    """Live views rendered [-]."""
    rmse_m: float
    """Horizontal RMSE of the accepted fixes used [m]."""
    conditions: tuple[str, ...] = CONDITIONS
    derotated: bool = False
    """The views were turned by their predicted heading offset (as the navigator does)."""
    turn_scale_rad: float = math.nan
    """o of the fix covariance's growth with the de-rotation angle: the covariance is
    multiplied by 1 + (offset / o)^2 (inf: no growth; NaN: not measured) [rad]."""
    decorrelation_along_per_m: float = math.nan
    """a of the fix error correlation model (`geonav.localize.error_model`) [1/m]; NaN: not
    measured (a map calibrated before sequences were)."""
    decorrelation_cross_per_m: float = math.nan
    """c of the same model [1/m]."""
    coloured_fraction: float = math.nan
    """beta of the same model: the correlated part of the fix error variance [-]."""
    sequence_rho1: tuple[float, ...] = ()
    """Lag-one error correlation of each sequence set [-]."""
    sequence_kappa: tuple[float, ...] = ()
    """kappa of each sequence set (`geonav.localize.calibration.SEQUENCE_SETS`) [-]."""
    sequence_cross_step_m: tuple[float, ...] = ()
    """Mean sideways step of each sequence set [m]."""
    sequence_step_m: tuple[float, ...] = ()
    """Distance between consecutive views of each set along the path [m]."""
    sequence_views: int = 0
    """Sequence views rendered [-]."""
    altitude_spread_m: float = 0.0
    """The views were taken up to this far off the map's altitude and magnified back
    (`geonav.localize.calibration.ALTITUDE_SPREAD_M`) [m]."""
    heading_angles_deg: tuple[float, ...] = ()
    """The heading search the yaw scale was measured with (empty: not recorded) [deg]."""
    yaw_per_altitude_rad_per_m: float = math.nan
    """k: a fix's heading errs by k (z_ref - z) when its image was magnified as if from
    z_ref and taken from z (`geonav.localize.error_model.heading_scales`) [rad/m]; NaN: not
    measured."""
    yaw_var_scale_given_altitude: float = math.nan
    """The heading variance scale once k (z_ref - z) is taken out (what the navigator
    uses with the coupling) [-]."""
    view_fraction: float = math.nan
    """The part of the fix error variance beyond the coloured one that views from nearly
    the same pose share (`geonav.localize.error_model.fit_view_model`) [-]; NaN: not
    measured."""
    view_length_m: float = math.nan
    """Motion over which that part decorrelates, exp(-d / this) [m]."""
    view_pair_corr: tuple[float, ...] = ()
    """Error correlation of the view pairs at each of
    `geonav.localize.error_model.VIEW_PAIR_DISTANCES_M` [-]."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN -> None)."""
        d = asdict(self)
        d["conditions"] = list(self.conditions)
        d["heading_angles_deg"] = list(self.heading_angles_deg)
        d["view_pair_corr"] = list(self.view_pair_corr)
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()
        }


def store_calibration(root: Path | str, calibration: FixCalibration) -> Path:
    """Write the calibration into the map's manifest (atomically), keeping its cross-date scale."""
    path = Path(root) / MANIFEST
    manifest = json.loads(path.read_text())
    cross_date = (manifest.get("calibration") or {}).get("cross_date")
    manifest["calibration"] = calibration.to_dict()
    if cross_date is not None:
        manifest["calibration"]["cross_date"] = cross_date
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def stored_calibration(refmap: ReferenceMap) -> FixCalibration | None:
    """The map's calibration, or None when it has none (a cross-date scale alone is none)."""
    d = refmap.manifest.get("calibration")
    if not d or "cov_scale" not in d:
        return None
    nan = float("nan")

    def num(key: str) -> float:
        v = d.get(key)
        return nan if v is None else float(v)

    return FixCalibration(
        cov_scale=float(d["cov_scale"]),
        yaw_var_scale=nan if d.get("yaw_var_scale") is None else float(d["yaw_var_scale"]),
        nees_raw=nan if d.get("nees_raw") is None else float(d["nees_raw"]),
        accepted=int(d.get("accepted", 0)),
        gross=int(d.get("gross", 0)),
        views=int(d.get("views", 0)),
        rmse_m=nan if d.get("rmse_m") is None else float(d["rmse_m"]),
        conditions=tuple(d.get("conditions", CONDITIONS)),
        derotated=bool(d.get("derotated", False)),
        turn_scale_rad=num("turn_scale_rad"),
        decorrelation_along_per_m=num("decorrelation_along_per_m"),
        decorrelation_cross_per_m=num("decorrelation_cross_per_m"),
        coloured_fraction=num("coloured_fraction"),
        sequence_rho1=tuple(float(v) for v in d.get("sequence_rho1") or ()),
        sequence_kappa=tuple(float(v) for v in d.get("sequence_kappa") or ()),
        sequence_cross_step_m=tuple(float(v) for v in d.get("sequence_cross_step_m") or ()),
        sequence_step_m=tuple(float(v) for v in d.get("sequence_step_m") or ()),
        sequence_views=int(d.get("sequence_views", 0)),
        altitude_spread_m=float(d.get("altitude_spread_m") or 0.0),
        heading_angles_deg=tuple(float(v) for v in d.get("heading_angles_deg") or ()),
        yaw_per_altitude_rad_per_m=num("yaw_per_altitude_rad_per_m"),
        yaw_var_scale_given_altitude=num("yaw_var_scale_given_altitude"),
        view_fraction=num("view_fraction"),
        view_length_m=num("view_length_m"),
        view_pair_corr=tuple(float(v) for v in d.get("view_pair_corr") or ()),
    )


def store_cross_date_model(root: Path | str, model: CrossDateModel | None) -> Path:
    """Write a cross-date fix error model into the map's manifest (atomically).

    It goes under ``calibration.cross_date`` beside the same-date calibration, which it
    leaves as it is; `geonav nav --calibration cross-date` uses it.

    Args:
        root: The map folder.
        model: The model (`geonav.localize.cross_date_model`); None: none could be fitted
            (a NaN scale is stored, and `cross_date_model` refuses it).
    """
    path = Path(root) / MANIFEST
    manifest = json.loads(path.read_text())
    entry = model.to_dict() if model is not None else {"cov_scale": math.nan}
    manifest.setdefault("calibration", {})["cross_date"] = entry
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(json_safe(manifest), indent=2) + "\n")
    return path


def cross_date_model(root: Path | str) -> CrossDateModel:
    """The cross-date fix error model stored with a map (``calibration.cross_date``).

    A map stored with a scale alone (no beta, a) gives a model whose correlation is the
    map's same-date one.

    Raises:
        InputError: The map has none, or a bad one (`geonav eval --pairs` writes it).
    """
    path = Path(root) / MANIFEST
    try:
        d = json.loads(path.read_text())["calibration"]["cross_date"]
        scale = float(d["cov_scale"])
    except (OSError, ValueError, KeyError, TypeError):
        raise InputError(
            f"{path}: no cross-date calibration (calibration.cross_date.cov_scale); "
            "geonav eval --pairs stores one"
        ) from None
    if not (math.isfinite(scale) and scale > 0):
        raise InputError(f"{path}: calibration.cross_date.cov_scale must be positive, got {scale}")

    def num(key: str) -> float:
        v = d.get(key)
        try:
            return math.nan if v is None else float(v)
        except (TypeError, ValueError):
            raise InputError(f"{path}: calibration.cross_date.{key} must be a number") from None

    beta, rate = num("coloured_fraction"), num("decorrelation_per_m")
    if math.isfinite(beta) and not 0.0 < beta < 1.0:
        raise InputError(f"{path}: calibration.cross_date.coloured_fraction must be in (0, 1)")
    if math.isfinite(rate) and rate <= 0:
        raise InputError(f"{path}: calibration.cross_date.decorrelation_per_m must be > 0")
    margin, bias = num("null_margin"), num("bias_sigma_m")
    for key, v in (("null_margin", margin), ("bias_sigma_m", bias)):
        if math.isfinite(v) and v < 0:
            raise InputError(f"{path}: calibration.cross_date.{key} must be >= 0")
    places = tuple(str(p) for p in d.get("places") or ())
    return CrossDateModel(scale, beta, rate, places, margin, bias)
