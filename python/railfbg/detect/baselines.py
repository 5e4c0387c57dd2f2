"""The two baselines every evaluation reports beside the trained detector.

- **Fixed acceleration threshold**, today's practice on instrumented cars: an alarm wherever
  |a| (g) exceeds ``crack_g``, classed a break above ``break_g``. Calibrated on training passes
  only: ``crack_g`` is the 99.9th percentile of the peak |a| of defect-free passes (so it rings
  on at most about 1 in 1000 of them, the false-alarm goal), ``break_g`` the geometric mean of
  the median peaks of crack and break passes.
- **Thresholds without the network**: the paper's hard-thresholded scales, with thresholds
  calibrated per speed band (railfbg.detect.thresholds): a crack where any scale is above its
  threshold, a break where all are.

Both are per-sample scorers on the paper's rows, turned into events by the same hysteresis as
the paper-faithful detector, so the comparison is of the decision alone.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from railfbg.detect.config import FeatureConfig, ThresholdBands
from railfbg.detect.corpus import Pass
from railfbg.detect.dataset import PAPER_SNRS, add_noise
from railfbg.detect.detector import Detector
from railfbg.detect.events import BREAK_LEVEL, CRACK_LEVEL, EventRule

FloatArray = npt.NDArray[np.float64]
G = 9.80665


@dataclass(frozen=True)
class FixedThreshold:
    """|a| >= ``crack_g`` -> crack level, >= ``break_g`` -> break level (rows' column 0, g)."""

    crack_g: float
    break_g: float
    levels: int = 4

    @property
    def n_inputs(self) -> int:
        return 1 + self.levels

    def predict(self, x: npt.ArrayLike) -> FloatArray:
        a = np.abs(np.asarray(x, dtype=np.float64)[:, 0])
        out: FloatArray = np.where(
            a >= self.break_g, BREAK_LEVEL, np.where(a >= self.crack_g, CRACK_LEVEL, 0.0)
        )
        return out


@dataclass(frozen=True)
class ThresholdsOnly:
    """Any thresholded scale non-zero -> crack level, all of them -> break level."""

    levels: int = 4

    @property
    def n_inputs(self) -> int:
        return 1 + self.levels

    def predict(self, x: npt.ArrayLike) -> FloatArray:
        above = np.asarray(x, dtype=np.float64)[:, 1:] > 0
        out: FloatArray = np.where(
            above.all(axis=1), BREAK_LEVEL, np.where(above.any(axis=1), CRACK_LEVEL, 0.0)
        )
        return out


def _peaks(
    passes: Iterable[Pass], snrs: Sequence[float | None], seed: int
) -> tuple[list[float], list[float], list[float]]:
    rng = np.random.default_rng(seed)
    clean: list[float] = []
    crack: list[float] = []
    brk: list[float] = []
    for p in passes:
        kinds = {it["kind"] for it in p.items}
        for snr in snrs:
            a = add_noise(p.accel - p.accel.mean(), snr, rng)
            peak = float(np.abs(a).max()) / G
            if "break" in kinds:
                brk.append(peak)
            elif kinds & {"crack", "squat"}:
                crack.append(peak)
            else:
                clean.append(peak)
    return clean, crack, brk


def fixed_threshold(
    passes: Iterable[Pass], snrs: Sequence[float | None] = PAPER_SNRS, seed: int = 0
) -> Detector:
    """The fixed-acceleration-threshold baseline, calibrated on ``passes`` (training only)."""
    clean, crack, brk = _peaks(passes, snrs, seed)
    if not (clean and crack and brk):
        raise ValueError("calibrating the fixed threshold needs clean, crack and break passes")
    crack_g = float(np.percentile(clean, 99.9))
    break_g = max(float(np.sqrt(np.median(crack) * np.median(brk))), crack_g)
    fc = FeatureConfig(kind="paper", input_scale=1.0 / G)
    return Detector(
        FixedThreshold(crack_g, break_g),
        fc,
        EventRule(),
        {"baseline": "fixed acceleration threshold", "crack_g": crack_g, "break_g": break_g},
    )


def thresholds_only(bands: ThresholdBands) -> Detector:
    """The thresholds-without-network baseline with calibrated per-speed-band thresholds."""
    fc = FeatureConfig(kind="paper", input_scale=1.0 / G, bands=bands)
    return Detector(
        ThresholdsOnly(len(bands.fallback)), fc, EventRule(), {"baseline": "thresholds"}
    )
