"""The ``scout`` command line. Subcommands live in :mod:`runtime.commands`, one module each."""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional

from runtime import __version__, registry
from runtime.commands.common import plain


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scout",
        description="Scout: one-process mapping and rover runtime for small ARM boards.",
    )
    parser.add_argument("--version", action="version", version=f"scout {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in registry.command_modules():
        p = sub.add_parser(mod.NAME, help=plain(mod.HELP), description=plain(getattr(mod, "DESCRIPTION", mod.HELP)))
        p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS, help="debug logging")
        mod.register(p)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. `scout decode ... | head`
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
