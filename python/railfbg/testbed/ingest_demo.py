"""``railfbg ingest-demo``: synthesise a short capture, ingest it and show what came out.

The capture is what the interrogator would record on a freight car at 1 MS/s: running vibration on
both axle boxes, a few wheel impacts on the vertical axes, a slow temperature drift. One frame is
dropped and one is corrupted on the way, so the reader's gap and damage handling shows too.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from railfbg.ingest.capture import CaptureReader, CaptureWriter, encode_frame
from railfbg.ingest.convert import Converter
from railfbg.sim.interrogator import InterrogatorModel

AXES = ("left x", "left y", "left z", "right x", "right y", "right z")


def synthetic_acceleration(n: int, fs: float, seed: int = 0) -> npt.NDArray[np.float64]:
    """Axle-box acceleration float64[n, 6] (m/s^2): broadband running vibration, a wheel
    rotation harmonic and three impacts (half-sine, 2 ms) on the vertical axes."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    a = np.zeros((n, 6))
    for col in range(6):
        # Band-limited running vibration: a sum of random-phase modes below 500 Hz.
        f = rng.uniform(5, 500, 24)
        ph = rng.uniform(0, 2 * np.pi, 24)
        amp = (2.0 if col % 3 == 2 else 0.8) / np.sqrt(1 + (f / 80) ** 2)
        a[:, col] = (amp[None, :] * np.sin(2 * np.pi * f[None, :] * t[:, None] + ph)).sum(1)
    a[:, [2, 5]] += 3.0 * np.sin(2 * np.pi * 10.3 * t)[:, None]  # wheel rotation, 15.65 m/s
    width = int(0.002 * fs)
    pulse = np.sin(np.linspace(0, np.pi, width))
    for at, side, peak in ((0.12, 2, 60.0), (0.31, 5, 90.0), (0.41, 2, 40.0)):
        k = int(at * fs)
        if k + width <= n:
            a[k : k + width, side] += peak * pulse
    return a


@dataclass
class DemoResult:
    capture: Path
    samples: int
    stats: dict[str, int]
    errors: list[tuple[int, str]]
    rms_error: npt.NDArray[np.float64]
    predicted: npt.NDArray[np.float64]
    invalid: int
    seconds: float
    plot: Path | None


def run(
    out_dir: Path,
    *,
    duration_s: float = 0.5,
    seed: int = 0,
    plot: bool = True,
    samples_per_frame: int = 250,
) -> DemoResult:
    fs = 1_000_000
    n = int(duration_s * fs)
    model = InterrogatorModel(seed=seed)
    accel = synthetic_acceleration(n, fs, seed)
    temperature = np.linspace(0.0, 2.0, n)  # K: a slow drift the reference gratings cancel
    counts = model.counts(accel, temperature, rng=seed + 1)
    cal = model.calibration()
    layout = cal.layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "ingest-demo.rfbg"
    cal.save(out_dir / "ingest-demo-calibration.json")

    # Record frame by frame, dropping one frame and corrupting another in transit.
    t0 = time.time_ns()
    n_frames = -(-n // samples_per_frame)
    dropped, corrupted = {n_frames // 5}, (7 * n_frames) // 10
    with CaptureWriter(path, layout, created_ns=t0) as w:
        for seq, start in enumerate(range(0, n, samples_per_frame)):
            block = counts[start : start + samples_per_frame]
            ts = t0 + start * 1_000_000_000 // fs
            if seq in dropped:
                continue
            if seq == corrupted:
                raw = bytearray(encode_frame(layout, seq, ts, block))
                raw[len(raw) // 2] ^= 0x5A
                w.write_raw(bytes(raw))
                continue
            w.write_frame(seq, ts, block)

    conv = Converter(cal)
    got = np.full_like(accel, np.nan)
    reader = CaptureReader(path, max_samples=1 << 16)
    started = time.perf_counter()
    for blk in reader:
        a = conv.process(blk.counts)
        for seq, first, k in zip(
            blk.frames.sequence, blk.frames.first_sample, blk.frames.n_samples, strict=True
        ):
            dst = int(seq) * samples_per_frame
            got[dst : dst + int(k)] = a[int(first) : int(first) + int(k)]
    seconds = time.perf_counter() - started

    ok = ~np.isnan(got[:, 0])
    err = got[ok] - accel[ok]
    rms = np.sqrt(np.mean(err**2, axis=0))
    predicted = model.predicted_std(accel[::97], temperature[::97])
    png = _plot(out_dir / "ingest-demo.png", accel, got, fs) if plot else None
    return DemoResult(
        capture=path,
        samples=int(ok.sum()),
        stats=reader.stats(),
        errors=reader.errors(),
        rms_error=rms,
        predicted=predicted,
        invalid=int(sum(conv.counters()["invalid_samples"])),
        seconds=seconds,
        plot=png,
    )


def _plot(
    path: Path, truth: npt.NDArray[np.float64], got: npt.NDArray[np.float64], fs: float
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    step = 50
    t = np.arange(0, truth.shape[0], step) / fs
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for ax, col in zip(axes, (2, 5, 0), strict=True):
        ax.plot(t, truth[::step, col], lw=0.8, label="applied")
        ax.plot(t, got[::step, col], lw=0.6, alpha=0.8, label="ingested from counts")
        ax.set_ylabel(f"{AXES[col]} (m/s²)")
    axes[0].legend(loc="upper right")
    axes[0].set_title(
        "railfbg ingest-demo: photodiode counts -> acceleration "
        "(one frame lost, one damaged in transit)"
    )
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
