#!/usr/bin/env python3
"""A backlog drains, and a flood does not grow the wayside (issue 17).

Figures (one JSON line each, see tools/bench):
- drain: an outbox holding N alerts with real-size excerpts (512 samples: ~10 kB each as a JSON
  list) meets a `railfbg collect` process: alerts/s until the outbox is empty, goal >= 2000/s;
  baseline: plain zenoh puts of the same payloads to a subscriber process. Also the puts per
  stored alert (1.0 = not one resend) and the wire size of an alert, f32z against the list.
- flood: RSS of `railfbg collect` before, and at most during, FLOOD_S s of 60 kB junk from a
  peer as fast as zenoh takes it; goal: bounded (the intake queue is capped by bytes).

    BENCH_DRAIN_N=10000 BENCH_FLOOD_S=20 .venv/bin/python tools/benches/bench_alerts_drain.py
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench_alerts import RAILFBG, free_port, plain_baseline, zsession
from benchrow import row

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))

from alerts_helpers.edge import make_alert  # noqa: E402
from alerts_helpers.harness import Proc  # noqa: E402
from railfbg.alerts import Excerpt, LinkConfig, Outbox, Publisher, PublisherConfig  # noqa: E402

N = int(os.environ.get("BENCH_DRAIN_N", "10000"))
FLOOD_S = float(os.environ.get("BENCH_FLOOD_S", "20"))


def rss_mib(pid: int) -> float:
    """Resident set size of a process (MiB), from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def collector(tmp: Path, port: int) -> Proc:
    argv = [*RAILFBG, "collect", "--db", str(tmp / "w.db"), "--insecure"]
    proc = Proc([*argv, "--listen", f"tcp/127.0.0.1:{port}"], "collector")
    proc.wait_line("railfbg collect:", 30, stream="err")
    return proc


def real_alerts(n: int) -> list:  # type: ignore[type-arg]
    # Acceleration as the engine gives it: full float64 digits, ~19 characters a sample in a
    # JSON list (so ~10 kB an alert, as the issue measured).
    rng = random.Random(17)
    samples = tuple(
        9.81 * math.sin(i / 7.0) * math.exp(-i / 300) + rng.gauss(0.0, 0.3) for i in range(512)
    )
    out = []
    for i in range(n):
        a = make_alert("f1", "v1", "drain", i)
        out.append(dataclasses.replace(a, excerpt=Excerpt(1000.0, a.excerpt.t0_ns, samples)))
    return out


def drain(tmp: Path) -> None:
    alerts = real_alerts(N)
    wire = len(alerts[0].to_json())
    as_list = len(json.dumps(alerts[0].to_dict(), separators=(",", ":")))
    ob = Outbox(tmp / "o.db", capacity=N + 10)
    for i in range(0, N, 500):
        ob.add(alerts[i : i + 500])
    ob.close()
    port = free_port()
    proc = collector(tmp, port)
    try:
        pub = Publisher(
            PublisherConfig(
                "f1", "v1", tmp / "o.db", link=LinkConfig(connect=[f"tcp/127.0.0.1:{port}"]),
                outbox_capacity=N + 10, resend_interval_s=1.0,
            )
        )  # fmt: skip
        t0 = time.perf_counter()
        ok = pub.flush(120)
        dt = time.perf_counter() - t0
        c = pub.counters
        puts = c.published + c.resent
        pub.close()
    finally:
        proc.stop()
    stored = json.loads([x for x in proc.out if x.startswith("{")][-1])["stored"]
    rate = N / dt if ok else 0.0
    base_rate, _ = plain_baseline(min(N, 5000), alerts[0].to_json())
    row(f"drain {N} alerts of 512 samples (outbox -> collect -> ack)", rate, "alerts/s",
        "plain zenoh puts, same payload", base_rate, ">= 2000/s")  # fmt: skip
    row("puts per stored alert while draining", puts / max(stored, 1), "puts/alert",
        None, None, "1.0 = no resend", larger=False)  # fmt: skip
    row("alert on the wire, f32z excerpt vs JSON list", wire, "bytes", "JSON list (v2)",
        as_list, "smaller", larger=False)  # fmt: skip


def flood(tmp: Path) -> None:
    port = free_port()
    proc = collector(tmp, port)
    junk = (b"[" * 30_000 + b"x" * 30_000)[:60_000]
    sent = 0
    peak = before = rss_mib(proc.p.pid)
    try:
        s = zsession(f"tcp/127.0.0.1:{port}")
        pub = s.declare_publisher("railfbg/alert/f1/v1/left")
        end = time.monotonic() + FLOOD_S
        stop = threading.Event()

        def watch() -> None:
            nonlocal peak
            while not stop.wait(0.2):
                peak = max(peak, rss_mib(proc.p.pid))

        w = threading.Thread(target=watch, daemon=True)
        w.start()
        while time.monotonic() < end:
            for _ in range(100):
                pub.put(junk)
            sent += 100
        time.sleep(1.0)
        stop.set()
        w.join()
        after = rss_mib(proc.p.pid)
        replies = list(s.get("railfbg/stats/collector/wayside", timeout=5))
        stats = json.loads(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok else {}
        s.close()  # type: ignore[no-untyped-call]
    finally:
        proc.stop()
    rej = stats.get("rejected", {})
    print(
        f"flood: {sent} x 60 kB in {FLOOD_S:.0f} s; collector received {stats.get('received')}, "
        f"rejected {rej}; RSS {before:.0f} MiB before, peak {peak:.0f}, after {after:.0f}",
        file=sys.stderr,
    )
    row(f"collector RSS peak during a {FLOOD_S:.0f} s flood of 60 kB junk", peak, "MiB",
        "RSS before the flood", before, "bounded (issue: 94 -> 506 MB)", larger=False)  # fmt: skip


def main() -> int:
    with tempfile.TemporaryDirectory() as d:
        drain(Path(d) / "drain")
    with tempfile.TemporaryDirectory() as d:
        flood(Path(d))
    return 0


if __name__ == "__main__":
    sys.exit(main())
