"""A place on two dates, as image pairs: found, co-registered, given a frame and a path.

A pairs folder is laid out as LEVIR-CD is: ``DIR/A/NAME`` and ``DIR/B/NAME``, the same
place on two dates (`find_pairs`). Each image is taken as a local metric frame (x east from
the left edge, y north from the bottom edge) at a given metres per pixel unless it has a
world file beside it (`local_ortho`, which also shifts the world file by a co-registration).
`coregister` finds where B's content lies against A's by phase correlation of the whole
images; `pair_path` lays the default path north through the centre.
"""

from __future__ import annotations

import logging
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from geonav.errors import InputError

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


WORLD_FILE_SUFFIX = {".png": ".pgw", ".jpg": ".jgw", ".jpeg": ".jgw", ".bmp": ".bpw"}


PATH_MARGIN_M = 8.0
"""Path ends stay this far inside the footprint's reach: the +-4 m window plus the
simulator's 4 m station margin [m]."""


@dataclass(frozen=True)
class ImagePair:
    """One place on two dates."""

    name: str
    a: Path
    """The reference date (the map's orthophoto)."""
    b: Path
    """The other date (the live views)."""


def find_pairs(root: Path | str) -> list[ImagePair]:
    """The image pairs of a folder with ``A/`` and ``B/`` holding images of the same names.

    Raises:
        InputError: The folder is not laid out so, or has no pair.
    """
    root = Path(root)
    a_dir, b_dir = root / "A", root / "B"
    if not a_dir.is_dir() or not b_dir.is_dir():
        raise InputError(f"{root}: expected folders A/ and B/ with images of the same names")
    pairs = []
    for a in sorted(a_dir.iterdir()):
        if a.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        b = b_dir / a.name
        if not b.is_file():
            raise InputError(f"{b}: missing (A/{a.name} has no image of the other date)")
        pairs.append(ImagePair(a.stem, a, b))
    if not pairs:
        raise InputError(f"{a_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return pairs


def read_gray(path: Path) -> np.ndarray:
    """An image file as greyscale uint8 (H, W); `InputError` naming it when unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(f"{path}: not a readable image")
    return img


def coregister(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """Where image B's content lies against image A's: phase correlation of the whole images.

    Args:
        a: Image A, grayscale.
        b: Image B of the same size, grayscale.

    Returns:
        (dx, dy, response): what A shows at column c, row r, B shows at c + dx, r + dy
        [px]; the response is the correlation peak's height (1: a pure shift, near 0: no
        agreement) [-].

    Shape:
        a, b: (H, W).
    """
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(
            f"coregister needs two grayscale images of one size, got {a.shape}, {b.shape}"
        )
    window = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F)
    (dx, dy), response = cv2.phaseCorrelate(a.astype(np.float32), b.astype(np.float32), window)
    return float(dx), float(dy), float(response)


def local_ortho(
    src: Path, dst: Path, gsd_m: float, shift_px: tuple[float, float] = (0.0, 0.0)
) -> tuple[Path, tuple[float, float]]:
    """Copy an image beside a world file (its own, or `gsd_m` per pixel from the corner).

    With `shift_px` = (dx, dy) (`coregister`'s), the world file is moved so that the copy's
    pixel (c + dx, r + dy) lies where the original's pixel (c, r) lies.

    Returns the copy and the image's size in metres (width, height).
    """
    h, w = read_gray(src).shape
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    own = [src.with_suffix(s) for s in (WORLD_FILE_SUFFIX.get(src.suffix.lower(), ""), ".wld")]
    own = [p for p in own if p.suffix and p.is_file()]
    world = dst.with_suffix(WORLD_FILE_SUFFIX.get(src.suffix.lower(), ".wld"))
    if own:
        try:
            vals = [float(v) for v in own[0].read_text().split()]
        except ValueError:
            vals = []
        if len(vals) != 6:
            raise InputError(f"{own[0]}: expected a world file of six numbers")
    elif src.suffix.lower() in (".tif", ".tiff"):
        raise InputError(f"{src}: a TIFF pair image needs a world file beside it (.wld)")
    else:  # the world file names the centre of the top-left pixel
        vals = [gsd_m, 0.0, 0.0, -gsd_m, gsd_m / 2, h * gsd_m - gsd_m / 2]
    ax, dy_dc, bx, ey, cx, fy = vals  # x = ax c + bx r + cx, y = dy_dc c + ey r + fy
    sx, sy = shift_px
    cx, fy = cx - ax * sx - bx * sy, fy - dy_dc * sx - ey * sy
    world.write_text("".join(f"{v!r}\n" for v in (ax, dy_dc, bx, ey, cx, fy)))
    return dst, (w * math.hypot(ax, dy_dc), h * math.hypot(bx, ey))


def pair_path(size_m: tuple[float, float], footprint_m: tuple[float, float]) -> np.ndarray:
    """The default path: north through the centre, as long as the footprint allows.

    Args:
        size_m: The image's (width, height) [m].
        footprint_m: The camera's ground (width, height) at the map's altitude [m].

    Returns:
        (2, 2) path ends, world x, y [m].

    Raises:
        InputError: The image is too small for a path.
    """
    w, h = size_m
    y0, y1 = footprint_m[1] / 2 + PATH_MARGIN_M, h - footprint_m[1] / 2 - PATH_MARGIN_M
    if y1 - y0 < 2 * PATH_MARGIN_M + 1.0 or w < footprint_m[0] + 10.0:
        raise InputError(
            f"an image of {w:.0f} x {h:.0f} m is too small for a path under a "
            f"{footprint_m[0]:.0f} x {footprint_m[1]:.0f} m footprint"
        )
    return np.array([[w / 2, y0], [w / 2, y1]])
