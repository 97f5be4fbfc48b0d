"""The `mohe` command line. Each module in this package that defines
``register(subparsers)`` adds one subcommand; its handler returns the exit code."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    """The full parser, one subcommand per module of this package."""
    parser = argparse.ArgumentParser(
        prog="mohe", description="Monocular object height estimation (MOHE-Net) service."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{__name__}.{info.name}")
        register = getattr(module, "register", None)
        if callable(register):
            register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code."""
    if list(sys.argv[1:] if argv is None else argv)[:1] == ["serve"]:
        # Before the imports below (seconds on a small machine): a `kill -HUP` must not
        # end the service while it starts; the reload handler takes over once it runs.
        from app.core.hangup import hold_hangups

        hold_hangups()
    args = build_parser().parse_args(argv)
    code: int = args.func(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
