"""The ``skyfix`` command line: a thin layer over the Python API.

Each subcommand is a module in this package that defines ``register(subparsers)``; the
module adds its parser and sets ``func`` (a callable taking the parsed ``argparse.Namespace``
and returning an exit code or None). Modules are discovered automatically, so adding a
stage's command means adding one file. Heavy imports belong inside ``func``, so that
``skyfix --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

from skyfix import __version__
from skyfix.errors import SkyfixError

log = logging.getLogger("skyfix")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="skyfix",
        description="3D positions and flight paths of aircraft from fish-eye cameras.",
    )
    parser.add_argument("--version", action="version", version=f"skyfix {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``skyfix`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except SkyfixError as exc:
        print(f"skyfix {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        # a path the user gave that cannot be read or written (missing, a folder where a file
        # was expected, no permission, disk full): the OS's own words, with the path
        where = exc.filename if exc.filename is not None else "(no path)"
        what = exc.strerror or exc.__class__.__name__
        if exc.filename2 is not None:
            where = f"{where} -> {exc.filename2}"
        print(f"skyfix {args.command}: error: {where}: {what}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
