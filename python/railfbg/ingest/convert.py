"""Counts to Bragg shift, strain and acceleration (the arithmetic is Rust: crates/ingest)."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg import _core
from railfbg.ingest.calibration import Calibration


class Converter:
    """Photodiode counts -> shift (nm), strain (m/m) or acceleration (m/s^2), per sample.

    Invalid samples (a channel at or below dark, saturated at 65535, a ratio outside the
    calibrated range) come out as NaN; ``counters()`` says how many and why. Stateless between
    calls apart from the counters, so any chunking gives the same output.
    """

    def __init__(self, calibration: Calibration) -> None:
        self.calibration = calibration
        self._inner = _core.Converter(calibration.to_json())

    @property
    def n_channels(self) -> int:
        return self._inner.n_channels

    @property
    def n_gratings(self) -> int:
        return self._inner.n_gratings

    @property
    def n_sets(self) -> int:
        return self._inner.n_sets

    def _counts(self, counts: npt.ArrayLike) -> npt.NDArray[np.uint16]:
        c = np.asarray(counts)
        if c.dtype != np.uint16:
            raise TypeError(f"counts must be uint16 photodiode counts, not {c.dtype}")
        if c.ndim != 2 or c.shape[1] != self.n_channels:
            raise ValueError(f"counts must be (samples, {self.n_channels}), not {c.shape}")
        return np.ascontiguousarray(c)

    def process(
        self, counts: npt.ArrayLike, out: npt.NDArray[np.float64] | None = None
    ) -> npt.NDArray[np.float64]:
        """Acceleration, float64[n, 3*sets] (m/s^2): set 0 x, y, z, then set 1 x, y, z, ..."""
        return self._inner.run(self._counts(counts), "acceleration", out)

    def strain(self, counts: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Temperature-compensated strain of each set's x, y, z gratings, float64[n, 3*sets]."""
        return self._inner.run(self._counts(counts), "strain")

    def shift_nm(self, counts: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Bragg wavelength shift of every grating, nm, float64[n, gratings]."""
        return self._inner.run(self._counts(counts), "shift_nm")

    def counters(self) -> dict[str, Any]:
        """``gratings``: per grating {dark, saturated, out_of_range}; ``invalid_samples`` per
        set; ``samples`` converted."""
        return self._inner.counters()

    def reset_counters(self) -> None:
        self._inner.reset_counters()
