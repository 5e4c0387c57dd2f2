"""ingest -> decimate -> input scale -> cascade in one call, with the GIL released.

The Rust side is the engine crate's ``Chain``, the very composition the engine's DSP thread runs
(crates/engine/src/chain.rs), so a block through this and a column of a feature block agree.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from railfbg import _core
from railfbg.dsp.cascade import CascadeBlock

FloatArray = npt.NDArray[np.float64]


class _HasJson(Protocol):
    def to_json(self) -> str: ...


@dataclass(frozen=True)
class ChainBlock:
    """What :meth:`Chain.process` returns for one block of counts.

    Attributes:
        acceleration: float64[m], the decimated acceleration column, m/s^2, at ``fs_out``.
        cascade: the :class:`CascadeBlock` of ``acceleration * input_scale`` (columns are its
            samples).
    """

    acceleration: FloatArray
    cascade: CascadeBlock


class Chain:
    """Photodiode counts -> acceleration (one column) -> :class:`Decimator` -> ``x *
    input_scale`` -> :class:`WaveletCascade`, all in Rust in one call per block.

    Args:
        calibration: a ``railfbg.ingest.Calibration`` (anything with ``to_json()``) or its JSON;
            its ``sample_rate_hz`` is the input rate.
        column: acceleration column, ``3 * set + axis`` (axis 0, 1, 2 = x, y, z); default 2,
            set 0's z (vertical).
        fs_out: decimated rate, Hz.
        wavelet, levels, thresholds: as :class:`WaveletCascade` (thresholds in the cascade
            input's unit, m/s^2 times ``input_scale``).
        input_scale: factor applied to the decimated acceleration before the cascade only (a
            detector's ``features.input_scale``); ``acceleration`` stays m/s^2.

    Errors: ``CalibrationError`` for a bad calibration, ``ValueError`` for a column, rate,
    wavelet, level count or scale the chain cannot run (the message names it).

    Invalid samples from ingest (NaN) are held at the last valid value by the decimator and
    counted in ``replaced``. Same output for any chunking of the counts.
    """

    def __init__(
        self,
        calibration: _HasJson | str,
        column: int = 2,
        fs_out: float = 1e3,
        wavelet: str = "db3",
        levels: int = 4,
        thresholds: Sequence[float] | None = None,
        input_scale: float = 1.0,
    ) -> None:
        text = calibration if isinstance(calibration, str) else calibration.to_json()
        self._inner = _core.Chain(
            text,
            int(column),
            float(fs_out),
            wavelet,
            int(levels),
            None if thresholds is None else [float(t) for t in thresholds],
            float(input_scale),
        )

    def process(self, counts: npt.NDArray[np.uint16]) -> ChainBlock:
        """Run counts uint16[n, channels] (C-contiguous); returns the new :class:`ChainBlock`."""
        c = np.asarray(counts)
        if c.dtype != np.uint16:
            raise TypeError(f"counts must be uint16 photodiode counts, not {c.dtype}")
        if c.ndim != 2:
            raise ValueError(f"counts must be (samples, channels), not {c.shape}")
        acc, details, thresholded, replaced = self._inner.process(np.ascontiguousarray(c))
        return ChainBlock(acc, CascadeBlock(details, thresholded, replaced))

    def reset(self) -> None:
        """Return to the state of a new chain."""
        self._inner.reset()

    @property
    def decimator_delay(self) -> float:
        """Group delay of the decimator, in output samples."""
        return self._inner.decimator_delay

    @property
    def delays(self) -> list[int]:
        """Per level, the cascade's delay against pywt.swt, in output samples."""
        return self._inner.delays

    @property
    def fs_in(self) -> float:
        """Input (counts) rate, Hz: the calibration's."""
        return self._inner.fs_in

    @property
    def fs_out(self) -> float:
        """Decimated rate, Hz."""
        return self._inner.fs_out

    @property
    def input_scale(self) -> float:
        """Factor from m/s^2 to the cascade's input unit."""
        return self._inner.input_scale

    @property
    def replaced(self) -> int:
        """Invalid (NaN) acceleration samples held by the decimator so far."""
        return self._inner.replaced

    @property
    def samples(self) -> int:
        """Count samples converted so far."""
        return self._inner.samples
