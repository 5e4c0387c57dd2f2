"""What a detector model is made of: its network's interface, the classes, and the feature
configuration (rate, wavelet, levels, input scale, thresholds, candidate settings) that both the
front end (decimation, scales) and the back end (candidates, networks, events) read."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from railfbg.detect.candidates import CandidateConfig
from railfbg.detect.features import ScaleStream
from railfbg.detect.noise import NoiseConfig

FloatArray = npt.NDArray[np.float64]


class Network(Protocol):
    """What a detector needs of its network: inputs per row and an output per row (float64[n])
    or per row and class (float64[n, 3]: none, crack, break)."""

    @property
    def n_inputs(self) -> int: ...
    def predict(self, x: npt.ArrayLike) -> FloatArray: ...


KINDS = ("paper", "event")
SpeedLookup = Callable[[int, int], "FloatArray | None"]
"""(first row index, rows) -> speed in m/s per row at the model rate, or None if unknown."""


@dataclass(frozen=True)
class ThresholdBands:
    """Per-scale thresholds by speed band (model units): band i covers speeds (m/s) from
    ``edges[i]`` to ``edges[i + 1]``; ``fallback`` applies when the speed is unknown or stale
    (calibrated on all speeds together). Written by ``railfbg calibrate-thresholds``."""

    edges: tuple[float, ...]
    thresholds: tuple[tuple[float, ...], ...]
    fallback: tuple[float, ...]

    def __post_init__(self) -> None:
        e = np.asarray(self.edges, dtype=np.float64)
        if e.size < 2 or not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0) or e[0] < 0:
            raise ValueError(
                f"ThresholdBands.edges must be increasing speeds >= 0, not {self.edges}"
            )
        if len(self.thresholds) != e.size - 1:
            raise ValueError(
                f"ThresholdBands: {len(self.thresholds)} threshold rows for {e.size - 1} bands"
            )
        for row in (*self.thresholds, self.fallback):
            if len(row) != len(self.fallback) or not all(math.isfinite(t) and t >= 0 for t in row):
                raise ValueError(f"ThresholdBands: bad threshold row {row}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ThresholdBands:
        return cls(
            tuple(float(v) for v in d["edges"]),
            tuple(tuple(float(t) for t in row) for row in d["thresholds"]),
            tuple(float(t) for t in d["fallback"]),
        )

    def lookup(self, speed: FloatArray | None, n: int) -> FloatArray:
        """Thresholds float64[n, levels] for ``n`` samples at ``speed`` (m/s per sample, NaN
        where unknown), or the fallback for all when ``speed`` is None."""
        fb = np.asarray(self.fallback, dtype=np.float64)
        if speed is None:
            return np.broadcast_to(fb, (n, fb.size))
        table = np.vstack([np.asarray(self.thresholds, dtype=np.float64), fb])
        band = np.searchsorted(np.asarray(self.edges), speed, side="right") - 1
        band = np.where(np.isfinite(speed), np.clip(band, 0, len(self.thresholds) - 1), -1)
        out: FloatArray = table[band]
        return out


@dataclass(frozen=True)
class FeatureConfig:
    """How inputs are made: rate (Hz), wavelet, levels, the scale from m/s^2 to model units
    (1/9.80665 for g), and ``kind``: ``"paper"`` (the signal and its hard-thresholded scales:
    ``thresholds`` per scale in model units, None = the paper's sigmoid, or ``bands`` by speed)
    or ``"event"`` (candidate events and one feature vector each, railfbg.detect.candidates)."""

    fs: float = 1000.0
    wavelet: str = "db3"
    levels: int = 4
    thresholds: tuple[float, ...] | None = None
    input_scale: float = 1.0
    kind: str = "paper"
    bands: ThresholdBands | None = None
    candidates: CandidateConfig = field(default_factory=CandidateConfig)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.fs) and self.fs > 0):
            raise ValueError(f"FeatureConfig.fs must be a positive rate in Hz, not {self.fs}")
        if not (np.isfinite(self.input_scale) and self.input_scale > 0):
            raise ValueError(f"FeatureConfig.input_scale must be positive, not {self.input_scale}")
        if self.thresholds is not None and len(self.thresholds) != self.levels:
            raise ValueError(
                f"FeatureConfig: {len(self.thresholds)} thresholds for {self.levels} levels"
            )
        if self.kind not in KINDS:
            raise ValueError(f"FeatureConfig.kind must be one of {KINDS}, not {self.kind!r}")
        if self.bands is not None and len(self.bands.fallback) != self.levels:
            raise ValueError(f"FeatureConfig: bands for {len(self.bands.fallback)} levels")

    @property
    def n_features(self) -> int:
        if self.kind == "paper":
            return 1 + self.levels
        return self.candidates.n_features(self.levels)

    @property
    def lag(self) -> int:
        """Samples (at ``fs``) the decisions can lag the input by (before the event rule)."""
        cascade = ScaleStream(self.wavelet, self.levels).lag
        if self.kind == "event":
            c = self.candidates
            return cascade + c.hold + c.context + c.max_len
        return cascade

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureConfig:
        fc = dict(d)
        if fc.get("thresholds") is not None:
            fc["thresholds"] = tuple(float(t) for t in fc["thresholds"])
        if fc.get("bands") is not None:
            fc["bands"] = ThresholdBands.from_dict(fc["bands"])
        if "candidates" in fc:
            cc = dict(fc["candidates"])
            cc["noise"] = NoiseConfig(**cc.get("noise", {}))
            cc.setdefault("features", 1)  # files written before feature set 2 named none
            fc["candidates"] = CandidateConfig(**cc)
        return cls(**fc)
