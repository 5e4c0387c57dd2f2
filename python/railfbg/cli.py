"""The ``railfbg`` command.

Each part of the project contributes its subcommands from a ``commands`` module with a single
``register(subparsers)`` function; those modules import their heavy dependencies inside the
handlers, so ``railfbg --help`` stays fast and works even where an optional part is broken.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from railfbg import __version__

# Modules that add subcommands, in the order they appear in --help.
COMMAND_MODULES: tuple[str, ...] = (
    "railfbg.ingest.commands",
    "railfbg.alerts.commands",
    "railfbg.alerts.keys",
    "railfbg.sim.commands",
    "railfbg.dashboard.commands",
    "railfbg.vehicle.commands",
    "railfbg.detect.commands",
    "railfbg.edge.commands",
    "railfbg.edge.recording",
    "railfbg.edge.sim_commands",
)


class CommandError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


class _Formatter(argparse.HelpFormatter):
    """Subcommand help in one column: argparse measures subcommand names only after the
    column is chosen, so the column is fixed wide enough for the longest name."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=24)
        self._action_max_length = 22


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="railfbg",
        formatter_class=_Formatter,
        description=(
            "On-board rail defect detection from FBG axle-box sensors: interrogator ingest, "
            "wavelet cascade, RBF detector, zenoh alerts and a wheel/rail simulator."
        ),
    )
    parser.add_argument("--version", action="version", version=f"railfbg {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result: int | None = args.handler(args)
    except CommandError as exc:
        print(f"railfbg {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away (`railfbg alerts --json | head`): quiet exit, as Unix tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return int(result or 0)


if __name__ == "__main__":
    # Run through the package's own module object so that CommandError is the class the command
    # modules raise (``python -m`` would otherwise load this file twice, as two modules).
    from railfbg.cli import main as _main

    sys.exit(_main())
