"""Per-scale thresholds from defect-free running, per speed band (``railfbg calibrate-thresholds``).

The paper's thresholds (eq. 18, in g) were set for one speed and one vehicle; the detail
coefficients grow with speed and change with payload and track, so fixed thresholds either miss
defects at low speed or fire on every joint at high speed. Here each scale's noise level is
measured on running known to be free of defects, robustly: sigma_j = MAD(d_j) / 0.6745 per pass
(the median of |d_j|: a few joints or welds in the stretch cannot move it), the median over the
passes of a speed band, and T_j = k * sigma_j with k = sqrt(2 ln N), the universal threshold of
Donoho & Johnstone for N = one second of samples (3.72 at 1 kHz): Gaussian noise of that sigma
stays below it over a second with high probability, so "above threshold" means "not noise". The
fallback row (for unknown or stale speed) is the median over all speeds.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
import numpy.typing as npt

from railfbg.detect.config import FeatureConfig, ThresholdBands
from railfbg.detect.corpus import Pass
from railfbg.detect.dataset import add_noise
from railfbg.detect.features import ScaleStream
from railfbg.detect.noise import MAD_TO_SIGMA

FloatArray = npt.NDArray[np.float64]
DEFAULT_EDGES = (0.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 150.0)


def noise_levels(accel: FloatArray, fc: FeatureConfig) -> FloatArray:
    """Robust noise level per scale, float64[levels], of one signal (m/s^2) in model units."""
    stream = ScaleStream(fc.wavelet, fc.levels)
    x = (accel - accel.mean()) * fc.input_scale
    d = np.vstack([stream.process(x)[1], stream.flush()[1]])
    skip = stream.lag * 2  # the cascade's warm-up
    levels: FloatArray = np.median(np.abs(d[skip:]), axis=0) * MAD_TO_SIGMA
    return levels


def calibrate(
    passes: Iterable[Pass],
    fc: FeatureConfig,
    *,
    edges: Sequence[float] = DEFAULT_EDGES,
    k: float | None = None,
    snr: float | None = None,
    seed: int = 0,
) -> tuple[ThresholdBands, dict[str, object]]:
    """Thresholds per speed band from the defect-free passes (passes holding a crack, squat or
    break are skipped). ``snr`` adds white noise (for simulated passes). Returns the bands and
    a report (passes per band, sigma per band)."""
    kk = math.sqrt(2.0 * math.log(fc.fs)) if k is None else float(k)
    if not (math.isfinite(kk) and kk > 0):
        raise ValueError(f"k must be a positive multiple of sigma, not {k}")
    e = np.asarray(edges, dtype=np.float64)
    rng = np.random.default_rng(seed)
    per_band: list[list[FloatArray]] = [[] for _ in range(e.size - 1)]
    every: list[FloatArray] = []
    for p in passes:
        if any(it["kind"] in ("crack", "squat", "break") for it in p.items):
            continue
        band = int(np.searchsorted(e, p.speed, side="right")) - 1
        if not 0 <= band < e.size - 1:
            continue
        s = noise_levels(add_noise(p.accel, snr, rng), fc)
        per_band[band].append(s)
        every.append(s)
    if not every:
        raise ValueError("no defect-free passes to calibrate on")
    fallback = np.median(np.array(every), axis=0)
    rows = []
    for i, ss in enumerate(per_band):
        if ss:
            rows.append(np.median(np.array(ss), axis=0))
        else:  # an empty band borrows its nearest calibrated neighbour
            near = min((j for j, o in enumerate(per_band) if o), key=lambda j: abs(j - i))
            rows.append(np.median(np.array(per_band[near]), axis=0))
    bands = ThresholdBands(
        tuple(float(v) for v in e),
        tuple(tuple(float(kk * t) for t in r) for r in rows),
        tuple(float(kk * t) for t in fallback),
    )
    report = {
        "k": kk,
        "passes_per_band": [len(ss) for ss in per_band],
        "sigma_per_band": [[float(t) for t in r] for r in rows],
        "sigma_fallback": [float(t) for t in fallback],
    }
    return bands, report
