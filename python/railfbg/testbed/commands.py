"""The bench's subcommands: ``interrogator-sim`` (a simulated trip as interrogator datagrams and CAN
speed), ``demo`` (a simulated trip end to end) and ``ingest-demo`` (a synthetic capture ingested)."""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``interrogator-sim``, ``demo`` and ``ingest-demo`` to the ``railfbg`` parser."""
    p = sub.add_parser(
        "interrogator-sim",
        help="play a simulated trip as 1 MS/s interrogator UDP datagrams, with CAN speed frames",
        description=(
            "Simulate both wheels of a trip (a TOML file; the default is 2 km of FRA class 4 "
            "track at 15.65 m/s with no defects), turn the axle-box acceleration into 16-channel "
            "photodiode counts and send them as frames over UDP in real time, optionally with "
            "CAN speed and distance frames, packet loss, reordering and duplication. The "
            "calibration of the simulated interrogator and the truth (where every item is and "
            "when the wheel reaches it) are written where asked."
        ),
    )
    p.add_argument("trip", type=Path, nargs="?", help="trip file (.toml or .json)")
    p.add_argument("--to", default="udp://127.0.0.1:5600", help="destination udp://host:port")
    p.add_argument("--can", default=None, help="CAN bus interface:channel, e.g. virtual:vcan0")
    p.add_argument("--can-rate-hz", type=float, default=20.0, help="speed frames per second (Hz)")
    p.add_argument("--can-rate", type=float, dest="can_rate_hz", help=argparse.SUPPRESS)
    p.add_argument("--loss", type=float, default=0.0, help="probability a datagram is lost")
    p.add_argument("--reorder", type=float, default=0.0, help="probability one is held back")
    p.add_argument("--duplicate", type=float, default=0.0, help="probability one is sent twice")
    p.add_argument("--fault-seed", type=int, default=None, help="default: the trip's seed")
    p.add_argument("--samples-per-datagram", type=int, default=250)
    p.add_argument("--length-m", type=float, default=None, help="override the trip length (m)")
    p.add_argument("--length", type=float, dest="length_m", help=argparse.SUPPRESS)
    p.add_argument("--calibration-out", type=Path, default=None, help="write calibration JSON")
    p.add_argument("--truth-out", type=Path, default=None, help="write the truth JSON")
    p.add_argument("--report-out", type=Path, default=None, help="write the play report JSON")
    p.add_argument("--max-pace", action="store_true", help="send as fast as possible")
    p.set_defaults(handler=_run)

    d = sub.add_parser(
        "demo",
        help="a simulated 2 km trip end to end: interrogator -> UDP -> engine -> zenoh",
        description=(
            "Simulate a 2 km trip (a crack, a break, joints, a frog and a switch), play it as "
            "a 1 MS/s interrogator over UDP on loopback with CAN speed on a virtual bus, run "
            "the edge chain on it and publish to a wayside collector over zenoh, all in this "
            "command; then print truth against detections and write plots. The car knows the "
            "line: its track map is first learned from earlier runs without the defects."
        ),
    )
    d.add_argument("-o", "--output", type=Path, default=Path("out/demo"), help="folder")
    d.add_argument("--speed-mps", type=float, default=25.0, help="train speed, m/s (default 25)")
    d.add_argument("--speed", type=float, dest="speed_mps", help=argparse.SUPPRESS)
    d.add_argument("--length-m", type=float, default=2000.0, help="trip length, m (default 2000)")
    d.add_argument("--length", type=float, dest="length_m", help=argparse.SUPPRESS)
    d.add_argument("--loss", type=float, default=0.0, help="datagram loss probability")
    d.add_argument("--seed", type=int, default=7)
    d.add_argument(
        "--history",
        type=int,
        default=3,
        help="earlier runs of the line the track map is learned from (default 3; 0: none)",
    )
    d.set_defaults(handler=_demo)

    p = sub.add_parser(
        "ingest-demo",
        help="synthesise a short interrogator capture, ingest it, print and plot the result",
        description=(
            "Synthesise 0.5 s of 1 MS/s, 16-channel interrogator counts for two tri-axial "
            "axle-box sensors (with a dropped and a damaged frame), write a capture file, stream "
            "it back, convert counts to acceleration and compare with what was applied."
        ),
    )
    p.add_argument(
        "-o", "--output", type=Path, default=Path("out"), help="output folder (default: out)"
    )
    p.add_argument("--out", type=Path, dest="output", help=argparse.SUPPRESS)
    p.add_argument("--duration-s", type=float, default=0.5, help="seconds of signal (default 0.5)")
    p.add_argument("--duration", type=float, dest="duration_s", help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-plot", action="store_true", help="skip the PNG")
    p.set_defaults(handler=_ingest_demo)


def _run(args: argparse.Namespace) -> int:
    from railfbg.errors import CommandError
    from railfbg.testbed.interrogator_sim import PlayReport, play
    from railfbg.testbed.trip import Trip

    try:
        trip = Trip.load(args.trip) if args.trip else Trip()
        if args.length_m is not None:
            trip = trip.with_(length=args.length_m)
            trip.validate()
    except ValueError as exc:
        raise CommandError(str(exc)) from exc
    tty = sys.stderr.isatty()

    def progress(r: PlayReport, fraction: float) -> None:
        if tty:
            print(
                f"\r{100 * fraction:5.1f} %  {r.datagrams} datagrams, {r.lost} lost, "
                f"{r.can_frames} CAN, lag {1e3 * r.max_lag_s:.1f} ms",
                end="",
                file=sys.stderr,
                flush=True,
            )

    stop = threading.Event()
    try:
        report = play(
            trip,
            args.to,
            can=args.can,
            can_rate_hz=args.can_rate_hz,
            loss=args.loss,
            reorder=args.reorder,
            duplicate=args.duplicate,
            fault_seed=args.fault_seed,
            samples_per_datagram=args.samples_per_datagram,
            max_pace=args.max_pace,
            calibration_out=args.calibration_out,
            truth_out=args.truth_out,
            stop=stop,
            progress=progress,
        )
    except KeyboardInterrupt:
        stop.set()
        print("\ninterrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:
        raise CommandError(str(exc)) from exc
    if tty:
        print(file=sys.stderr)
    _print(report.to_dict())
    if args.report_out is not None:
        d = report.to_dict()
        args.report_out.write_text(json.dumps(d, indent=1) + "\n")
    return 0


def _print(d: dict[str, Any]) -> None:
    print(
        f"samples      {d['samples']} at {d['achieved_rate_hz'] / 1e6:.3f} MS/s achieved "
        f"({d['wall_s']:.2f} s wall; max lag {1e3 * d['max_lag_s']:.1f} ms, "
        f"{d['late_datagrams']} datagrams over 10 ms late)"
    )
    print(
        f"datagrams    {d['datagrams']} generated, {d['sent']} sent "
        f"({d['bytes_sent'] / 1e6:.1f} MB): {d['lost']} lost, {d['duplicated']} duplicated, "
        f"{d['reordered']} reordered"
    )
    print(f"CAN frames   {d['can_frames']}")
    print(f"simulator    {d['sections']} sections, waited {d['sim_wait_s']:.2f} s")


def _demo(args: argparse.Namespace) -> int:
    from railfbg.errors import CommandError, UsageError
    from railfbg.testbed.demo import DemoError, run_demo

    if not 0 <= args.history <= 20:
        raise UsageError(f"--history {args.history}: must be 0..20 runs")
    try:
        return run_demo(
            args.output,
            speed=args.speed_mps,
            length=args.length_m,
            loss=args.loss,
            seed=args.seed,
            history=args.history,
        )
    except DemoError as exc:
        raise CommandError(str(exc)) from None


def _ingest_demo(args: argparse.Namespace) -> int:
    from railfbg.errors import UsageError
    from railfbg.testbed import ingest_demo as demo

    if not 0.01 <= args.duration_s <= 60:
        raise UsageError(f"--duration-s must be between 0.01 and 60 s, not {args.duration_s}")
    r = demo.run(args.output, duration_s=args.duration_s, seed=args.seed, plot=not args.no_plot)
    st = r.stats
    rate = r.samples / r.seconds / 1e6 if r.seconds > 0 else float("nan")
    print(f"capture      {r.capture} ({r.capture.stat().st_size / 1e6:.1f} MB)")
    print(
        f"frames       {st['frames']} good, {st['bad_frames']} damaged "
        f"({st['bytes_skipped']} bytes skipped), {st['missing_frames']} missing, "
        f"{st['duplicates']} duplicate"
    )
    for off, msg in r.errors[:3]:
        print(f"  damage at byte {off}: {msg}")
    print(
        f"samples      {r.samples} converted, {r.invalid} invalid "
        f"({rate:.1f} M samples/s through read + convert)"
    )
    print("axis          rms error  predicted (m/s^2, from the photodiode noise model)")
    for name, e, p in zip(demo.AXES, r.rms_error, r.predicted, strict=True):
        print(f"  {name:10s}  {e:9.4f}  {p:9.4f}")
    if r.plot:
        print(f"plot         {r.plot}")
    return 0
