"""A place on two dates, as image pairs: found, co-registered, given a frame and a path.

A pairs folder is laid out as LEVIR-CD is, ``DIR/A/NAME`` and ``DIR/B/NAME``, or as the
SZTAKI AirChange benchmark is, ``DIR/PLACE/im1.png`` (the older date) and ``im2.png``: the
same place on two dates (`find_pairs`). Each image is taken as a local metric frame (x east from
the left edge, y north from the bottom edge) at a given metres per pixel unless it has a
world file beside it (`local_ortho`, which also shifts the world file by a co-registration).
`coregister` finds where B's content lies against A's by phase correlation of the whole
images; `pair_path` lays the default path through the centre, north or east, whichever is
longer; `foreign_ortho` puts another place's image where this place's lies.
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


def find_pairs(root: Path | str, names: tuple[str, ...] | None = None) -> list[ImagePair]:
    """The image pairs of a folder (only those `names`, if given), in the order of their names.

    Two layouts: LEVIR-CD's, ``A/`` and ``B/`` holding images of the same names (A the
    reference date); SZTAKI's, one folder per place holding ``im1`` (the older date, taken
    as A) and ``im2`` (the newer, B), each with an image suffix. Other files are ignored.

    Raises:
        InputError: The folder is laid out neither way, a pair lacks its other date,
            there is no pair, or none of a name asked for.
    """
    root = Path(root)
    a_dir, b_dir = root / "A", root / "B"
    if a_dir.is_dir() and b_dir.is_dir():
        pairs = _levir_pairs(a_dir, b_dir)
    else:
        pairs = _sztaki_pairs(root) if root.is_dir() else []
    if not pairs:
        raise InputError(
            f"{root}: expected folders A/ and B/ with images of the same names, or folders "
            "PLACE/ each with im1.png and im2.png"
        )
    if names is None:
        return pairs
    missing = sorted(set(names) - {p.name for p in pairs})
    if missing:
        raise InputError(f"{root}: no pairs named {', '.join(missing)}")
    return [p for p in pairs if p.name in names]


def _levir_pairs(a_dir: Path, b_dir: Path) -> list[ImagePair]:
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


def _date_image(place: Path, stem: str) -> Path | None:
    found = [
        p
        for p in sorted(place.iterdir())
        if p.stem == stem and p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
    ]
    return found[0] if found else None


def _sztaki_pairs(root: Path) -> list[ImagePair]:
    pairs = []
    for place in sorted(p for p in root.iterdir() if p.is_dir()):
        a, b = _date_image(place, "im1"), _date_image(place, "im2")
        if a is None and b is None:
            continue
        if a is None or b is None:
            have = a if a is not None else b
            need = "im1.png" if a is None else "im2.png"
            raise InputError(f"{place / need}: missing ({have} has no image of the other date)")
        pairs.append(ImagePair(place.name, a, b))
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


def registered_orthos(
    pair: ImagePair, work: Path, gsd_m: float
) -> tuple[Path, Path, tuple[float, float], tuple[float, float, float]]:
    """A pair's A and its B co-registered onto it, copied into `work` beside world files.

    Returns (A's copy, B's co-registered copy, the images' size (width, height) [m], the
    shift of B onto A as `coregister` gives it).

    Raises:
        InputError: The two images differ in size.
    """
    img_a, img_b = read_gray(pair.a), read_gray(pair.b)
    if img_a.shape != img_b.shape:
        raise InputError(f"{pair.b}: {img_b.shape[::-1]} px, but {pair.a} is {img_a.shape[::-1]}")
    shift = coregister(img_a, img_b)
    a, size_m = local_ortho(pair.a, work / f"A{pair.a.suffix.lower()}", gsd_m)
    b, _ = local_ortho(pair.b, work / f"B{pair.b.suffix.lower()}", gsd_m, shift[:2])
    return a, b, size_m, shift


def foreign_ortho(src: Path, like: Path, dst: Path) -> Path:
    """Copy image `src` (another place's) to `dst`, beside the world file of image `like`.

    The copy then lies where `like` lies (a `local_ortho` copy with its world file), so a
    flight planned over `like` sees `src`'s ground instead.

    Raises:
        InputError: `src` is not a readable image of `like`'s size in pixels.
    """
    h, w = read_gray(like).shape
    hs, ws = read_gray(src).shape
    if (hs, ws) != (h, w):
        raise InputError(f"{src}: {ws} x {hs} px, expected {w} x {h} px as {like.name} is")
    world = [like.with_suffix(s) for s in (WORLD_FILE_SUFFIX.get(like.suffix.lower(), ""), ".wld")]
    world = [p for p in world if p.suffix and p.is_file()]
    if not world:
        raise InputError(f"{like}: expected a world file beside it")
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    shutil.copyfile(world[0], dst.with_suffix(WORLD_FILE_SUFFIX.get(dst.suffix.lower(), ".wld")))
    return dst


def pair_path(
    size_m: tuple[float, float],
    footprint_m: tuple[float, float],
    lateral_m: float = 5.0,
    source: Path | str | None = None,
) -> np.ndarray:
    """The default path: a straight line through the centre, as long as the footprint allows.

    North (along the image's height) unless east (along its width) gives a longer path; the
    views look along the path, so the footprint's height lies along it and its width, plus
    the grid's lateral extent on either side, across it.

    Args:
        size_m: The image's (width, height) [m].
        footprint_m: The camera's ground (width across, height along the heading) at the
            map's altitude [m] (`NadirCamera.footprint_m`).
        lateral_m: The reference grid's largest lateral offset on either side [m].
        source: The image file, named in the error.

    Returns:
        (2, 2) path ends, world x, y [m].

    Raises:
        InputError: The image is too small for a straight path either way.
    """
    w, h = size_m
    across, along = footprint_m
    best: np.ndarray | None = None
    for length_img, width_img, east in ((h, w, False), (w, h, True)):
        s0 = along / 2 + PATH_MARGIN_M
        s1 = length_img - along / 2 - PATH_MARGIN_M
        if s1 - s0 < 2 * PATH_MARGIN_M + 1.0 or width_img < across + 2 * lateral_m:
            continue
        if best is not None and s1 - s0 <= float(np.hypot(*(best[1] - best[0]))):
            continue
        c = width_img / 2
        best = np.array([[s0, c], [s1, c]]) if east else np.array([[c, s0], [c, s1]])
    if best is None:
        prefix = f"{source}: " if source is not None else ""
        raise InputError(
            f"{prefix}an image of {w:.0f} x {h:.0f} m is too small for a straight path under "
            f"a {across:.0f} x {along:.0f} m footprint with +-{lateral_m:g} m of lateral grid"
        )
    return best
