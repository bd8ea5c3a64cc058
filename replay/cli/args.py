"""What every command module shares: the parser class, argument types and common options.

Argument types raise `argparse.ArgumentTypeError` with the bad text; argparse turns it
into a one-line ``geonav: error: argument --FLAG: ...`` and exit status 2.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from typing import NoReturn


class Parser(argparse.ArgumentParser):
    """argparse with a one-line ``geonav: error: ...`` and exit status 2."""

    def error(self, message: str) -> NoReturn:
        """Print the one-line message and exit with status 2."""
        self.exit(2, f"geonav: error: {message} (see {self.prog} --help)\n")


def common_options() -> Parser:
    """-v/-q, accepted after the command as well as before it.

    The commands' copies leave the top-level defaults alone (argparse.SUPPRESS) unless given.
    """
    common = Parser(add_help=False)
    common.add_argument(
        "-v", "--verbose", action="count", default=argparse.SUPPRESS, help="more log output"
    )
    common.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        default=argparse.SUPPRESS,
        help="no progress bars or info logs",
    )
    return common


def progress(args: argparse.Namespace) -> bool:
    """Show progress bars: on a terminal, without --quiet."""
    return not getattr(args, "quiet", False) and sys.stderr.isatty()


def preset_names() -> list[str]:
    """The autoencoder presets, `sorted(geonav.codes.config.PRESETS)` (no torch)."""
    from geonav.codes.config import PRESETS

    return sorted(PRESETS)


# -- argument types -----------------------------------------------------------------------------


def positive(name: str) -> Callable[[str], float]:
    """A finite number > 0; `name` says what it is in the message."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected a number for {name}, got {text!r}"
            ) from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"expected a positive {name}, got {text!r}")
        return value

    return parse


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def count(text: str) -> int:
    """A whole number >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def numbers(text: str, n_min: int, n_max: int, what: str) -> list[float]:
    """Comma-separated finite numbers, between `n_min` and `n_max` of them."""
    try:
        values = [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not n_min <= len(values) <= n_max or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return values


def angles(text: str) -> tuple[float, ...]:
    """Comma-separated angles in degrees (the heading search's rotations)."""
    return tuple(numbers(text, 1, 1000, "comma-separated degrees (DEG,...)"))


def at(text: str) -> tuple[float, float, float]:
    """X,Y,YAW_DEG: a position in the orthophoto's CRS units and a heading."""
    parts = text.split(",")
    try:
        x, y, yaw = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected X,Y,YAW_DEG (three numbers), got {text!r}"
        ) from None
    if not all(math.isfinite(v) for v in (x, y, yaw)):
        raise argparse.ArgumentTypeError(f"expected finite X,Y,YAW_DEG, got {text!r}")
    return x, y, yaw


def size(text: str) -> tuple[float, float]:
    """WIDTHxHEIGHT in metres."""
    try:
        w, h = (float(p) for p in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in metres, got {text!r}") from None
    if not (math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0):
        raise argparse.ArgumentTypeError(f"expected positive WIDTHxHEIGHT, got {text!r}")
    return w, h


def parse_wxh_px(text: str) -> tuple[int, int]:
    """WIDTHxHEIGHT in pixels (``320x160``): two whole numbers >= 1.

    Raises:
        ValueError: Anything else; the message quotes `text`.
    """
    parts = text.strip().lower().split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"expected WIDTHxHEIGHT in pixels (e.g. 320x160), got {text!r}") from None
    if w < 1 or h < 1:
        raise ValueError(f"expected a WIDTHxHEIGHT of at least 1x1 pixels, got {text!r}")
    return w, h


def image_size(text: str) -> str:
    """WIDTHxHEIGHT in pixels, returned as ``WxH`` (``320x160``)."""
    try:
        w, h = parse_wxh_px(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return f"{w}x{h}"


def field_of_view(text: str) -> float:
    """An angle of view in degrees, strictly between 0 and 180."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees, got {text!r}") from None
    if not (math.isfinite(value) and 0.0 < value < 180.0):
        raise argparse.ArgumentTypeError(f"expected degrees in (0, 180), got {text!r}")
    return value


def heading(text: str) -> float | None:
    """``tangent`` (None) or a constant heading in degrees."""
    if text == "tangent":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'tangent' or degrees, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected finite degrees, got {text!r}")
    return value


def add_gsd_option(group: argparse._ArgumentGroup) -> None:
    """``--gsd``: the pixel size of pair images without a world file (``--pairs``)."""
    group.add_argument(
        "--gsd",
        type=positive("pixel size in metres"),
        default=0.5,
        metavar="M",
        help="with --pairs: pixel size of images without a world file, m (default: "
        "%(default)s, LEVIR-CD's)",
    )
