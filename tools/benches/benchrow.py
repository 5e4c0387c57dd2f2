"""The one line every benchmark prints for tools/bench (imported by the bench_*.py scripts)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable


def row(
    name: str,
    value: float,
    unit: str,
    baseline: str | None = None,
    base: float | None = None,
    goal: str = "",
    larger: bool = True,
) -> None:
    """Print one JSON row. ``ratio`` is how many times better ``value`` is than ``base``:
    value / base when larger is better, base / value when smaller is (latencies)."""
    ratio = None
    if base and value:
        ratio = value / base if larger else base / value
    print(
        json.dumps(
            {
                "name": name,
                "value": value,
                "unit": unit,
                "baseline": baseline,
                "baseline_value": base,
                "ratio": ratio,
                "goal": goal,
            }
        ),
        flush=True,
    )


def best_rate(n: int, fn: Callable[[], object], repeat: int = 5, per: float = 1e3) -> float:
    """Items per second, in units of ``per`` (thousands by default), of the fastest of
    ``repeat`` runs of ``fn`` over ``n`` items."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n / best / per
