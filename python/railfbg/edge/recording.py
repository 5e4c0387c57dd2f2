"""``railfbg record``: write a capture file from the live interrogator stream.

The recorder is the engine's acquisition side without the DSP (crates/engine record.rs): a Rust
thread receives datagrams in batches, checks and reorders them, and a second one writes them to
the capture verbatim, so it keeps up at 1 MS/s whatever Python does. Ctrl-C (SIGINT), SIGTERM
(a supervisor's stop) or ``--duration-s`` ends it with a valid file; the fault counters are printed
at the end. The recorder installs its own handlers for both signals, so it also stops when it was
started with SIGINT ignored (a background job of a shell without job control).
"""

from __future__ import annotations

import argparse
import math
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from railfbg import _core


@dataclass(frozen=True)
class RecordResult:
    """What a recording did.

    Attributes:
        path: the capture written.
        seconds: wall time recorded, s.
        counters: the recorder's final counters (see ``railfbg.edge.engine.EngineCounters``).
    """

    path: Path
    seconds: float
    counters: dict[str, Any]


@contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set ``stop`` while inside; the previous handlers come back after.
    Off the main thread (where Python cannot install handlers) KeyboardInterrupt still ends
    the recording."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    sigs = (signal.SIGINT, signal.SIGTERM)
    before = {s: signal.getsignal(s) for s in sigs}
    for s in sigs:
        signal.signal(s, lambda *_: stop.set())
    try:
        yield
    finally:
        for s, h in before.items():
            # None: a handler Python did not install and cannot put back; the default then.
            signal.signal(s, signal.SIG_DFL if h is None else h)


def record(
    source: str,
    path: Path,
    seconds: float | None = None,
    jitter_datagrams: int = 16,
    on_start: Any = None,
) -> RecordResult:
    """Record ``source`` (``udp://host:port``) into ``path`` for ``seconds`` (None: until
    SIGINT or SIGTERM). ``on_start``, if given, is called with the bound ``host:port``."""
    stop = threading.Event()
    with _stop_on_signals(stop):
        rec = _core.Recorder(source, str(path), jitter_datagrams=jitter_datagrams)
        t0 = time.monotonic()
        try:
            if on_start is not None:
                on_start(rec.local_addr)
            while seconds is None or time.monotonic() - t0 < seconds:
                left = 0.2 if seconds is None else min(0.2, seconds - (time.monotonic() - t0))
                if stop.wait(max(left, 0.0)):
                    break
        except KeyboardInterrupt:
            pass
        finally:
            counters = rec.stop()
    return RecordResult(path, time.monotonic() - t0, counters)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``record`` to the ``railfbg`` parser."""
    p = sub.add_parser(
        "record",
        help="write a capture file from the live interrogator stream (UDP)",
        description=(
            "Receive interrogator datagrams on udp://HOST:PORT and write them, in sequence "
            "order and byte for byte, to a capture file. Damaged datagrams are skipped and "
            "counted; gaps stay gaps (the sequence numbers show them). Ctrl-C or SIGTERM ends the "
            "recording with a valid file."
        ),
    )
    p.add_argument("source", help="udp://HOST:PORT to listen on, e.g. udp://0.0.0.0:5600")
    p.add_argument("-o", "--output", type=Path, help="capture file to write (.rfbg; required)")
    p.set_defaults(required_output=True)
    p.add_argument("--out", type=Path, dest="output", help=argparse.SUPPRESS)
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--seconds", type=float, dest="duration_s", help=argparse.SUPPRESS)
    p.add_argument(
        "--jitter", type=int, default=16, help="datagrams held to restore order (default 16)"
    )
    p.set_defaults(handler=_record)


def _record(args: argparse.Namespace) -> int:
    from railfbg.errors import CommandError, UsageError

    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise UsageError(f"--duration-s must be a positive number, not {args.duration_s}")
    if not str(args.source).startswith("udp://"):
        raise CommandError(f"source must be udp://HOST:PORT, not {args.source!r}")
    if args.jitter < 1:
        raise UsageError(f"--jitter must be at least 1, not {args.jitter}")

    def started(addr: str | None) -> None:
        until = f" for {args.duration_s:g} s" if args.duration_s else " until Ctrl-C"
        print(f"recording udp://{addr} -> {args.output}{until}", flush=True)

    try:
        r = record(args.source, args.output, args.duration_s, args.jitter, on_start=started)
    except (OSError, ValueError, _core.EngineError) as exc:
        raise CommandError(str(exc)) from None
    c = r.counters
    size = args.output.stat().st_size if args.output.exists() else 0
    bad = ", ".join(f"{k} {v}" for k, v in c["malformed"].items() if v) or "none"
    print(f"wrote        {args.output} ({size / 1e6:.1f} MB, {c['frames_written']} frames)")
    print(
        f"received     {c['datagrams']} datagrams, {c['bytes'] / 1e6:.1f} MB in {r.seconds:.1f} s"
    )
    print(f"malformed    {bad}" + (f" (last: {c['last_error']})" if c["last_error"] else ""))
    print(
        f"sequence     {c['gaps']} gaps ({c['gap_datagrams']} datagrams missing), "
        f"{c['reordered']} reordered, {c['duplicates']} duplicates, {c['late']} late"
    )
    print(
        f"dropped      {c['queue_drops']} (writer queue full); socket buffer "
        f"{c['socket_buffer_bytes'] / 2**20:.1f} MiB granted"
    )
    return 0
