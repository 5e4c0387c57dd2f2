#!/usr/bin/env python3
"""The simulated interrogator: forward model, trip simulation and the real-time player.

Rows (one JSON line each, see tools/bench):
- forward model, 2 sets (16 channels): the Rust synthesizer (``InterrogatorModel.synthesizer``,
  65536-sample blocks into a reused ``out=``) vs numpy ``InterrogatorModel.counts`` on the same
  blocks, M samples/s, best of 5, same run;
- trip simulation, both wheels, one 100 m section at 15.65 m/s: trip seconds per wall second
  (the player needs >= 1 from its one worker process);
- the player at max pace (250 and 1000 samples per datagram) to a loopback socket (nobody reads it: the kernel drops what overflows,
  the sender does not notice), simulator time excluded: M samples/s;
- the player in real time for BENCH_INTERROGATOR_SECONDS (default 5) of trip: achieved rate,
  largest lag behind the clock, and CPU of the player process and of its simulator worker as %
  of one core.
"""

from __future__ import annotations

import os
import resource
import socket
import time

import numpy as np
from benchrow import row

from railfbg.sim.interrogator import InterrogatorModel
from railfbg.testbed.interrogator_sim import play
from railfbg.testbed.trip import Trip, section_plans, simulate_section

BLOCK = 65536
SECONDS = float(os.environ.get("BENCH_INTERROGATOR_SECONDS", "5"))


def accel(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    t = np.arange(n) / 1e6
    a = rng.normal(0.0, 3.0, (n, 6))
    a[:, [2, 5]] += 30.0 * np.sin(2 * np.pi * 310 * t)[:, None]
    return a


def forward_model() -> None:
    model = InterrogatorModel(seed=1)
    n = 16 * BLOCK
    a = accel(n)
    blocks = [np.ascontiguousarray(a[i : i + BLOCK]) for i in range(0, n, BLOCK)]
    synth = model.synthesizer(seed=2)
    out = np.zeros((BLOCK, model.n_channels), dtype=np.uint16)

    def ours() -> None:
        for b in blocks:
            synth.counts(b, 0.0, out=out)

    def numpy_way() -> None:
        for k, b in enumerate(blocks):
            model.counts(b, 0.0, rng=k)

    best = {}
    for name, fn in (("ours", ours), ("numpy", numpy_way)):
        t = float("inf")
        for _ in range(5 if name == "ours" else 3):
            t0 = time.perf_counter()
            fn()
            t = min(t, time.perf_counter() - t0)
        best[name] = n / t / 1e6
    row(
        "interrogator forward model, 16 channels (Rust synthesizer)",
        best["ours"],
        "M samples/s",
        "numpy InterrogatorModel.counts",
        best["numpy"],
        goal=">= 4 M samples/s (1 MS/s in <= 25 % of a core)",
    )


def trip_simulation() -> None:
    trip = Trip(length=400.0, seed=3)
    plan = section_plans(trip)[1]
    simulate_section(trip, "left", section_plans(Trip(length=10.0))[0])  # JIT warm-up
    t0 = time.perf_counter()
    for rail in ("left", "right"):
        simulate_section(trip, rail, plan)
    wall = time.perf_counter() - t0
    trip_s = (plan.end - plan.begin) / trip.sim_rate
    row(
        "trip simulation, both wheels, 100 m sections (12.5 kHz)",
        trip_s / wall,
        "trip s per wall s",
        goal=">= 1 (one worker keeps up with real time); >= 2 for headroom",
    )


def player() -> None:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    to = f"udp://127.0.0.1:{sink.getsockname()[1]}"
    trip = Trip(length=60.0, seed=1)
    for spd in (250, 1000):
        r = play(trip, to, max_pace=True, samples_per_datagram=spd, workers=0)
        rate = r.samples / max(r.wall_s - r.sim_wait_s, 1e-9) / 1e6
        row(
            f"player at max pace ({spd} samples/datagram, simulator excluded)",
            rate,
            "M samples/s",
            goal=">= 2 (twice real time)",
        )
    length = 15.65 * SECONDS
    cpu0 = time.process_time()
    kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # Sections shorter than the trip, so the simulator runs ahead in its worker process.
    trip = Trip(length=length, seed=2, section_length=min(100.0, length / 3))
    r = play(trip, to, samples_per_datagram=250, workers=1)
    cpu = time.process_time() - cpu0
    kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    kids = (kids1.ru_utime + kids1.ru_stime) - (kids0.ru_utime + kids0.ru_stime)
    sink.close()
    row("player in real time: achieved rate", r.achieved_rate_hz / 1e6, "M samples/s", goal="1.0")
    row(
        "player in real time: largest lag behind the clock",
        r.max_lag_s * 1e3,
        "ms",
        goal="< 10 ms",
        larger=False,
    )
    row(
        "player in real time: player process CPU",
        100 * cpu / r.wall_s,
        "% of a core",
        goal="<= 50 %",
        larger=False,
    )
    row(
        "player in real time: simulator worker CPU (start-up included)",
        100 * kids / r.wall_s,
        "% of a core",
        goal="<= 50 %",
        larger=False,
    )


if __name__ == "__main__":
    forward_model()
    trip_simulation()
    player()
