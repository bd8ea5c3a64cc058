"""The `geonav` command: the parser, built from one module per command, and `main`.

Each command module (`replay.cli.world`, `replay.cli.map`, ...) adds its subcommand with
``add_command(sub, common)``, parses its flags and calls one plain library function.
Building the parser imports no torch and none of the slow library modules.

Exit status: 0 success; 2 bad input (`geonav.errors.InputError`, a config file error,
an argparse error), one line ``geonav: error: ...`` naming the file and what was
expected; 1 any other known error (`geonav.errors.GeonavError`,
`factors.errors.FactorsError`), one line; anything else: the traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from geonav.errors import GeonavError, InputError
from replay.cli import demo, flight, import_log, localize, nav, render, replay, sim, study, world
from replay.cli import eval as eval_command
from replay.cli import map as map_command
from replay.cli.args import Parser, common_options

logger = logging.getLogger("geonav")

COMMANDS = (
    world,
    render,
    map_command,
    sim,
    import_log,
    flight,
    localize,
    nav,
    eval_command,
    replay,
    study,
    demo,
)
"""The command modules, in the order `geonav --help` lists them."""


def version() -> str:
    """The installed geonav's version (the package's own when not installed)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("geonav")
    except PackageNotFoundError:
        import geonav

        return geonav.__version__


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the `geonav` command."""
    common = common_options()
    p = Parser(
        prog="geonav",
        description="GPS-denied UAV navigation against a satellite orthophoto. "
        "X, Y are in the orthophoto's own CRS units; yaw in degrees, counter-clockwise "
        "from east. Commands that take --config FILE read their settings from a TOML "
        "table and write the resolved ones as config.toml beside their outputs.",
    )
    p.add_argument("--version", action="version", version=f"geonav {version()}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars or info logs")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    for command in COMMANDS:
        command.add_command(sub, common)
    return p


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    handler = logging.StreamHandler(sys.stderr)
    handler.set_name(_HANDLER)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    for name in ("geonav", "factors", "replay"):
        log = logging.getLogger(name)
        log.setLevel(level)
        for old in [h for h in log.handlers if h.get_name() == _HANDLER]:
            log.removeHandler(old)  # main() run again in one process (tests)
        log.addHandler(handler)


_HANDLER = "geonav-cli"


def _known(exc: BaseException) -> bool:
    """A GeonavError, or a FactorsError.

    FactorsError is looked up without importing factors: if it was never imported,
    nothing raised one.
    """
    if isinstance(exc, GeonavError):
        return True
    factors_errors = sys.modules.get("factors.errors")
    return factors_errors is not None and isinstance(exc, factors_errors.FactorsError)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `geonav` command; returns the exit status.

    Raises:
        SystemExit: From argparse, on bad arguments (status 2), --help or --version (0).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose, args.quiet)
    try:
        args.func(args)
    except InputError as exc:
        sys.stderr.write(f"geonav: error: {_one_line(exc)}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("geonav: interrupted\n")
        return 130
    except Exception as exc:
        if not _known(exc):
            raise
        sys.stderr.write(f"geonav: error: {_one_line(exc)}\n")
        return 1
    return 0


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
