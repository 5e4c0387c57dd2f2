"""The running noise level of each wavelet scale, measured while running.

Per block of ``block`` aligned samples, each scale's median absolute deviation (/0.6745, the
Gaussian sigma it implies; details have zero mean); the level applied to a block's samples is the
median of the last ``history`` completed blocks' values before it, floored at ``sigma_floor``
and, for every scale finer than the coarsest, at ``coarse_ratio`` times the coarsest scale's
level (the dynamic range below the running signal the detector looks into: see NoiseConfig).
It follows speed, payload, track quality and sensor noise without calibration, and a single
event cannot move it (it is one block of ``history``). Only the very first block is held back
until it is complete (its own MAD is its level: there is nothing before it); after that every
sample is returned as soon as it arrives, so the level adds no delay to a decision. Any
chunking gives the same output.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

MAD_TO_SIGMA = 1.0 / 0.6745


@dataclass(frozen=True)
class NoiseConfig:
    """``block`` (samples), ``history`` (blocks), the floor (model units), the floor of the
    finer scales relative to the coarsest."""

    block: int = 50
    history: int = 40
    sigma_floor: float = 1e-4
    coarse_ratio: float = 0.0
    """Each finer scale's level is at least this times the coarsest scale's (0: no such floor).
    A simulated signal without sensor noise is quieter at the fine scales than any sensor
    reads the rail: the profile's long waves carry nothing at 250-500 Hz, while a real wheel
    on real rail always rings there (short-wave roughness, the sensor's own noise). Measured
    against a level that small, every ripple opens a candidate, and candidates merge: on the
    test corpus's clean passes 4.4 candidates a pass against 2.0 at SNR 100. The shipped
    detector floors the finer scales at 10^(-30/20) = 0.0316 of the coarsest (30 dB: the
    finest scale's noise at SNR 1000, the quietest sensor it is trained on)."""

    def __post_init__(self) -> None:
        for name in ("block", "history"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"NoiseConfig.{name} must be an integer >= 1, not {v!r}")
        if not (math.isfinite(self.sigma_floor) and self.sigma_floor > 0):
            raise ValueError(f"NoiseConfig.sigma_floor must be > 0, not {self.sigma_floor}")
        if not (math.isfinite(self.coarse_ratio) and 0.0 <= self.coarse_ratio < 1.0):
            raise ValueError(f"NoiseConfig.coarse_ratio must be in [0, 1), not {self.coarse_ratio}")


class NoiseStream:
    """Per-sample noise level sigma float64[m, levels] of aligned details (module doc)."""

    def __init__(self, levels: int, config: NoiseConfig) -> None:
        self.levels = levels
        self.config = config
        self.reset()

    def reset(self) -> None:
        self._block = np.zeros((self.config.block, self.levels))  # the block being filled
        self._filled = 0
        self._mads: deque[FloatArray] = deque(maxlen=self.config.history)
        self._level = np.zeros(self.levels)  # the level applied to the block being filled

    @property
    def held(self) -> int:
        """Samples held back now (only while the first block is being filled)."""
        return self._filled if not self._mads else 0

    def process(self, d: FloatArray, final: bool = False) -> tuple[FloatArray, FloatArray]:
        """Feed details float64[n, levels]; returns (details, sigma) of every sample whose
        level is known (all but those of an unfinished first block; with ``final``, all)."""
        b = self.config.block
        out_d: list[FloatArray] = []
        out_s: list[FloatArray] = []
        i = 0
        n = d.shape[0]
        while i < n:
            take = min(b - self._filled, n - i)
            part = d[i : i + take]
            self._block[self._filled : self._filled + take] = part
            self._filled += take
            i += take
            if self._mads:  # the level is that of the blocks before: known already
                out_d.append(part)
                out_s.append(np.broadcast_to(self._level, part.shape))
            if self._filled == b:
                self._complete(out_d, out_s)
        if final and self._filled and not self._mads:
            self._complete(out_d, out_s, self._filled)
        if not out_d:
            return np.zeros((0, self.levels)), np.zeros((0, self.levels))
        return np.vstack(out_d), np.vstack(out_s)

    def _complete(self, out_d: list[FloatArray], out_s: list[FloatArray], m: int = 0) -> None:
        m = m or self.config.block
        blk = self._block[:m]
        first = not self._mads
        self._mads.append(np.median(np.abs(blk), axis=0) * MAD_TO_SIGMA)
        level = np.maximum(np.median(np.array(self._mads), axis=0), self.config.sigma_floor)
        if self.config.coarse_ratio > 0:
            level[:-1] = np.maximum(level[:-1], self.config.coarse_ratio * level[-1])
        self._level = level
        if first:  # the first block's samples take its own level (nothing came before)
            out_d.append(blk.copy())
            out_s.append(np.broadcast_to(self._level, blk.shape))
        self._filled = 0
