#!/usr/bin/env python3
"""Track-map lookups, one core, against a plain scan of the same sites in the same run.

Figures (one JSON line each, see tools/bench), in thousands of lookups per second on a map of
5000 sites over 400 km (a joint every 80 m, both rails) and 2000 coverage stretches:
- ``TrackMap.near`` (the matching a run does for every candidate: a bisection of the sites
  sorted by chainage) vs a Python scan of every site (what it did before);
- ``passes_at`` (vigilance: how many runs passed a place) on the same map;
- ``observe``: one 400 km run's 5000 candidates (half at known sites, half new) into it.

A car meets a candidate every few metres (a few per second); the goal is ten thousand times
that, so that replaying a day's run offline is quick too.
"""

from __future__ import annotations

import time

import numpy as np
from benchrow import best_rate, row

from railfbg.detect import Site, TrackMap
from railfbg.detect.trackmap import Observation, same_rail

N_SITES = 5000
LINE_M = 400_000.0
GOAL = ">= 30 k lookups/s"


def main() -> None:
    rng = np.random.default_rng(0)
    xs = np.sort(rng.uniform(0.0, LINE_M, N_SITES))
    tm = TrackMap(
        (
            Site(float(x), "left" if k % 2 else "right", "bolted_joint", "asset")
            for k, x in enumerate(xs)
        ),
        max_sites=N_SITES,
    )
    for k in range(2000):
        lo = LINE_M * k / 2000
        tm.coverage.setdefault("left", []).append((lo, lo + LINE_M / 2000, 1 + k % 5))
    q = rng.uniform(0.0, LINE_M, 2000)

    def indexed() -> None:
        for x in q:
            tm.near(float(x), "left")

    def scan() -> None:
        for x in q:
            best = None
            for s in tm.sites:
                d = abs(s.chainage_m - x)
                inside = d <= tm.tolerance_m and same_rail("left", s.rail)
                if inside and (best is None or d < abs(best.chainage_m - x)):
                    best = s

    def passes() -> None:
        for x in q:
            tm.passes_at(float(x), "left")

    fast, slow = best_rate(q.size, indexed), best_rate(q.size, scan, repeat=2)
    row("trackmap near, 5000 sites", fast, "k lookups/s", "Python scan of every site", slow, GOAL)
    row("trackmap passes_at, 2000 stretches", best_rate(q.size, passes), "k lookups/s", goal=GOAL)
    obs = [
        Observation(float(x + (0.3 if k % 2 else 50.0)), np.zeros(4), "none", "left", 20.0)
        for k, x in enumerate(xs)
    ]
    t0 = time.perf_counter()
    tm.observe(obs, (0.0, LINE_M), rails="left")
    row(
        "trackmap observe, a 400 km run", time.perf_counter() - t0, "s", goal="<= 1 s", larger=False
    )


if __name__ == "__main__":
    main()
