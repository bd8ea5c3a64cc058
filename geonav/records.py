"""Measurement records that cross module boundaries.

The navigator consumes these; `replay` reads flight logs into them. Times are
integer nanoseconds on the log's one clock; vectors are in the body frame
(FLU) unless the name says otherwise.
"""

from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from geonav.errors import InputError

logger = logging.getLogger(__name__)

I64Array = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


def _check_rows(name: str, arr: npt.NDArray[np.generic], n: int, cols: int) -> None:
    if arr.shape != (n, cols):
        raise ValueError(f"{name} must have shape ({n}, {cols}), got {arr.shape}")


@dataclass(frozen=True, slots=True)
class ImuBlock:
    """A run of IMU samples, body frame.

    Shape:
        t_ns: (N,) int64, strictly increasing. gyro_radps, accel_mps2: (N, 3).
    """

    t_ns: I64Array
    """Sample times [ns]."""
    gyro_radps: FloatArray
    """Angular rate [rad/s]."""
    accel_mps2: FloatArray
    """Specific force [m/s^2] (reads +g upwards at rest)."""

    def __post_init__(self) -> None:
        n = len(self.t_ns)
        _check_rows("gyro_radps", self.gyro_radps, n, 3)
        _check_rows("accel_mps2", self.accel_mps2, n, 3)

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One camera image; `image_gray_u8` is None when the frame is marked bad."""

    t_ns: int
    """Exposure time [ns]."""
    image_gray_u8: npt.NDArray[np.uint8] | None
    """Greyscale image (H, W), or None for a bad frame."""
    bad_reason: str = ""
    """Why the frame is bad (empty when it is good)."""
    frame_index: int = -1
    """Index of the frame in its camera stream; -1: the consumer counts arrivals."""

    @property
    def ok(self) -> bool:
        """True when the frame has an image."""
        return self.image_gray_u8 is not None


@dataclass(frozen=True, slots=True)
class AltitudeBlock:
    """Barometric or altimeter altitude samples.

    Shape:
        t_ns, altitude_m: (N,).
    """

    t_ns: I64Array
    """Sample times [ns]."""
    altitude_m: FloatArray
    """Altitude of the body above the map's ground plane (world z) [m]."""

    def __post_init__(self) -> None:
        if self.altitude_m.shape != self.t_ns.shape:
            raise ValueError(f"altitude_m shape {self.altitude_m.shape} != t_ns {self.t_ns.shape}")


@dataclass(frozen=True, slots=True)
class GnssBlock:
    """A GNSS reference track (gnss0): never a navigation input.

    Shape:
        t_ns: (N,). lat_lon_alt, world_xyz: (N, 3). std_h_v_m: (N, 2).
    """

    t_ns: I64Array
    """Times [ns]."""
    lat_lon_alt: FloatArray
    """WGS84 latitude, longitude [deg] and altitude [m]."""
    world_xyz: FloatArray
    """Position in the flight's world frame [m]."""
    std_h_v_m: FloatArray
    """Horizontal and vertical standard deviations [m]."""


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """True states (EuRoC's state_groundtruth_estimate0).

    Shape:
        t_ns: (N,). world_t_body, velocity_world_mps, bias_gyro_radps, bias_accel_mps2:
        (N, 3). world_quat_wxyz_body: (N, 4), Hamilton, w first.
    """

    t_ns: I64Array
    """Times [ns]."""
    world_t_body: FloatArray
    """Body position in the world frame [m]."""
    world_quat_wxyz_body: FloatArray
    """Body orientation in the world frame (world_R_body), w first."""
    velocity_world_mps: FloatArray
    """Body velocity in the world frame [m/s]."""
    bias_gyro_radps: FloatArray
    """Gyroscope bias [rad/s]."""
    bias_accel_mps2: FloatArray
    """Accelerometer bias [m/s^2]."""

    def __post_init__(self) -> None:
        n = len(self.t_ns)
        _check_rows("world_t_body", self.world_t_body, n, 3)
        _check_rows("world_quat_wxyz_body", self.world_quat_wxyz_body, n, 4)
        _check_rows("velocity_world_mps", self.velocity_world_mps, n, 3)
        _check_rows("bias_gyro_radps", self.bias_gyro_radps, n, 3)
        _check_rows("bias_accel_mps2", self.bias_accel_mps2, n, 3)

    def __len__(self) -> int:
        return len(self.t_ns)


FIX_COLUMNS = ("t_ns", "x_m", "y_m", "std_x_m", "std_y_m")
"""Columns every fixes CSV has."""
FIX_OPTIONAL_COLUMNS = ("yaw_rad", "std_yaw_rad", "z_m", "std_z_m", "cov_xy_m2")
"""Columns a fixes CSV may have; an empty cell means "not given" for that row."""


@dataclass(frozen=True, slots=True)
class FixTable:
    """Position fixes from any source, in the world frame of a flight (ENU).

    Optional values are NaN in rows that lack them (yaw and its sigma, z and its sigma);
    `cov_xy_m2` is 0 where not given.

    Shape:
        every field: (N,); t_ns int64 strictly increasing, the rest float64.
    """

    t_ns: I64Array
    """Fix times on the flight's clock [ns]."""
    x_m: FloatArray
    """World x, east [m]."""
    y_m: FloatArray
    """World y, north [m]."""
    std_x_m: FloatArray
    """Standard deviation of x [m]."""
    std_y_m: FloatArray
    """Standard deviation of y [m]."""
    yaw_rad: FloatArray
    """Body yaw, CCW from east [rad]; NaN: none."""
    std_yaw_rad: FloatArray
    """Standard deviation of yaw [rad]; NaN where yaw is NaN."""
    z_m: FloatArray
    """World z, up [m]; NaN: none."""
    std_z_m: FloatArray
    """Standard deviation of z [m]; NaN where z is NaN."""
    cov_xy_m2: FloatArray
    """Covariance of x and y [m^2]."""

    def __post_init__(self) -> None:
        n = len(self.t_ns)
        for name in ("x_m", "y_m", "std_x_m", "std_y_m", "yaw_rad", "std_yaw_rad", "z_m"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {getattr(self, name).shape}")
        for name in ("std_z_m", "cov_xy_m2"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {getattr(self, name).shape}")
        if n and np.any(np.diff(self.t_ns) <= 0):
            raise ValueError("fix t_ns must increase strictly")
        required = (self.x_m, self.y_m, self.std_x_m, self.std_y_m, self.cov_xy_m2)
        if not all(np.all(np.isfinite(a)) for a in required):
            raise ValueError("fix x, y, their sigmas and cov_xy must be finite")
        if np.any(self.std_x_m <= 0) or np.any(self.std_y_m <= 0):
            raise ValueError("fix std_x_m and std_y_m must be > 0")
        if np.any(self.cov_xy_m2**2 >= (self.std_x_m * self.std_y_m) ** 2):
            raise ValueError("fix cov_xy_m2 must be smaller than std_x_m * std_y_m")
        for value, sigma in ((self.yaw_rad, self.std_yaw_rad), (self.z_m, self.std_z_m)):
            given = np.isfinite(value)
            if np.any(given & ~(np.isfinite(sigma) & (sigma > 0))):
                raise ValueError("a fix with yaw (or z) needs a finite sigma > 0 for it")

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def from_xy(
        cls,
        t_ns: npt.ArrayLike,
        world_xy: npt.ArrayLike,
        std_xy_m: npt.ArrayLike,
        yaw_rad: npt.ArrayLike | None = None,
        std_yaw_rad: npt.ArrayLike | float | None = None,
        z_m: npt.ArrayLike | None = None,
        std_z_m: npt.ArrayLike | float | None = None,
    ) -> FixTable:
        """Build from arrays: world_xy (N, 2) [m], std_xy_m (N, 2) or scalar [m], others (N,)."""
        t = np.asarray(t_ns, dtype=np.int64).ravel()
        n = len(t)
        xy = np.asarray(world_xy, dtype=np.float64).reshape(n, 2)
        std = np.broadcast_to(np.asarray(std_xy_m, dtype=np.float64), (n, 2)).copy()
        nan = np.full(n, np.nan)

        def col(v: npt.ArrayLike | float | None) -> FloatArray:
            return nan.copy() if v is None else np.broadcast_to(np.asarray(v, float), (n,)).copy()

        return cls(
            t,
            xy[:, 0].copy(),
            xy[:, 1].copy(),
            std[:, 0],
            std[:, 1],
            col(yaw_rad),
            col(std_yaw_rad),
            col(z_m),
            col(std_z_m),
            np.zeros(n),
        )

    def cov_xy(self, i: int) -> FloatArray:
        """Covariance of fix i's x, y (2, 2) [m^2]."""
        c = float(self.cov_xy_m2[i])
        return np.array([[self.std_x_m[i] ** 2, c], [c, self.std_y_m[i] ** 2]])


def read_fixes_csv(path: Path | str) -> FixTable:
    """Read a fixes CSV: t_ns,x_m,y_m,std_x_m,std_y_m [,yaw_rad,std_yaw_rad,z_m,std_z_m,cov_xy_m2].

    A header row naming the columns comes first (any order; unknown columns are
    ignored); empty optional cells mean "not given" for that row. Rows must be in
    increasing time.

    Raises:
        InputError: A missing file, a missing column, a value that is not a number, or
            values a fix cannot have; one line naming the file (and row).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(
            f"{path}: no such fixes file (expected a CSV with {','.join(FIX_COLUMNS)})"
        )
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise InputError(f"{path}: empty; expected a header {','.join(FIX_COLUMNS)}")
        names = [h.strip().lstrip("#").strip() for h in header]
        missing = [c for c in FIX_COLUMNS if c not in names]
        if missing:
            raise InputError(
                f"{path}: expected columns {','.join(FIX_COLUMNS)} (optionally "
                f"{','.join(FIX_OPTIONAL_COLUMNS)}); missing {','.join(missing)}"
            )
        unknown = [c for c in names if c not in FIX_COLUMNS + FIX_OPTIONAL_COLUMNS]
        if unknown:
            logger.debug("%s: ignoring columns %s", path, unknown)
        index = {c: names.index(c) for c in FIX_COLUMNS + FIX_OPTIONAL_COLUMNS if c in names}
        t: list[int] = []
        cols: dict[str, list[float]] = {c: [] for c in FIX_COLUMNS[1:] + FIX_OPTIONAL_COLUMNS}
        for row_no, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(names):
                raise InputError(
                    f"{path}:{row_no}: expected {len(names)} columns as the header says, "
                    f"got {len(row)}"
                )
            cell = {c: row[i].strip() for c, i in index.items()}
            try:
                t.append(int(cell["t_ns"]))
            except ValueError:
                raise InputError(
                    f"{path}:{row_no}: expected an integer t_ns in nanoseconds, got "
                    f"{cell['t_ns']!r}"
                ) from None
            for c in cols:
                text = cell.get(c, "")
                if not text:
                    if c in FIX_COLUMNS:
                        raise InputError(f"{path}:{row_no}: {c} is empty")
                    cols[c].append(0.0 if c == "cov_xy_m2" else math.nan)
                    continue
                try:
                    v = float(text)
                except ValueError:
                    raise InputError(
                        f"{path}:{row_no}: expected a number for {c}, got {text!r}"
                    ) from None
                if not math.isfinite(v):
                    raise InputError(f"{path}:{row_no}: {c} must be finite, got {text!r}")
                cols[c].append(v)
            if len(t) > 1 and t[-1] <= t[-2]:
                raise InputError(
                    f"{path}:{row_no}: t_ns {t[-1]} is not after the previous row's {t[-2]}"
                )
    if not t:
        raise InputError(f"{path}: no fixes (expected rows after the header)")
    arr = {c: np.asarray(v, dtype=np.float64) for c, v in cols.items()}
    try:
        return FixTable(np.asarray(t, dtype=np.int64), **arr)
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None


# -- fused estimates (geonav.nav.fuser) ----------------------------------------------------


@dataclass(frozen=True, slots=True)
class Alignment:
    """The initial state found at start-up (at the first keyframe)."""

    t_ns: int
    """Time of the first keyframe [ns]."""
    aligned_t_ns: int
    """Time of the fix at which the heading was found [ns]."""
    world_R_body: FloatArray
    """Initial attitude (3, 3)."""
    world_t_body: FloatArray
    """Initial position (3,) [m]."""
    velocity_world_mps: FloatArray
    """Initial velocity (3,) [m/s]."""
    yaw_sigma: float
    """Sigma of the initial yaw prior [rad] (loose unless the heading is the track's)."""
    velocity_sigma_mps: float
    """Sigma of the initial velocity prior [m/s]."""
    method: str
    """"fix_yaw", "imu_motion", "track" or "given"."""
    static: bool
    """Whether the start looked static."""
    gyro_bias_radps: FloatArray
    """Initial gyro bias estimate (3,) [rad/s] (the static mean, else zero)."""
    position_sigma_m: float = math.nan
    """Sigma of the initial x, y prior [m]; NaN: the start-up settings' own."""
    consistent: bool = True
    """Whether the start-up solution's cost passed its chi-square test."""
    tries: int = 1
    """Start-up solves until it was taken."""


@dataclass(frozen=True, slots=True)
class SolverRecovery:
    """What the graph did about one GTSAM failure (`geonav.nav.solver_restart`)."""

    t_ns: int
    """Time of the keyframe being solved [ns] (-1: the offline smoothing)."""
    keyframe: int
    """Its index (-1: the offline smoothing)."""
    key: str
    """The variable GTSAM named (``x45``), or ""."""
    cause: str
    """GTSAM's message (its first line)."""
    action: str
    """``prior on x45`` and ``QR`` (the back end's own, `factors.recovery`),
    ``restarted from x44`` (a new smoother from the last solved keyframe), ``... without
    its fix``, ``online states kept`` (offline smoothing failed)."""

    def to_json(self) -> dict[str, object]:
        """A JSON-ready dict."""
        return {
            "t_ns": self.t_ns,
            "keyframe": self.keyframe,
            "key": self.key,
            "cause": self.cause,
            "action": self.action,
        }


@dataclass(frozen=True, slots=True)
class FusionResult:
    """Fused states at every keyframe.

    Shape:
        K keyframes: t_ns (K,), world_T_body (K, 4, 4), velocity_world_mps,
        bias_accel_mps2, bias_gyro_radps (K, 3), cov_enu_m2 (K, 3, 3), yaw_sigma_rad,
        fix_index, fix_accepted, gate_d2, step_ms (K,).
    """

    t_ns: I64Array
    """Keyframe times [ns]."""
    world_T_body: FloatArray
    """Body poses in the world (ENU), 4x4 homogeneous."""
    velocity_world_mps: FloatArray
    """Velocities in the world frame [m/s]."""
    bias_accel_mps2: FloatArray
    """Accelerometer bias estimates [m/s^2]."""
    bias_gyro_radps: FloatArray
    """Gyroscope bias estimates [rad/s]."""
    cov_enu_m2: FloatArray
    """Position covariance in world ENU [m^2]."""
    yaw_sigma_rad: FloatArray
    """Standard deviation of yaw [rad]."""
    fix_index: I64Array
    """Row of the fix table at this keyframe, -1 for an IMU-only keyframe."""
    fix_accepted: npt.NDArray[np.bool_]
    """The fix became a factor (False: rejected by the gate, or no fix)."""
    gate_d2: FloatArray
    """Squared Mahalanobis distance of the fix to the prediction (NaN: not gated)."""
    step_ms: FloatArray
    """Wall time of the online step of this keyframe [ms]."""
    mode: str
    """"online" or "offline"."""
    alignment: Alignment
    """How the run started."""
    recoveries: tuple[SolverRecovery, ...] = ()
    """What was done about GTSAM failures, in order."""
    dropped_fixes: int = 0
    """Fixes outside the IMU's time span, not used."""
    smoothing_s: float = 0.0
    """Wall time of the offline smoothing [s] (0 online)."""

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def world_t_body(self) -> FloatArray:
        """Positions (K, 3) [m]."""
        out: FloatArray = self.world_T_body[:, :3, 3]
        return out

    @property
    def yaw(self) -> FloatArray:
        """Yaw of body x, CCW from east (K,) [rad]."""
        r = self.world_T_body
        out: FloatArray = np.arctan2(r[:, 1, 0], r[:, 0, 0])
        return out

    @property
    def world_quat_wxyz_body(self) -> FloatArray:
        """Orientations as unit quaternions (K, 4), w first."""
        return quat_wxyz_from_rotation(self.world_T_body[:, :3, :3])


def quat_wxyz_from_rotation(rotation: npt.ArrayLike) -> FloatArray:
    """Unit quaternions (N, 4), w first and >= 0, from rotation matrices (N, 3, 3)."""
    m = np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)
    tr = np.stack(
        [
            1 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2],
            1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
            1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
            1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2],
        ],
        axis=1,
    )
    q = np.sqrt(np.maximum(tr, 0.0)) / 2
    q[:, 1] = np.copysign(q[:, 1], m[:, 2, 1] - m[:, 1, 2])
    q[:, 2] = np.copysign(q[:, 2], m[:, 0, 2] - m[:, 2, 0])
    q[:, 3] = np.copysign(q[:, 3], m[:, 1, 0] - m[:, 0, 1])
    out: FloatArray = q / np.linalg.norm(q, axis=1, keepdims=True)
    return out
