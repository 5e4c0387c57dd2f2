"""``railfbg simulate`` (one scenario -> .npz and PNG) and ``railfbg sweep`` (many passes)."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``simulate`` to the ``railfbg`` parser."""
    p = sub.add_parser(
        "simulate",
        help="simulate one wheel pass from a scenario (TOML/JSON) file",
        description=(
            "Simulate one pass of a freight-car wheel over the track described in a scenario "
            "file and write every body's displacement, velocity and acceleration, the contact "
            "force, the rail deflection under the wheel and the label track to an .npz file."
        ),
    )
    p.add_argument("scenario", type=Path, help="scenario file (.toml or .json)")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .npz file")
    p.add_argument("--plot", type=Path, default=None, help="also write a PNG plot here")
    p.set_defaults(handler=_simulate)

    sw = sub.add_parser(
        "sweep",
        help="generate many labelled passes over a parameter grid or random draws",
        description=(
            "Simulate every pass of a sweep file (grid and/or random draws over scenario "
            "fields) on all local cores, one .npz per shard plus manifest.json in the output "
            "directory; finished shards are not redone when the sweep is run again. A pass "
            "that fails is recorded in the manifest and the sweep goes on; the exit code is 1 "
            "if any failed, and running the sweep again retries only those."
        ),
    )
    sw.add_argument("sweep", type=Path, help="sweep file (.toml or .json)")
    sw.add_argument("-o", "--output", type=Path, required=True, help="output directory")
    sw.add_argument("-j", "--workers", type=int, default=None, help="processes (default: cores)")
    sw.add_argument(
        "--scheduler", default=None, help="Dask scheduler address (tcp://...), optional extra"
    )
    sw.set_defaults(handler=_sweep)


def _simulate(args: argparse.Namespace) -> int:
    from railfbg.errors import CommandError
    from railfbg.sim.scenario import Scenario
    from railfbg.sim.solver import simulate

    try:
        scenario = Scenario.load(args.scenario)
    except FileNotFoundError:
        raise CommandError(f"{args.scenario}: no such file") from None
    except ValueError as exc:
        raise CommandError(f"{args.scenario}: {exc}") from None
    result = simulate(scenario)
    result.save(args.output)
    if args.plot is not None:
        result.plot(args.plot, title=str(args.scenario.name))
    f = result.contact_force
    print(
        f"{args.output}: {result.t.size} samples at {result.fs:g} Hz, "
        f"contact force {f.min() / 1e3:.1f}..{f.max() / 1e3:.1f} kN, "
        f"peak wheel acceleration {abs(result.acceleration['wheel']).max():.1f} m/s^2"
    )
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from railfbg.errors import CommandError, UsageError
    from railfbg.sim.sweep import Sweep, dask_submitter, run_sweep, summary

    try:
        sweep = Sweep.load(args.sweep)
    except FileNotFoundError:
        raise CommandError(f"{args.sweep}: no such file") from None
    except ValueError as exc:
        raise CommandError(f"{args.sweep}: {exc}") from None
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    submit = None
    if args.scheduler:
        try:
            submit = dask_submitter(args.scheduler)
        except RuntimeError as exc:
            raise CommandError(str(exc)) from None
    manifest = run_sweep(sweep, args.output, workers=args.workers, submit=submit)
    print(summary(manifest, args.output))
    # Non-zero when any pass failed (its shard holds the others): a script or a scheduler
    # sees that the corpus is incomplete; running the sweep again retries the failures.
    return 1 if manifest["n_failed"] else 0
