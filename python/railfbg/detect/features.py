"""The detector's per-sample inputs: the signal and its thresholded wavelet scales, aligned.

The causal cascade puts level j's detail for input sample k in column ``k + delay_j``. The paper's
network sees the signal and the four thresholded scales of the *same* instant, so each level is
shifted back by its delay. A row for sample k is ready once sample ``k + max(delays)`` has come
in: the stream lags by ``max(delays)`` samples (45 for db3 at 4 levels, 45 ms at 1 kHz) and gives
the same rows whatever the chunking.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from railfbg.dsp import WaveletCascade

FloatArray = npt.NDArray[np.float64]


class ScaleAligner:
    """The detector back end's first step: the cascade's raw detail columns (column k from input
    sample k, level j's detail of sample k arriving ``delay_j`` columns later) lined up with the
    signal, ``(x float64[m], d float64[m, levels])``, ``d[:, j-1]`` being level j's detail at the
    same instant as ``x``. A sample is complete once the slowest level has delivered it, so the
    output lags the input by ``lag = max(delays)`` samples; any chunking gives the same output."""

    def __init__(self, delays: list[int]) -> None:
        self.delays = list(delays)
        self.lag = max(self.delays)
        self.reset()

    @property
    def levels(self) -> int:
        return len(self.delays)

    @property
    def pending(self) -> int:
        """Samples received whose slowest detail has not come in yet."""
        return self._x.size

    def reset(self) -> None:
        """Forget all history."""
        self._x = np.zeros(0)
        self._d = [np.zeros(0) for _ in self.delays]
        # Level j's first delay_j columns belong to samples before the first one: dropped.
        self._skip = list(self.delays)
        self.emitted = 0

    def process(
        self, x: npt.ArrayLike, details: npt.ArrayLike, limit: int | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Feed samples ``x`` float64[n] and their cascade columns float64[levels, n]; returns
        the aligned samples that became complete (at most ``limit`` of them)."""
        xa = np.ascontiguousarray(x, dtype=np.float64)
        da = np.asarray(details, dtype=np.float64)
        if xa.ndim != 1 or da.shape != (self.levels, xa.size):
            raise ValueError(
                f"x float64[n] and details float64[{self.levels}, n] expected, not "
                f"{xa.shape} and {da.shape}"
            )
        self._x = np.concatenate([self._x, xa])
        for j in range(self.levels):
            col = da[j]
            drop = min(self._skip[j], col.size)
            self._skip[j] -= drop
            self._d[j] = np.concatenate([self._d[j], col[drop:]])
        m = min(self._x.size, *(d.size for d in self._d))
        if limit is not None:
            m = min(m, limit)
        xs = self._x[:m]
        ds = np.empty((m, self.levels))
        for j, d in enumerate(self._d):
            ds[:, j] = d[:m]
        self._x = self._x[m:]
        self._d = [d[m:] for d in self._d]
        self.emitted += m
        return xs, ds


class ScaleStream:
    """The detector's front end for offline work: the signal's undecimated db3 details,
    aligned (the cascade, then :class:`ScaleAligner`)."""

    def __init__(self, wavelet: str = "db3", levels: int = 4) -> None:
        # The Rust thresholds are not used here: callers threshold per sample (speed bands).
        self._cascade = WaveletCascade(wavelet, levels, [0.0] * levels)
        self._align = ScaleAligner(list(self._cascade.delays))
        self.delays: list[int] = self._align.delays
        self.lag = self._align.lag

    @property
    def levels(self) -> int:
        return len(self.delays)

    @property
    def emitted(self) -> int:
        return self._align.emitted

    def reset(self) -> None:
        """Forget all history."""
        self._cascade.reset()
        self._align.reset()

    def process(self, x: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Feed samples; returns the aligned samples that became complete (possibly none)."""
        xa = np.ascontiguousarray(x, dtype=np.float64)
        if xa.ndim != 1:
            raise ValueError(f"x must be 1-D, not {xa.shape}")
        return self._align.process(xa, self._cascade.process(xa).details)

    def tail(self) -> tuple[FloatArray, FloatArray]:
        """What completes the samples held back at the end of a recording: ``lag`` zeros and
        their cascade columns (for :meth:`ScaleAligner.process` with ``limit``)."""
        z = np.zeros(self.lag)
        return z, self._cascade.process(z).details

    def flush(self) -> tuple[FloatArray, FloatArray]:
        """The samples still held back, completed by feeding zeros (end of a recording). The
        stream then starts afresh: the next sample is treated as the first of a new recording."""
        pending = self._align.pending
        emitted = self.emitted + pending
        xs, ds = self._align.process(*self.tail(), limit=pending)
        self.reset()
        self._align.emitted = emitted
        return xs, ds


def hard_threshold(d: FloatArray, thresholds: npt.ArrayLike) -> FloatArray:
    """Eq. 19: ``|d|`` where ``|d| >= T``, else 0; ``thresholds`` broadcast against ``d``
    (float64[levels] or float64[n, levels] for a per-sample threshold)."""
    a = np.abs(d)
    out: FloatArray = np.where(a >= np.asarray(thresholds, dtype=np.float64), a, 0.0)
    return out


class FeatureStream:
    """Rows ``[x_k, y_1,k, ..., y_L,k]`` (float64[m, 1 + levels]) for consecutive samples k:
    the paper's inputs, the signal and its hard-thresholded scales."""

    def __init__(
        self, thresholds: Sequence[float] | None = None, wavelet: str = "db3", levels: int = 4
    ) -> None:
        self._scales = ScaleStream(wavelet, levels)
        # The Rust cascade's thresholds (the paper's sigmoid when None), used in Python so a
        # detector can switch them per sample.
        self._t = WaveletCascade(wavelet, levels, thresholds).thresholds
        self.delays = self._scales.delays
        self.lag = self._scales.lag

    @property
    def thresholds(self) -> FloatArray:
        return self._t

    @property
    def n_features(self) -> int:
        return 1 + len(self.delays)

    @property
    def emitted(self) -> int:
        return self._scales.emitted

    def reset(self) -> None:
        """Forget all history."""
        self._scales.reset()

    def process(self, x: npt.ArrayLike) -> FloatArray:
        """Feed samples; returns the rows that became complete (possibly none)."""
        return paper_rows(*self._scales.process(x), self._t)

    def flush(self) -> FloatArray:
        """The rows still held back (see :meth:`ScaleStream.flush`)."""
        return paper_rows(*self._scales.flush(), self._t)


def paper_rows(xs: FloatArray, ds: FloatArray, thresholds: npt.ArrayLike) -> FloatArray:
    """The paper's rows ``[x, y_1..y_L]`` from aligned samples and details; ``thresholds``
    float64[levels] or float64[n, levels] (a threshold per sample, e.g. by speed band)."""
    rows = np.empty((xs.size, 1 + ds.shape[1]))
    rows[:, 0] = xs
    rows[:, 1:] = hard_threshold(ds, thresholds)
    return rows


def features(
    x: npt.ArrayLike,
    thresholds: Sequence[float] | None = None,
    wavelet: str = "db3",
    levels: int = 4,
) -> FloatArray:
    """All rows for a whole signal: float64[n, 1 + levels] (the stream, then flushed)."""
    fs = FeatureStream(thresholds, wavelet, levels)
    return np.vstack([fs.process(x), fs.flush()])
