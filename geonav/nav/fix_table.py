"""The fixes the navigator has given the graph, as a table that grows and forgets."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class GrowingFixes:
    """A fix table that grows one row at a time (amortised O(1)) and forgets old rows.

    It has the columns of `geonav.records.FixTable` (and the error-model columns the
    navigator adds) as arrays over the rows held. Rows keep their number for the whole
    flight: `drop_before` forgets rows no keyframe refers to any more, so that online
    memory stays bounded; row i is then at position i - `first_row`.
    """

    _COLUMNS = (
        "x_m",
        "y_m",
        "std_x_m",
        "std_y_m",
        "yaw_rad",
        "std_yaw_rad",
        "z_m",
        "std_z_m",
        "cov_xy_m2",
        "rho_prev",
        "rho_view_prev",
        "yaw_per_z_rad_per_m",
        "yaw_z_ref_m",
        "ref_yaw_rad",
        "ref_pitch_rad",
        "ref_roll_rad",
        "tilt_up_x",
        "tilt_up_y",
        "tilt_up_z",
        "std_tilt_rad",
    )

    def __init__(self, capacity: int = 1024) -> None:
        self._n = 0  # rows held
        self.first_row = 0
        """Number of the first row held."""
        self._t = np.zeros(capacity, np.int64)
        self._cols = {c: np.full(capacity, np.nan) for c in self._COLUMNS}

    def __len__(self) -> int:
        """Rows added so far, the forgotten ones included."""
        return self.first_row + self._n

    def __getattr__(self, name: str) -> Any:
        cols = self.__dict__.get("_cols")
        if cols is not None and name in cols:
            return _Rows(cols[name][: self._n], self.first_row)
        raise AttributeError(name)

    @property
    def t_ns(self) -> _Rows:
        """Fix times [ns]."""
        return _Rows(self._t[: self._n], self.first_row)

    def append(
        self,
        t_ns: int,
        world_xy: npt.ArrayLike,
        cov_xy_m2: npt.ArrayLike,
        yaw_rad: float = math.nan,
        std_yaw_rad: float = math.nan,
        z_m: float = math.nan,
        std_z_m: float = math.nan,
        rho_prev: float = math.nan,
        yaw_per_z_rad_per_m: float = math.nan,
        yaw_z_ref_m: float = math.nan,
        rho_view_prev: float = math.nan,
        ref_ypr_rad: tuple[float, float, float] | None = None,
        tilt_up_body: npt.ArrayLike | None = None,
        std_tilt_rad: float = math.nan,
    ) -> int:
        """Add a fix; returns its row.

        `rho_prev`: the correlation of its error with the previous used fix's, which the
        fuser then carries as a state (`factors.fix_error`); NaN: an independent fix.
        `rho_view_prev`: the same for the part of the error views from nearly the same
        pose share (`FuseConfig.fix_view_fraction`); NaN: none.
        `yaw_per_z_rad_per_m`, `yaw_z_ref_m`: the heading errs by k (z_ref - z) with the
        body's z (`factors.kernel_pose.heading_with_altitude`); NaN: it does not.
        `ref_ypr_rad`: the attitude a camera fixed to the body was levelled under
        (`factors.tilted_fix`); None: a gimballed camera's fix.
        `tilt_up_body`, `std_tilt_rad`: the world's up in the body frame as the image
        measured it, and its sigma per axis (`geonav.imaging.tilt`); None: not measured.
        """
        if self._n == len(self._t):
            cap = 2 * len(self._t)
            self._t = np.resize(self._t, cap)
            for c in self._COLUMNS:
                grown = np.full(cap, np.nan)
                grown[: self._n] = self._cols[c][: self._n]
                self._cols[c] = grown
        i = self._n
        row = self.first_row + i
        xy = np.asarray(world_xy, dtype=np.float64).reshape(2)
        cov = np.asarray(cov_xy_m2, dtype=np.float64).reshape(2, 2)
        self._t[i] = int(t_ns)
        values = {
            "x_m": xy[0],
            "y_m": xy[1],
            "std_x_m": math.sqrt(cov[0, 0]),
            "std_y_m": math.sqrt(cov[1, 1]),
            "yaw_rad": yaw_rad,
            "std_yaw_rad": std_yaw_rad,
            "cov_xy_m2": 0.5 * (cov[0, 1] + cov[1, 0]),
            "z_m": z_m,
            "std_z_m": std_z_m,
            "rho_prev": rho_prev,
            "rho_view_prev": rho_view_prev,
            "yaw_per_z_rad_per_m": yaw_per_z_rad_per_m,
            "yaw_z_ref_m": yaw_z_ref_m,
        }
        ypr = (math.nan,) * 3 if ref_ypr_rad is None else ref_ypr_rad
        values.update(ref_yaw_rad=ypr[0], ref_pitch_rad=ypr[1], ref_roll_rad=ypr[2])
        up = (math.nan,) * 3 if tilt_up_body is None else np.asarray(tilt_up_body).reshape(3)
        values.update(tilt_up_x=up[0], tilt_up_y=up[1], tilt_up_z=up[2], std_tilt_rad=std_tilt_rad)
        for c, v in values.items():
            self._cols[c][i] = v
        self._n += 1
        return row

    def cov_xy(self, row: int) -> FloatArray:
        """Covariance of fix `row`'s x, y (2, 2) [m^2]."""
        i = row - self.first_row
        c = float(self._cols["cov_xy_m2"][i])
        sx, sy = float(self._cols["std_x_m"][i]), float(self._cols["std_y_m"][i])
        return np.array([[sx * sx, c], [c, sy * sy]])

    def drop_before(self, row: int) -> None:
        """Forget the rows before `row` (no keyframe refers to them any more)."""
        k = min(max(0, row - self.first_row), self._n)
        if k == 0:
            return
        self._t[: self._n - k] = self._t[k : self._n]
        for c in self._COLUMNS:
            col = self._cols[c]
            col[: self._n - k] = col[k : self._n]
            col[self._n - k : self._n] = np.nan
        self._n -= k
        self.first_row += k


class _Rows:
    """A column of the rows held, indexed by row number (read-only)."""

    __slots__ = ("_first", "_values")

    def __init__(self, values: npt.NDArray[np.generic], first: int) -> None:
        self._values, self._first = values, first

    def __getitem__(self, row: Any) -> Any:
        at = np.asarray(row, dtype=np.int64) - self._first
        if np.any(at < 0):
            raise IndexError(f"fix row {row} was forgotten (rows from {self._first} held)")
        return self._values[at] if at.ndim else self._values[int(at)]

    def __len__(self) -> int:
        return self._first + len(self._values)

    def __array__(self, dtype: Any = None, copy: Any = None) -> npt.NDArray[Any]:
        """The rows held, as an array."""
        return np.asarray(self._values, dtype=dtype)
