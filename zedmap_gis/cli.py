"""The ``zedmap`` command line.

Each sub-command lives in its own module under :mod:`zedmap_gis.commands`
with ``register(subparsers)`` (adds its parser) and ``run(args, progress)``
(returns the exit status). User errors are one line on stderr and exit
status 2; unexpected failures exit 1 with the traceback under ``--verbose``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import pkgutil
import sys
from importlib.metadata import PackageNotFoundError, version

from .errors import ZedmapError
from .progress import Progress

# Commands listed first in the help; any other module in zedmap_gis/commands follows.
COMMAND_ORDER = ("run", "watch", "demo", "simulate", "evaluate", "calibrate", "plugins", "qgis_plugin")


def command_modules() -> list[str]:
    """Names of the sub-command modules, in help order."""
    from . import commands

    found = [m.name for m in pkgutil.iter_modules(commands.__path__) if not m.name.startswith("_")]
    return [c for c in COMMAND_ORDER if c in found] + sorted(set(found) - set(COMMAND_ORDER))

EPILOG = """\
examples:
  zedmap demo -o demo_out                   simulate a small flight and map it
  zedmap run flight/images -o out           map a folder of drone images
  zedmap run images -o out --depth stereo --width 1024 --gnss gnss.csv
  zedmap watch incoming/ -o live --idle-timeout 120
  zedmap simulate sim --frames 20 --strips 2 --seed 1
  zedmap evaluate out/dsm.tif --reference sim/truth/dsm.tif
  zedmap calibrate flight/images -o calib   camera.json for --camera next time
  zedmap plugins --json

Run 'zedmap COMMAND --help' for the options of a command.
"""


def package_version() -> str:
    try:
        return version("zedmap-gis")
    except PackageNotFoundError:  # running from a source tree
        return "0+unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zedmap",
        description=(
            "ZeD-MAP: metric, georeferenced DSM, true ortho and point cloud from a stream "
            "of overlapping drone images."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"zedmap {package_version()}")
    common = argparse.ArgumentParser(add_help=False)
    g = common.add_argument_group("output and logging")
    g.add_argument("-q", "--quiet", action="store_true", help="only errors")
    g.add_argument("-v", "--verbose", action="store_true", help="debug logging and tracebacks")
    g.add_argument(
        "--progress",
        choices=("bar", "json", "none"),
        default=None,
        help="progress display: bars (default on a terminal), JSON lines on stderr, or none",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in command_modules():
        module = importlib.import_module(f".commands.{name}", __package__)
        module.register(sub, common)
    return parser


def _configure_logging(verbose: bool, quiet: bool) -> None:
    level = logging.DEBUG if verbose else (logging.ERROR if quiet else logging.WARNING)
    logging.basicConfig(level=level, format="zedmap: %(levelname)s: %(message)s", stream=sys.stderr)
    logging.getLogger("zedmap_gis").setLevel(logging.DEBUG if verbose else logging.INFO if not quiet else logging.ERROR)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``zedmap`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    verbose = getattr(args, "verbose", False)
    quiet = getattr(args, "quiet", False)
    _configure_logging(verbose, quiet)
    mode = getattr(args, "progress", None) or ("bar" if sys.stderr.isatty() else "none")
    progress = Progress(mode, quiet=quiet)
    try:
        return int(args.func(args, progress) or 0)
    except ZedmapError as exc:
        print(f"zedmap: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("zedmap: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if verbose or os.environ.get("ZEDMAP_TRACEBACK"):
            raise
        print(
            f"zedmap: internal error: {type(exc).__name__}: {exc} (run with --verbose for details)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
