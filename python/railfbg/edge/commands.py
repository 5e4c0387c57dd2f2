"""``railfbg run`` (the edge daemon), ``railfbg replay`` (a capture through the whole chain) and
``railfbg demo`` (a simulated trip end to end)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``run``, ``replay`` and ``demo`` to the ``railfbg`` parser."""
    r = sub.add_parser(
        "run",
        help="the edge daemon: interrogator -> detector -> alerts (one TOML config)",
        description=(
            "Run the on-board chain from one TOML config (railfbg.edge.config): the engine on "
            "the interrogator's UDP stream or a capture, the detector on both axle boxes, "
            "speed and odometry from CAN, alerts through the durable outbox over zenoh. "
            "SIGTERM/SIGINT drain and flush. Logs are JSON lines on stderr."
        ),
    )
    r.add_argument("config", type=Path, help="edge config (.toml)")
    r.add_argument("--check", action="store_true", help="validate the config and exit")
    r.add_argument(
        "--insecure",
        action="store_true",
        help="allow [alerts] without secret_file: unsigned alerts, acks believed from anyone",
    )
    r.set_defaults(handler=_run)

    rp = sub.add_parser(
        "replay",
        help="run the whole chain on a capture and report what it detected where",
        description=(
            "Replay a capture (.rfbg) through engine and detector, at its recorded pace or as "
            "fast as possible, with speed from a CAN log or a fixed value, and print each "
            "detection (side, kind, score, time, position) and the engine's fault counters."
        ),
    )
    rp.add_argument("capture", type=Path, help="capture file (.rfbg)")
    rp.add_argument("--calibration", type=Path, required=True, help="calibration JSON")
    rp.add_argument("--pace", choices=("max", "recorded"), default="max")
    rp.add_argument("--speed", type=float, default=None, help="fixed speed, m/s")
    rp.add_argument("--can-log", type=Path, default=None, help="CAN log (.asc/.blf/.log)")
    rp.add_argument("--model", default="default", help="detector model (.npz)")
    rp.add_argument("--left-column", type=_column, default=2)
    rp.add_argument("--right-column", type=_column, default=5)
    rp.add_argument("--json", action="store_true", help="one JSON document instead of a table")
    rp.set_defaults(handler=_replay)

    d = sub.add_parser(
        "demo",
        help="a simulated 2 km trip end to end: interrogator -> UDP -> engine -> zenoh",
        description=(
            "Simulate a 2 km trip (a crack, a break, joints, a frog and a switch), play it as "
            "a 1 MS/s interrogator over UDP on loopback with CAN speed on a virtual bus, run "
            "the edge chain on it and publish to a wayside collector over zenoh, all in this "
            "command; then print truth against detections and write plots."
        ),
    )
    d.add_argument("-o", "--output", type=Path, default=Path("out/demo"), help="folder")
    d.add_argument("--speed", type=float, default=25.0, help="train speed, m/s (default 25)")
    d.add_argument("--length", type=float, default=2000.0, help="trip length, m (default 2000)")
    d.add_argument("--loss", type=float, default=0.0, help="datagram loss probability")
    d.add_argument("--seed", type=int, default=7)
    d.set_defaults(handler=_demo)


def _column(text: str) -> int:
    """An engine column index >= 0 (argparse type): -1 must not silently mean the last one."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a column index") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"{n} is not a column index (0, 1, 2, ...)")
    return n


def _run(args: argparse.Namespace) -> int:
    from railfbg.cli import CommandError
    from railfbg.edge.config import ConfigError, EdgeConfig
    from railfbg.edge.runtime import Runtime

    try:
        cfg = EdgeConfig.load(args.config, insecure=args.insecure)
        if args.check:
            print(f"{args.config}: ok")
            return 0
        rt = Runtime(cfg)
        rt.install_signals()
        rt.start()  # closes what it opened if it fails, so the exit below is not held up
    except (ConfigError, ValueError, OSError) as exc:
        raise CommandError(str(exc)) from None
    except Exception as exc:  # zenoh.ZError and the like: still one line, still exit 2
        raise CommandError(f"{type(exc).__name__}: {exc}") from None
    report = rt.run()
    return 0 if report.drained else 1


def _replay(args: argparse.Namespace) -> int:
    from railfbg.cli import CommandError
    from railfbg.edge.config import DetectorSection, EdgeConfig, InterrogatorSection
    from railfbg.edge.pipeline import TrackOdometry, outcomes
    from railfbg.edge.runtime import JsonLog, Runtime

    odometry = None
    if args.can_log is not None:
        from railfbg.vehicle.bus import read_log
        from railfbg.vehicle.config import VehicleError

        try:
            track = read_log(args.can_log)
        except VehicleError as exc:
            raise CommandError(str(exc)) from None
        odometry = TrackOdometry(track.t, track.speed_mps, track.position_m)
    if args.speed is not None and not (math.isfinite(args.speed) and 0 <= args.speed <= 150):
        raise CommandError(f"--speed must be 0..150 m/s, got {args.speed}")
    if not args.capture.is_file():
        raise CommandError(f"{args.capture}: no such capture file")
    cfg = EdgeConfig(
        fleet="bench",
        vehicle="replay",
        # Big blocks: a replay wants throughput, not the live path's 20 ms latency.
        interrogator=InterrogatorSection(
            source=str(args.capture),
            calibration=args.calibration,
            pace=args.pace,
            block_samples=1000,
        ),
        alerts=None,
        detector=DetectorSection(
            model=args.model, left_column=args.left_column, right_column=args.right_column
        ),
        fixed_speed_mps=args.speed,
        source_file="replay",
    )
    import io
    import time

    try:
        rt = Runtime(cfg, log=JsonLog(io.StringIO()), odometry=odometry)
        t0 = time.perf_counter()
        rt.start()
    except (ValueError, OSError) as exc:
        raise CommandError(str(exc)) from None
    rep = rt.run()
    wall = time.perf_counter() - t0
    samples = sum(s["samples"] for s in rep.sides.values()) / max(len(rep.sides), 1)
    signal_s = samples / rt.pipeline.fs
    rows = [
        {
            "side": d.side,
            "kind": d.alert.kind,
            "score": round(d.alert.score, 3),
            "t_s": round(d.event.t, 3),
            "position_m": round(d.event.position_m, 2)
            if math.isfinite(d.event.position_m)
            else None,
            "early": d.early is not None or d.alert.stage == "early",
        }
        for d in outcomes(rep.detections)
    ]
    eng = rep.engine
    summary: dict[str, Any] = {
        "capture": str(args.capture),
        "signal_s": round(signal_s, 3),
        "wall_s": round(wall, 3),
        "x_real_time": round(signal_s / wall, 1) if wall > 0 else None,
        "detections": rows,
        "faults": {
            k: eng.get(k)
            for k in (
                "malformed",
                "gaps",
                "gap_samples",
                "reordered",
                "duplicates",
                "late",
                "invalid_samples",
                "queue_drops",
                "ring_overrun_samples",
                "last_error",
            )
        },
    }
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(
        f"{args.capture}: {signal_s:.1f} s of signal in {wall:.2f} s "
        f"({summary['x_real_time']}x real time), {len(rows)} detections"
    )
    if rows:
        print(f"  {'side':5} {'kind':6} {'score':>6} {'t (s)':>9} {'position (m)':>13}")
        for r in rows:
            pos = "-" if r["position_m"] is None else f"{r['position_m']:.2f}"
            print(f"  {r['side']:5} {r['kind']:6} {r['score']:6.3f} {r['t_s']:9.3f} {pos:>13}")
    f = summary["faults"]
    print(f"  faults: {fault_line(f)}")
    if f.get("last_error"):
        print(f"  last error: {f['last_error']}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from railfbg.cli import CommandError
    from railfbg.edge.demo import DemoError, run_demo

    try:
        return run_demo(
            args.output, speed=args.speed, length=args.length, loss=args.loss, seed=args.seed
        )
    except DemoError as exc:
        raise CommandError(str(exc)) from None


def fault_line(counters: dict[str, Any]) -> str:
    """The non-zero fault counters as one line ("none" if all are zero)."""
    parts = []
    for k, v in counters.items():
        if k == "last_error":
            continue
        if isinstance(v, dict):
            parts += [f"{k}.{c} {n}" for c, n in v.items() if n]
        elif v:
            parts.append(f"{k} {v}")
    return ", ".join(parts) or "none"
