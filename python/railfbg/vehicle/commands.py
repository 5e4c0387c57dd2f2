"""``railfbg`` subcommands of the vehicle part: can-info."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from railfbg.vehicle.options import add_vehicle_args, vehicle_config


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the vehicle subcommands to the ``railfbg`` parser."""
    p = sub.add_parser(
        "can-info",
        help="summarise a CAN log: messages, speed range, distance, stale stretches",
        description=(
            "Read a CAN log (.asc, .blf, candump .log, ...) through the vehicle odometer and "
            "print its messages, speed range, odometry, distance signal, stale stretches and "
            "rejected frames. Signal names and limits come from the DBC and the options."
        ),
    )
    p.add_argument("log", type=Path, help="CAN log (.asc, .blf, candump .log, ...)")
    add_vehicle_args(p, log=True, old_names=True)
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--plot", type=Path, default=None, help="also write a PNG of speed and position")
    p.set_defaults(handler=_info)


def _info(args: argparse.Namespace) -> int:
    import numpy as np

    from railfbg.errors import CommandError
    from railfbg.progress import bar
    from railfbg.vehicle import VehicleCodec, VehicleError, read_log
    from railfbg.vehicle.bus import time_range

    try:
        cfg = vehicle_config(args)
        codec = VehicleCodec(cfg)
        show = bar(100, "% of the log")
        track = read_log(
            args.log,
            cfg,
            offset_s=args.can_offset_s,
            progress=lambda done, total: show(100 * done // max(total, 1)),
        )
    except VehicleError as exc:
        raise CommandError(str(exc)) from None
    ok = track.speed_mps[np.isfinite(track.speed_mps)]
    final = track.final
    info: dict[str, Any] = {
        "path": str(args.log),
        "dbc": str(cfg.dbc_path),
        "signals": dict(codec.found),
        "warnings": list(codec.warnings),
        "messages": dict(sorted(track.messages.items(), key=lambda kv: -kv[1])),
        "time": None
        if track.first_s is None or track.last_s is None
        else {
            "first_s": track.first_s,
            "last_s": track.last_s,
            "absolute": track.absolute,
            "offset_s": track.offset_s,
            "text": time_range(track.first_s, track.last_s),
        },
        "speed_frames": len(track.t),
        "start_s": float(track.t[0]) if len(track.t) else None,
        "duration_s": float(track.t[-1] - track.t[0]) if len(track.t) > 1 else 0.0,
        "speed_mps": None
        if ok.size == 0
        else {"min": float(ok.min()), "max": float(ok.max()), "mean": float(ok.mean())},
        "position_m": final.position_m,
        "position_source": final.position_source,
        "distance_m": None
        if track.distance_m is None
        else {"first": track.distance_m[0], "last": track.distance_m[1]},
        "stale": [{"from_s": a, "to_s": b, "gap_s": b - a} for a, b in track.stale],
        "counters": asdict(final.counters),
    }
    if args.plot is not None:
        try:
            _plot(track, args.plot)
        except OSError as exc:
            raise CommandError(f"{args.plot}: {exc}") from None
        info["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    _print_text(info)
    return 0


def _plot(track: Any, path: Path) -> None:
    """Speed (km/h, rejected frames marked, stale stretches shaded) and position over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t0 = float(track.t[0]) if len(track.t) else 0.0
    t = track.t - t0
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(9, 5.5))
    ax1.plot(t, track.speed_mps * 3.6, lw=1.2, label="speed (fresh)")
    bad = np.array([s != "fresh" for s in track.status], dtype=bool)
    if bad.any():
        ax1.plot(t[bad], np.zeros(int(bad.sum())), "x", color="C3", label="rejected frame")
    for a, b in track.stale:
        for ax in (ax1, ax2):
            ax.axvspan(a - t0, b - t0, color="0.85", lw=0)
    ax1.set_ylabel("speed (km/h)")
    ax1.legend(loc="upper right", fontsize=8)
    ax2.plot(t, track.position_m, lw=1.2, color="C1")
    ax2.set_ylabel(f"position (m, {track.final.position_source})")
    ax2.set_xlabel("time from the first speed frame (s); grey: stale")
    ax1.set_title(Path(track.path).name, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _print_text(info: dict[str, Any]) -> None:
    print(f"log          {info['path']}")
    print(f"dbc          {info['dbc']}")
    for kind, where in info["signals"].items():
        print(f"{kind:<12} {where}")
    for w in info["warnings"]:
        print(f"warning      {w}")
    if info["time"] is not None:
        print(f"time         {info['time']['text']}")
    msgs = ", ".join(f"{k} {v}" for k, v in list(info["messages"].items())[:8])
    print(f"messages     {msgs}")
    sp = info["speed_mps"]
    dur = info["duration_s"]
    if sp is None:
        print(f"speed        {info['speed_frames']} frames, none usable")
    else:
        print(
            f"speed        {info['speed_frames']} frames over {dur:.1f} s, "
            f"{sp['min']:.2f}..{sp['max']:.2f} m/s ({sp['min'] * 3.6:.1f}..{sp['max'] * 3.6:.1f} "
            f"km/h), mean {sp['mean']:.2f} m/s"
        )
    print(f"odometry     {info['position_m']:.1f} m (from {info['position_source']})")
    d = info["distance_m"]
    if d is not None:
        print(
            f"distance     {d['first']:.0f} m -> {d['last']:.0f} m "
            f"({d['last'] - d['first']:.0f} m by the distance signal)"
        )
    stale = info["stale"]
    total = sum(s["gap_s"] for s in stale)
    print(f"stale        {len(stale)} stretches, {total:.2f} s in all")
    t0 = info["start_s"] or 0.0
    for s in stale[:5]:
        print(
            f"  +{s['from_s'] - t0:.3f} s .. +{s['to_s'] - t0:.3f} s from the first speed frame "
            f"({s['gap_s']:.2f} s)"
        )
    if len(stale) > 5:
        print(f"  ... {len(stale) - 5} more")
    c = info["counters"]
    bad = {**c["implausible"], **c["undecodable"]}
    print(
        f"rejected     {sum(bad.values())}"
        + (": " + ", ".join(f"{k} {v}" for k, v in bad.items()) if bad else "")
    )
    if c["ignored"]:
        print(f"ignored      {c['ignored']} frames of other identifiers")
    for kind, by in c["senders"].items():
        chosen = c["chosen_senders"].get(kind)
        parts = [
            f"{sa}{' (used)' if sa == chosen or sa == '-' else ''}: {n['frames']} frames, "
            f"{n['valid']} valid"
            for sa, n in by.items()
        ]
        print(f"senders      {kind}: " + "; ".join(parts))
    if c["sender_switches"]:
        print(f"switches     {c['sender_switches']} (a silent sender replaced)")
    if c["last_problem"]:
        print(f"last problem {c['last_problem']}")
    if info.get("plot"):
        print(f"plot         {info['plot']}")
