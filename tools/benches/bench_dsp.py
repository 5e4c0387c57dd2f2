#!/usr/bin/env python3
"""DSP speed through Python, one core, against the numpy/scipy/pywt way in the same run.

Figures (one JSON line each, see tools/bench), all in millions of input samples per second:
- Decimator 1 MS/s -> 1 kHz vs scipy.signal.resample_poly(x, 1, 1000) (its own Kaiser design)
  and vs scipy.signal.upfirdn chained over the very same stages and taps;
- Decimator 1 MS/s -> 256 Hz vs resample_poly(x, 4, 15625);
- WaveletCascade db3, 4 levels, thresholds vs pywt.swt(norm=False, trim_approx=True) + eq. 19
  by pywt.threshold(..., "hard") and np.abs;
- WaveletPyramid db3, 4 levels vs pywt.wavedec(mode="zero");
- the ring's multi-threaded stress test (cargo, release) with RAILFBG_STRESS_ITEMS items
  (default 300 M) pushed through with random chunk sizes, every one checked once and in order.

Ours are fed 65536-sample blocks (each result kept until the next arrives, as a streaming
consumer does; the cascade also with ``out=``, writing into one caller-owned block); the
baselines get the whole signal in one call.
BENCH_DSP_SECONDS sets the signal length in seconds at 1 MS/s (default 2);
BENCH_DSP_RING=0 skips the ring run.
"""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import pywt
from benchrow import best_rate as _best_rate
from benchrow import row
from scipy import signal

from railfbg.dsp import Decimator, WaveletCascade, WaveletPyramid

ROOT = Path(__file__).resolve().parents[2]
SECONDS = float(os.environ.get("BENCH_DSP_SECONDS", "2"))
# Ours run as a stream of 65536-sample blocks (65 ms at 1 MS/s), the way the engine feeds them;
# the scipy/pywt baselines get the whole signal in one call, which favours them.
BLOCK = 65536
# Rates here are millions of input samples per second.
best_rate = partial(_best_rate, per=1e6)


def stream(process: Callable[[np.ndarray], object], x: np.ndarray) -> object:
    """Feed ``x`` block by block, keeping only the last result, as a streaming consumer does."""
    last: object = None
    for i in range(0, x.size, BLOCK):
        last = process(x[i : i + BLOCK])
    return last


def decimator_rows(x: np.ndarray) -> None:
    d = Decimator(1e6, 1e3)

    def ours() -> object:
        d.reset()
        return stream(d.process, x)

    def upfirdn_chain() -> object:
        y = x
        for up, down, taps in d.stages:
            y = signal.upfirdn(taps, y, up, down)
        return y

    rate = best_rate(x.size, ours)
    base = best_rate(x.size, lambda: signal.resample_poly(x, 1, 1000), repeat=3)
    goal = ">= 300 M samples/s/core and >= 10x resample_poly"
    row("decimate 1MS/s->1kHz", rate, "M samples/s", "scipy resample_poly(1, 1000)", base, goal)
    same = best_rate(x.size, upfirdn_chain, repeat=3)
    row("decimate 1MS/s->1kHz", rate, "M samples/s", "scipy upfirdn, same taps", same, "")

    d256 = Decimator(1e6, 256.0)

    def ours256() -> object:
        d256.reset()
        return stream(d256.process, x)

    rate = best_rate(x.size, ours256)
    base = best_rate(x.size, lambda: signal.resample_poly(x, 4, 15625), repeat=3)
    row("decimate 1MS/s->256Hz", rate, "M samples/s", "scipy resample_poly(4, 15625)", base, goal)


def cascade_rows(x: np.ndarray) -> None:
    c = WaveletCascade("db3", 4)
    thresholds = c.thresholds

    def ours() -> object:
        c.reset()
        return stream(c.process, x)

    def pywt_way() -> object:
        coeffs = pywt.swt(x, "db3", level=4, norm=False, trim_approx=True)
        return [np.abs(pywt.threshold(coeffs[-j], thresholds[j - 1], "hard")) for j in range(1, 5)]

    out = c.empty_block(BLOCK)

    def ours_out() -> object:
        # The caller's own block, written in place (the last, shorter block gets new arrays).
        c.reset()
        last: object = None
        for i in range(0, x.size, BLOCK):
            chunk = x[i : i + BLOCK]
            last = c.process(chunk, out=out if chunk.size == BLOCK else None)
        return last

    rate = best_rate(x.size, ours)
    base = best_rate(x.size, pywt_way, repeat=3)
    goal = ">= 100 M samples/s/core"
    row("cascade db3 x4 + thresholds", rate, "M samples/s", "pywt.swt + threshold", base, goal)
    rate = best_rate(x.size, ours_out)
    row(
        "cascade db3 x4 + thresholds, out=",
        rate,
        "M samples/s",
        "pywt.swt + threshold",
        base,
        goal,
    )

    p = WaveletPyramid("db3", 4)

    def pyramid() -> object:
        p.reset()
        return stream(p.process, x)

    rate = best_rate(x.size, pyramid)
    base = best_rate(x.size, lambda: pywt.wavedec(x, "db3", mode="zero", level=4), repeat=3)
    row("pyramid db3 x4", rate, "M samples/s", "pywt.wavedec", base, "")


def ring_row() -> None:
    items = int(os.environ.get("RAILFBG_STRESS_ITEMS", "300000000"))
    env = dict(os.environ, RAILFBG_STRESS_ITEMS=str(items))
    cmd = ["cargo", "test", "-q", "-p", "railfbg-ring", "--release", "--test", "stress"]
    subprocess.run([*cmd, "--no-run"], cwd=ROOT, check=True, capture_output=True)
    t0 = time.perf_counter()
    cmd += ["--", "sequence_numbers_arrive_once_in_order"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    ok = proc.returncode == 0
    row(
        f"ring stress, {items / 1e6:g} M u64 items, 2 threads",
        items / wall / 1e6 if ok else float("nan"),
        "M items/s" if ok else "FAILED",
        "",
        float("nan"),
        "every item once and in order",
    )


def main() -> None:
    rng = np.random.default_rng(0)
    n = int(SECONDS * 1e6)
    x = rng.standard_normal(n)
    decimator_rows(x)
    cascade_rows(x)
    if os.environ.get("BENCH_DSP_RING", "1") != "0":
        ring_row()


if __name__ == "__main__":
    main()
