#!/usr/bin/env python3
"""The whole on-board chain: latency from a break to the wayside, replay speed, faults.

Figures (one JSON line each, see tools/bench):
- Latency: a simulated trip with a rail break every 60 m (alternating rails), played by the
  simulated interrogator over UDP loopback at 1 MS/s in real time with CAN speed, through
  engine -> detector -> outbox -> zenoh -> a wayside collector in this process. Per break: the
  time from the wheel reaching it (the interrogator's sample clock) to the collector's ack of
  the first alert about it arriving back at the edge (stored and acknowledged: the early alert
  when one was sent), p50 and p99, against the goal "the filters' delay + 50 ms" (the
  decimator's and the db3 cascade's delays); and the same to the concluding (final) alert. The
  first is also given from the datagram that carried the impact going out (wall clock): the
  trip clock counts the simulated interrogator's own lag on a loaded machine as the car's.
- CPU: the car's, per axle box: the engine's threads and the pipeline thread (detectors, alerts
  into the outbox), over the trip's signal time.
- Replay: the same kind of trip written as a capture, replayed by ``railfbg replay`` at max pace
  (engine + both detectors): x real time (goal >= 20x), against the Python way of the same chain
  (read_capture, Converter, Decimator, WaveletCascade, Detector in a loop).
- Faults: the same trip with 1 % loss, reordering and duplication injected: every fault counted,
  and the detections where no datagram was lost within 5 m are the clean run's.

``--quick`` shortens the trips (CI smoke); BENCH_EDGE_LENGTH sets the latency trip (m).
"""

from __future__ import annotations

import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from benchrow import row

from railfbg.alerts.collector import Collector, CollectorConfig
from railfbg.alerts.link import LinkConfig
from railfbg.edge.config import AlertsSection, EdgeConfig, InterrogatorSection
from railfbg.edge.pipeline import outcomes
from railfbg.edge.runtime import JsonLog, Runtime
from railfbg.sim.interrogator import InterrogatorModel
from railfbg.testbed.interrogator_sim import play
from railfbg.testbed.trip import Trip, TripItem
from railfbg.vehicle.config import VehicleConfig

QUICK = "--quick" in sys.argv
LENGTH = float(os.environ.get("BENCH_EDGE_LENGTH", "300" if QUICK else "900"))
SPEED = 20.0


def break_trip(length: float, seed: int = 11) -> Trip:
    items = tuple(
        TripItem("break", x, "left" if i % 2 == 0 else "right", gap=0.05)
        for i, x in enumerate(np.arange(60.0, length - 20.0, 60.0))
    )
    return Trip(length=length, speed=SPEED, items=items, seed=seed)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def live(
    trip: Trip, work: Path, **faults: float
) -> tuple[Runtime, object, dict[str, float], object, float]:
    model = InterrogatorModel(seed=trip.interrogator_seed)
    cal = work / "cal.json"
    model.calibration().save(cal)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    db = work / f"wayside-{time.monotonic_ns()}.sqlite"
    collector = Collector(CollectorConfig(db_path=db, link=LinkConfig(listen=[endpoint])))
    channel = f"bench-edge-{os.getpid()}-{time.monotonic_ns()}"
    cfg = EdgeConfig(
        fleet="bench",
        vehicle="car",
        interrogator=InterrogatorSection(source="udp://127.0.0.1:0", calibration=cal),
        alerts=AlertsSection(
            outbox=work / f"outbox-{time.monotonic_ns()}.sqlite",
            link=LinkConfig(connect=[endpoint]),
        ),
        vehicle_bus=VehicleConfig(interface="virtual", channel=channel, stale_s=1.0, clock="bus"),
    )
    rt = Runtime(cfg, log=JsonLog(open(os.devnull, "w")))  # noqa: SIM115
    acked: dict[str, float] = {}
    sent_at: dict[int, float] = {}
    rt.start()
    assert rt.engine is not None and rt.publisher is not None
    rt.publisher.on_ack = lambda ids: acked.update({i: time.time() for i in ids})
    out: dict[str, object] = {}

    def player() -> None:
        try:
            out["report"] = play(
                trip,
                to=f"udp://{rt.engine.info.local_addr}",  # type: ignore[union-attr]
                can=f"virtual:{channel}",
                model=model,
                samples_per_datagram=1000,
                on_datagram=sent_at.__setitem__,
                **faults,
            )
        finally:
            time.sleep(0.5)
            rt.stop_event.set()

    th = threading.Thread(target=player, daemon=True)
    th.start()
    # The car's Python side (pipeline, both detectors, alerts into the outbox) runs in this
    # thread: its CPU time, with the engine's threads', is what the car spends on the trip.
    cpu0 = time.thread_time()
    report = rt.run(drain_s=10.0)
    consumer_cpu = time.thread_time() - cpu0
    th.join(30)
    time.sleep(0.3)
    collector.close()
    out["sent_at"] = sent_at
    return rt, report, acked, out, consumer_cpu


def main() -> None:
    work = Path(tempfile.mkdtemp(prefix="bench-edge-"))
    trip = break_trip(LENGTH)
    rt, report, acked, out, consumer_cpu = live(trip, work)
    played: Any = out["report"]
    sent_at: dict[int, float] = out["sent_at"]  # type: ignore[assignment]
    t0 = played.t0_ns / 1e9
    lat, final_lat, lat_dgram = [], [], []
    found = early_sent = 0
    dets = report.detections  # type: ignore[attr-defined]
    for it in trip.items:
        t_meet = t0 + it.position / trip.speed
        near = [
            d
            for d in dets
            if d.side == it.rail and abs(d.alert.position.odometer_m - it.position) < 3.0
        ]
        standing = [d for d in outcomes(near) if d.alert.kind == "break"]
        if not standing:
            continue
        found += 1
        firsts = [acked[d.alert.id] for d in near if d.alert.id in acked]
        early_sent += any(d.alert.stage == "early" for d in near)
        if firsts:
            lat.append(min(firsts) - t_meet)
            seq = round(it.position / trip.speed * played.sample_rate_hz)
            sent = sent_at.get(seq // played.samples_per_datagram)
            if sent is not None:
                lat_dgram.append(min(firsts) - sent)
        if standing[0].alert.id in acked:
            final_lat.append(acked[standing[0].alert.id] - t_meet)
    fc = rt.pipeline.detector.features
    dec = rt.engine.info.decimator_delay / rt.engine.info.fs_out  # type: ignore[union-attr]
    cascade = max(rt.engine.info.cascade_delays) / fc.fs  # type: ignore[union-attr]
    budget = dec + cascade + 0.05
    goal = f"<= {budget * 1e3:.0f} (filters {1e3 * (dec + cascade):.0f} + 50)"
    n = len(trip.items)
    row("edge: breaks found on the live trip", 100.0 * found / n, "%", goal="100")
    row("edge: breaks with an early alert", 100.0 * early_sent / n, "%", goal="100")
    if lat:
        for q in (50, 99):
            row(f"edge: break -> first alert stored+acked at wayside, p{q}",
                float(np.percentile(lat, q)) * 1e3, "ms", goal=goal, larger=False)  # fmt: skip
    if lat_dgram:
        for q in (50, 99):
            row(f"edge: impact's datagram sent -> first alert acked at wayside, p{q}",
                float(np.percentile(lat_dgram, q)) * 1e3, "ms", goal=goal, larger=False)  # fmt: skip
    if final_lat:
        row("edge: break -> concluding alert stored+acked, p99",
            float(np.percentile(final_lat, 99)) * 1e3, "ms")  # fmt: skip
    withdrawn = sum(d.alert.stage == "withdrawn" for d in dets)
    row("edge: early alerts withdrawn on the trip (breaks only)", float(withdrawn), "alerts",
        goal="0", larger=False)  # fmt: skip
    eng = report.engine  # type: ignore[attr-defined]
    cpu = ((eng["cpu_acquire_ns"] or 0) + (eng["cpu_dsp_ns"] or 0)) / 1e9
    dur = played.samples / played.sample_rate_hz
    row("edge: engine CPU during the live trip", 100.0 * cpu / dur, "% of a core", goal="<= 25",
        larger=False)  # fmt: skip
    boxes = len(rt.pipeline.columns)
    row("edge: car CPU per axle box (engine threads + pipeline thread)",
        100.0 * (cpu + consumer_cpu) / boxes / dur, "% of a core", larger=False)  # fmt: skip
    row("edge: pipeline thread CPU per axle box (detector, alerts)",
        100.0 * consumer_cpu / boxes / dur, "% of a core", larger=False)  # fmt: skip

    replay(work)

    # Faults: 1 % each of loss, reordering, duplication.
    _, rep2, _, out2, _ = live(trip, work, loss=0.01, reorder=0.01, duplicate=0.01)
    played2: Any = out2["report"]
    e2 = rep2.engine  # type: ignore[attr-defined]
    pr = played2
    counted = (
        e2["gap_datagrams"] == pr.lost  # type: ignore[attr-defined]
        and e2["duplicates"] == pr.duplicated  # type: ignore[attr-defined]
        and e2["reordered"] + e2["late"] >= pr.reordered  # type: ignore[attr-defined]
    )
    row("edge: faults injected (loss+reorder+dup, 1 % each) counted exactly", float(counted),
        "1 = yes", goal="1")  # fmt: skip
    clean = {(d.side, round(d.alert.position.odometer_m)) for d in outcomes(report.detections)}  # type: ignore[attr-defined]
    faulty = {(d.side, round(d.alert.position.odometer_m)) for d in outcomes(rep2.detections)}  # type: ignore[attr-defined]
    same = len(clean & faulty) / max(len(clean), 1)
    row("edge: detections kept under 1 % faults", 100.0 * same, "% of the clean run's", goal="100")


def replay(work: Path) -> None:
    """Whole chain at max pace on a capture against the same chain in Python."""
    from railfbg.detect import Detector
    from railfbg.dsp import Chain
    from railfbg.ingest import read_capture, write_capture

    seconds = 2.0 if QUICK else 6.0
    n = int(seconds * 1_000_000)
    model = InterrogatorModel(seed=1)
    rng = np.random.default_rng(0)
    acc = np.repeat(rng.normal(0, 3.0, (n // 1000 + 1, 6)), 1000, axis=0)[:n]
    counts = model.synthesizer(seed=2).counts(np.ascontiguousarray(acc), np.zeros(n))
    cal = model.calibration()
    cal_path = work / "replay-cal.json"
    cal.save(cal_path)
    cap = work / "replay.rfbg"
    write_capture(cap, counts, cal.layout(), samples_per_frame=1000, t0_ns=1_700_000_000 * 10**9)
    del counts
    import subprocess

    t = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "railfbg.cli", "replay", str(cap), "--calibration", str(cal_path),
         "--speed", "20", "--json"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    wall_cli = time.perf_counter() - t
    import json

    inner = json.loads(r.stdout)
    x_rt = inner["signal_s"] / inner["wall_s"]
    # The Python way: read the capture, a Chain per column, the detector per side.
    det = Detector.load()
    t = time.perf_counter()
    capture = read_capture(cap)
    for col in (2, 5):
        chain = Chain(cal, column=col, fs_out=1000.0)
        blk = chain.process(capture.counts)
        det.detect(blk.acceleration, 1000.0, speed=20.0)
    wall_py = time.perf_counter() - t
    row("edge: replay, engine + detectors (railfbg replay)", x_rt, "x real time",
        "read_capture + Chain + Detector", seconds / wall_py, ">= 20")  # fmt: skip
    row("edge: replay command incl. start-up", seconds / wall_cli, "x real time")


if __name__ == "__main__":
    main()
