"""``railfbg run`` (the edge daemon), ``railfbg replay`` (a capture through the whole chain) and
``railfbg demo`` lives with the bench, in railfbg.testbed.commands."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from railfbg.vehicle.options import add_vehicle_args, vehicle_config


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``run`` and ``replay`` to the ``railfbg`` parser."""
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
    r.add_argument("--dbc", type=Path, default=None, help="DBC file, replacing [vehicle_can] dbc")
    r.add_argument(
        "--check",
        action="store_true",
        help="load and validate everything run would use (calibration, model, source, "
        "secret, DBC and messages, zenoh config), name each problem, and exit",
    )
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
    rp.add_argument("--speed-mps", type=float, default=None, help="fixed speed, m/s")
    rp.add_argument("--speed", type=float, dest="speed_mps", help=argparse.SUPPRESS)  # < 0.2
    rp.add_argument(
        "--can-log",
        type=Path,
        default=None,
        help="CAN log (.asc/.blf/.log) with the capture's speed; it must overlap the capture",
    )
    add_vehicle_args(rp, log=True)
    rp.add_argument("--model", default="default", help="detector model (.npz)")
    rp.add_argument("--left-column", type=_column, default=2)
    rp.add_argument("--right-column", type=_column, default=5)
    rp.add_argument("--json", action="store_true", help="one JSON document instead of a table")
    rp.set_defaults(handler=_replay)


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
    from railfbg.edge.config import ConfigError, EdgeConfig
    from railfbg.errors import CommandError

    try:
        cfg = EdgeConfig.load(args.config, insecure=args.insecure)
    except (ConfigError, ValueError, OSError) as exc:
        raise CommandError(str(exc)) from None
    if args.dbc is not None:
        from dataclasses import replace

        from railfbg.errors import UsageError

        if cfg.vehicle_bus is None:
            raise UsageError(f"--dbc: {args.config} has no [vehicle_can] table")
        cfg = replace(cfg, vehicle_bus=replace(cfg.vehicle_bus, dbc=str(args.dbc)))
    if args.check:
        from railfbg.edge.check import check

        rep = check(cfg)
        for note in rep.notes:
            print(f"  {note}")
        if not rep.ok:
            for problem in rep.problems:
                print(problem, file=sys.stderr)
            raise CommandError(f"{args.config}: {len(rep.problems)} problem(s), see above")
        print(f"{args.config}: ok")
        return 0
    from railfbg.edge.runtime import Runtime

    try:
        rt = Runtime(cfg)
        rt.install_signals()
        rt.start()  # closes what it opened if it fails, so the exit below is not held up
    except (ConfigError, ValueError, OSError) as exc:
        raise CommandError(str(exc)) from None
    except Exception as exc:  # zenoh.ZError and the like: still one line, exit 1
        raise CommandError(f"{type(exc).__name__}: {exc}") from None
    report = rt.run()
    return 0 if report.drained else 1


def _replay(args: argparse.Namespace) -> int:
    from railfbg.edge.config import DetectorSection, EdgeConfig, InterrogatorSection
    from railfbg.edge.pipeline import TrackOdometry, outcomes
    from railfbg.edge.runtime import JsonLog, Runtime
    from railfbg.errors import CommandError, UsageError

    if args.speed_mps is not None and not (
        math.isfinite(args.speed_mps) and 0 <= args.speed_mps <= 150
    ):
        raise UsageError(f"--speed-mps must be 0..150 m/s, got {args.speed_mps}")
    if not args.capture.is_file():
        raise CommandError(f"{args.capture}: no such capture file")
    if args.speed_mps is not None and args.can_log is not None:
        raise UsageError("give --speed-mps or --can-log, not both")
    odometry = None
    if args.can_log is not None:
        from railfbg.vehicle.bus import read_log
        from railfbg.vehicle.config import VehicleError

        try:
            vcfg = vehicle_config(args)
            track = read_log(args.can_log, vcfg, offset_s=args.can_offset_s)
            start_s, end_s = capture_span(args.capture)
            track.require_overlap(start_s, end_s, f"the capture {args.capture}")
        except (VehicleError, OSError, ValueError) as exc:
            raise CommandError(str(exc)) from None
        odometry = TrackOdometry(track.t, track.speed_mps, track.position_m, vcfg.stale_s)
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
        fixed_speed_mps=args.speed_mps,
        source_file="replay",
    )
    import io
    import time

    from railfbg.progress import bar

    try:
        rt = Runtime(cfg, log=JsonLog(io.StringIO()), odometry=odometry)
        total_s = _capture_seconds(args.capture)
        t0 = time.perf_counter()
        rt.start()
    except (ValueError, OSError) as exc:
        raise CommandError(str(exc)) from None
    show = bar(100, "% of the capture")
    done = [0]

    def progress(block: Any, _found: Any) -> None:
        done[0] += block.n
        show(min(99, int(100 * done[0] / rt.pipeline.fs / max(total_s, 1e-9))))

    rep = rt.run(on_block=progress)
    show(100)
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


def _capture_seconds(path: Path) -> float:
    """About how many seconds of signal a capture holds (from its size: for progress only)."""
    from railfbg.ingest.capture import CaptureReader

    layout = CaptureReader(path, max_samples=1).layout or {}
    per_s = 2 * int(layout.get("n_channels", 1)) * int(layout.get("sample_rate_hz", 1))
    return path.stat().st_size / max(per_s, 1)


def capture_span(path: Path) -> tuple[float, float]:
    """(first sample, end of the last frame) of a capture, Unix s, from its frame table (one
    pass over the file in big blocks; the counts are not kept)."""
    from railfbg.ingest.capture import CaptureReader

    reader = CaptureReader(path, max_samples=1 << 20)
    first: float | None = None
    end = 0.0
    for block in reader:
        f = block.frames
        if not len(f.timestamp_ns):
            continue
        rate = int(reader.layout["sample_rate_hz"]) if reader.layout else 1
        if first is None:
            first = int(f.timestamp_ns[0]) / 1e9
        end = max(end, int(f.timestamp_ns[-1]) / 1e9 + int(f.n_samples[-1]) / rate)
    if first is None:
        raise ValueError(f"{path}: no frames in the capture")
    return first, end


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
