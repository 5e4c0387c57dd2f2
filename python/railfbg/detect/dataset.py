"""Training rows from simulated passes: the aligned features and a per-sample target.

Targets follow the paper: 0 where there is no defect, 0.7 for an impending break (a surface crack
or squat) and 1.0 for a rail break. Everything else under the wheel, including joints, frogs,
switches and corrugation, is process noise, with target 0. A defect's target covers the samples
from when the wheel reaches it for ``response_s`` seconds (or its whole span if that is longer),
which is where its signature lies in the axle-box acceleration.

SNR is the paper's ratio, taken as a power ratio: the variance of the noise-free acceleration
over the pass divided by the variance of the added white Gaussian noise (97.86, 24.62, 10.86 and
6.13 in the paper; 6.13 is 7.9 dB).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from railfbg.detect.features import features
from railfbg.sim.result import SimResult

FloatArray = npt.NDArray[np.float64]

TARGETS: Mapping[str, float] = {"crack": 0.7, "squat": 0.7, "break": 1.0}
PAPER_SNRS = (97.86, 24.62, 10.86, 6.13)


class Labelled(Protocol):
    """A pass with wheel positions ``x`` (m) per sample at ``fs`` Hz and its ``items``."""

    @property
    def x(self) -> FloatArray: ...
    @property
    def fs(self) -> float: ...
    @property
    def items(self) -> list[dict[str, Any]]: ...


def targets(
    result: Labelled,
    response_s: float = 0.05,
    levels: Mapping[str, float] = TARGETS,
    lead_s: float = 0.0,
) -> FloatArray:
    """Per-sample target float64[n] for a pass (a SimResult or a corpus Pass); ``lead_s``
    starts each defect's target that long before the wheel reaches it."""
    y = np.zeros(result.x.size)
    for item in result.items:
        level = levels.get(item["kind"])
        if level is None:
            continue
        # The first sample at or past the defect's start: at speed a short crack can lie
        # wholly between two samples, and it is still struck.
        first = int(np.searchsorted(result.x, item["start"]))
        if first >= result.x.size or result.x[0] > item["end"]:
            continue
        last = int(np.searchsorted(result.x, item["end"], side="right")) - 1
        last = max(last, first + round(response_s * result.fs))
        first = max(first - round(lead_s * result.fs), 0)
        y[first : last + 1] = np.maximum(y[first : last + 1], level)
    return y


NOISE_COLOURS = ("white", "pink", "brown", "band")


@dataclass(frozen=True)
class SensorNoise:
    """What a real sensor adds to the acceleration besides white noise (training's domain
    randomisation; evaluation uses it to test robustness):

    - ``gain``: the sensitivity error, a factor on the signal (1.2 = reads 20 % high);
    - ``colour``: the noise's spectrum: "white", "pink" (1/f power), "brown" (1/f^2, drift-like,
      high-passed at 2 Hz as the acquisition's AC coupling would) or "band" (white within
      20-200 Hz: a mechanical or electrical hum band); its power is set by the SNR as for white;
    - ``spikes_per_s``: single-sample spikes (electrical interference, a dropped bit) at this
      Poisson rate, each ``spike_snr`` times the signal's standard deviation (signed at random).
    """

    gain: float = 1.0
    colour: str = "white"
    spikes_per_s: float = 0.0
    spike_snr: float = 10.0

    def __post_init__(self) -> None:
        if self.colour not in NOISE_COLOURS:
            raise ValueError(
                f"SensorNoise.colour must be one of {NOISE_COLOURS}, not {self.colour!r}"
            )
        for name in ("gain", "spike_snr"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"SensorNoise.{name} must be > 0")
        if not (math.isfinite(self.spikes_per_s) and self.spikes_per_s >= 0):
            raise ValueError("SensorNoise.spikes_per_s must be >= 0")

    @classmethod
    def draw(cls, rng: np.random.Generator) -> SensorNoise:
        """A random sensor: gain within +-20 %, white noise half the time, spikes a third."""
        colour = str(rng.choice(NOISE_COLOURS, p=[0.5, 0.2, 0.15, 0.15]))
        spikes = float(rng.uniform(0.2, 3.0)) if rng.random() < 1 / 3 else 0.0
        return cls(float(rng.uniform(0.8, 1.2)), colour, spikes, float(rng.uniform(3.0, 30.0)))


def coloured(n: int, colour: str, fs: float, rng: np.random.Generator) -> FloatArray:
    """Unit-variance noise float64[n] of ``colour`` (see :class:`SensorNoise`)."""
    w = rng.normal(0.0, 1.0, n)
    if colour == "white" or n < 4:
        return w
    f = np.fft.rfftfreq(n, 1.0 / fs)
    spec = np.fft.rfft(w)
    with np.errstate(divide="ignore"):
        if colour == "pink":
            shape = np.where(f > 0, 1.0 / np.sqrt(np.maximum(f, 1e-9)), 0.0)
        elif colour == "brown":
            shape = np.where(f >= 2.0, 1.0 / np.maximum(f, 1e-9), 0.0)
        else:  # band
            shape = ((f >= 20.0) & (f <= 200.0)).astype(np.float64)
    out = np.fft.irfft(spec * shape, n)
    sd = float(out.std())
    return out / sd if sd > 0 else w


def add_sensor_noise(
    accel: FloatArray,
    snr: float | None,
    sensor: SensorNoise,
    fs: float,
    rng: np.random.Generator,
) -> FloatArray:
    """``accel`` as ``sensor`` reads it: scaled by its gain, plus its noise at power ratio
    ``snr`` to the scaled signal (None: none) and its spikes."""
    a = np.asarray(accel, dtype=np.float64) * sensor.gain
    sd = float(np.std(a))
    if snr is not None:
        if not snr > 0:
            raise ValueError(f"snr must be a positive power ratio, not {snr}")
        a = a + coloured(a.size, sensor.colour, fs, rng) * sd / math.sqrt(snr)
    if sensor.spikes_per_s > 0 and a.size:
        k = rng.poisson(sensor.spikes_per_s * a.size / fs)
        at = rng.integers(0, a.size, k)
        a[at] += rng.choice([-1.0, 1.0], k) * sensor.spike_snr * sd
    return a


def add_noise(accel: FloatArray, snr: float | None, rng: np.random.Generator) -> FloatArray:
    """``accel`` plus white Gaussian noise at power ratio ``snr`` (None: no noise)."""
    if snr is None:
        return np.array(accel, dtype=np.float64)
    if not snr > 0:
        raise ValueError(f"snr must be a positive power ratio, not {snr}")
    power = float(np.var(accel))
    return accel + rng.normal(0.0, np.sqrt(power / snr), accel.size)


def rows(
    result: SimResult,
    *,
    snr: float | None = None,
    seed: int = 0,
    thresholds: Sequence[float] | None = None,
    input_scale: float = 1.0,
    response_s: float = 0.05,
) -> tuple[FloatArray, FloatArray]:
    """(features float64[n, 5], targets float64[n]) of one pass, wheel acceleration (m/s^2)
    with noise at ``snr``, scaled by ``input_scale`` into model units."""
    accel = np.asarray(result.acceleration["wheel"], dtype=np.float64)
    noisy = add_noise(accel - accel.mean(), snr, np.random.default_rng(seed))
    return features(noisy * input_scale, thresholds), targets(result, response_s)
