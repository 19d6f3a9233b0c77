"""The ``rtfit`` command line: a thin layer over the library.

Each sub-command lives in ``rtfit/commands/NAME.py`` with ``register(subparsers)``
that adds its parser and sets ``func(args) -> int``. Errors are one line and
exit status 1; heavy imports happen inside the commands.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from rtfit import __version__
from rtfit.errors import RtfitError

COMMANDS = ("check", "convert", "render", "fit", "compare", "bench", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rtfit",
        description="Render, check, compare and invert course-style .cfg ray-tracing scenes.",
    )
    parser.add_argument("--version", action="version", version=f"rtfit {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"rtfit.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"rtfit.commands.{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except RtfitError as exc:
        print(f"rtfit {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"rtfit {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
