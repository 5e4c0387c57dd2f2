"""The ``railfbg`` command.

Each part of the project contributes its subcommands from a ``commands`` module with a single
``register(subparsers)`` function. Only the module of the command being run is imported:
``railfbg --help`` lists the commands from :data:`COMMANDS` (a test checks it against the
modules) and imports none of them, so it stays fast and works where an optional part, or the
compiled core, is missing.

Exit status: 0 success, 1 failure (a :class:`CommandError`, printed as one line), 2 usage (a
bad option, from argparse or a :class:`UsageError`), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

#: command -> (module that registers it, one-line help), in --help order.
COMMANDS: dict[str, tuple[str, str]] = {
    "ingest-demo": (
        "railfbg.testbed.commands",
        "synthesise a short interrogator capture, ingest it, print and plot the result",
    ),
    "capture-info": ("railfbg.ingest.commands", "summarise a capture file: layout, frames, damage"),
    "calibrate": (
        "railfbg.ingest.commands",
        "fit a grating polynomial or a tri-axial sensitivity matrix into a calibration",
    ),
    "collect": (
        "railfbg.alerts.commands",
        "wayside: receive, store and acknowledge alerts; serve history",
    ),
    "alerts": ("railfbg.alerts.commands", "list stored alerts or sites (table or JSON lines)"),
    "keys": (
        "railfbg.alerts.keys",
        "make and rotate per-vehicle HMAC secrets and the collector's key file",
    ),
    "simulate": (
        "railfbg.sim.commands",
        "simulate one wheel pass from a scenario (TOML/JSON) file",
    ),
    "sweep": (
        "railfbg.sim.commands",
        "generate many labelled passes over a parameter grid or random draws",
    ),
    "dashboard": (
        "railfbg.dashboard.commands",
        "wayside: web page and JSON API over a collector's alert store",
    ),
    "can-info": (
        "railfbg.vehicle.commands",
        "summarise a CAN log: messages, speed range, distance, stale stretches",
    ),
    "corpus": ("railfbg.detect.commands", "simulate a training or test corpus of labelled passes"),
    "calibrate-thresholds": (
        "railfbg.detect.commands",
        "per-scale thresholds per speed band from defect-free running",
    ),
    "train": ("railfbg.detect.commands", "train a detector on simulated corpora"),
    "evaluate": (
        "railfbg.detect.commands",
        "evaluate detectors against the baselines on a test corpus; Markdown + PNG report",
    ),
    "evaluate-heldout": (
        "railfbg.detect.commands",
        "evaluate on physics held out from training (folds by rail, supports, load, bogie); "
        "Markdown + PNG report",
    ),
    "model-info": ("railfbg.detect.commands", "print a detector file's metadata (JSON)"),
    "trackmap": (
        "railfbg.detect.trackmap_commands",
        "track maps: import an asset register, show, export, diff, mark sites",
    ),
    "evaluate-routes": (
        "railfbg.detect.trackmap_commands",
        "alarms on a line run many times, with track memory; Markdown + PNG report",
    ),
    "run": (
        "railfbg.edge.commands",
        "the edge daemon: interrogator -> detector -> alerts (one TOML config)",
    ),
    "replay": (
        "railfbg.edge.commands",
        "run the whole chain on a capture and report what it detected where",
    ),
    "demo": (
        "railfbg.testbed.commands",
        "a simulated 2 km trip end to end: interrogator -> UDP -> engine -> zenoh",
    ),
    "record": (
        "railfbg.edge.recording",
        "write a capture file from the live interrogator stream (UDP)",
    ),
    "interrogator-sim": (
        "railfbg.testbed.commands",
        "play a simulated trip as 1 MS/s interrogator UDP datagrams, with CAN speed frames",
    ),
}

#: Modules that add options to a command another module registers, with ``extend(subparsers)``:
#: the dashboard adds ``--http`` to ``collect`` (the dependency runs dashboard -> alerts, so the
#: alerts package, which runs on the car, does not import the web server).
EXTENSIONS: dict[str, tuple[str, ...]] = {"collect": ("railfbg.dashboard.commands",)}

#: Modules that add subcommands, in --help order (each once).
COMMAND_MODULES: tuple[str, ...] = tuple(dict.fromkeys(m for m, _ in COMMANDS.values()))

#: Optional dependencies and the extra that installs them (``pip install railfbg[sim]``).
EXTRAS = {"numba": "sim", "matplotlib": "plots", "distributed": "dask", "dask": "dask"}

#: Commands that need an optional dependency whatever their options (checked before they
#: start, with find_spec: nothing is imported). The simulator runs without numba, but a
#: hundred times slower: better to say so than to crawl. Plots import matplotlib when asked
#: for, and a missing one is reported the same way (see :func:`_missing`).
NEEDS: dict[str, tuple[str, ...]] = {
    "simulate": ("numba",),
    "sweep": ("numba",),
    "corpus": ("numba",),
    "demo": ("numba", "matplotlib"),
    "interrogator-sim": ("numba",),
    "evaluate": ("matplotlib",),
    "evaluate-heldout": ("matplotlib",),
    "evaluate-routes": ("numba", "matplotlib"),
}

log = logging.getLogger("railfbg")


class _Formatter(argparse.HelpFormatter):
    """Subcommand help in one column: argparse measures subcommand names only after the
    column is chosen, so the column is fixed wide enough for the longest name."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=24)
        self._action_max_length = 22


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("railfbg")
    except metadata.PackageNotFoundError:  # a source tree without an install
        return "0+unknown"


class _Version(argparse.Action):
    """--version, reading the installed version only when asked (importlib.metadata is slow)."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, help="show the version and exit")

    def __call__(self, parser: argparse.ArgumentParser, *_: object) -> None:
        print(f"railfbg {_version()}")
        parser.exit()


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; the module of ``command`` registers its real subcommands, the others
    appear in --help by name only (None: names only, as for ``railfbg --help``)."""
    parser = argparse.ArgumentParser(
        prog="railfbg",
        formatter_class=_Formatter,
        description=(
            "On-board rail defect detection from FBG axle-box sensors: interrogator ingest, "
            "wavelet cascade, RBF detector, zenoh alerts and a wheel/rail simulator."
        ),
        epilog="railfbg COMMAND --help shows a command's options.",
    )
    parser.add_argument("--version", action=_Version)
    noise = parser.add_mutually_exclusive_group()
    noise.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log messages (-vv: debug)"
    )
    noise.add_argument("-q", "--quiet", action="store_true", help="errors only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    if command in COMMANDS:
        importlib.import_module(COMMANDS[command][0]).register(sub)
        for module in EXTENSIONS.get(command, ()):
            importlib.import_module(module).extend(sub)
    # Sub-parsers are listed in the order they are added: re-add the stubs in table order.
    real = dict(sub.choices)
    helps = {a.dest: a for a in sub._choices_actions}
    sub.choices.clear()
    sub._choices_actions.clear()
    for name, (_module, text) in COMMANDS.items():
        if name in real:
            sub.choices[name] = real[name]
            sub._choices_actions.append(helps[name])
        else:
            sub.add_parser(name, help=text, add_help=False)
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    """The first argument naming a command (options before it take no values)."""
    return next((a for a in argv if a in COMMANDS), None)


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.ERROR if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    if not quiet and not verbose:
        level = logging.WARNING
    logging.basicConfig(level=level, format="railfbg: %(levelname)s: %(message)s")


def _find(module: str) -> object:
    import importlib.util

    try:
        return importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None


def _missing(exc: ImportError) -> str | None:
    """One line for an import a command needs but the install lacks, None if it is not one."""
    name = (getattr(exc, "name", None) or "").split(".")[0]
    text = str(exc)
    # "No module named 'railfbg._core'", or from `from railfbg import _core`: "cannot import
    # name '_core' from 'railfbg'"
    if getattr(exc, "name", None) == "railfbg._core" or ("_core" in text and "railfbg" in text):
        return (
            "the compiled core (railfbg._core) is missing: install a railfbg wheel, or build "
            "it in a source tree with tools/setup (maturin develop --release)"
        )
    extra = EXTRAS.get(name)
    if extra is not None:
        return f"this command needs {name}: pip install railfbg[{extra}]"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    from railfbg.errors import CommandError  # here: --help imports no railfbg module at all

    args_in = list(sys.argv[1:] if argv is None else argv)
    command = _command_of(args_in)
    try:
        parser = build_parser(command)
        args = parser.parse_args(args_in)
    except ImportError as exc:
        line = _missing(exc)
        if line is None:
            raise
        print(f"railfbg: {line}", file=sys.stderr)
        return 1
    _setup_logging(args.verbose, args.quiet)
    if getattr(args, "required_output", False) and getattr(args, "output", None) is None:
        # -o/--output with its hidden old spelling --out: argparse cannot require either one
        print(f"railfbg {args.command}: -o/--output is required", file=sys.stderr)
        return 2
    for module in NEEDS.get(args.command, ()):
        if _find(module) is None:
            print(
                f"railfbg {args.command}: this command needs {module}: "
                f"pip install railfbg[{EXTRAS[module]}]",
                file=sys.stderr,
            )
            return 1
    try:
        result: int | None = args.handler(args)
    except CommandError as exc:
        print(f"railfbg {args.command}: {exc}", file=sys.stderr)
        return exc.status
    except ImportError as exc:
        line = _missing(exc)
        if line is None:
            raise
        print(f"railfbg {args.command}: {line}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away (`railfbg alerts --json | head`): quiet exit, as Unix tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
