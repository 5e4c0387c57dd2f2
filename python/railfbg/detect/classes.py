"""From a network's per-class outputs to a decision: calibrated probabilities and operating points.

The RBF networks give one output per class (none, crack, break), trained to one-hot targets; those
are scores, not probabilities. A :class:`Decision` maps them to probabilities with a multinomial
logistic calibration (``p = softmax(W y + b)``, fitted on held-out passes: railfbg.detect.calibrate)
and then applies the operating points: a break is called where ``p_break >= break_min``, else a
crack where ``p_crack >= crack_min``; each threshold is chosen in training for a stated false-alarm
rate and written into the model file. Without a calibration the decision is the raw argmax (models
of format version 1), and the score is the winning raw output.

A model may carry a second, *vigilant* operating point: lower thresholds chosen for recall, used
only where a track map has passed a place on several runs and never seen anything there (and at
defect sites), so that what the map explains costs no alarm there (railfbg.detect.memory).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
CLASSES = ("none", "crack", "break")
"""Output columns of a per-class network."""


def softmax(z: FloatArray) -> FloatArray:
    """Row-wise softmax of float64[n, k] (or float64[k])."""
    z = z - np.max(z, axis=-1, keepdims=True)
    e = np.exp(z)
    out: FloatArray = e / e.sum(axis=-1, keepdims=True)
    return out


@dataclass(frozen=True)
class Calibration:
    """``p = softmax(weights @ y + bias)`` for a network's outputs ``y`` float64[3]."""

    weights: tuple[tuple[float, ...], ...]
    bias: tuple[float, ...]

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=np.float64)
        b = np.asarray(self.bias, dtype=np.float64)
        k = len(CLASSES)
        if (
            w.shape != (k, k)
            or b.shape != (k,)
            or not (np.isfinite(w).all() and np.isfinite(b).all())
        ):
            raise ValueError(f"Calibration needs finite weights {k}x{k} and bias {k}")

    def probabilities(self, y: npt.ArrayLike) -> FloatArray:
        """Class probabilities float64[n, 3] (or [3]) for outputs ``y``."""
        ya = np.asarray(y, dtype=np.float64)
        w = np.asarray(self.weights)
        return softmax(ya @ w.T + np.asarray(self.bias))

    def to_dict(self) -> dict[str, Any]:
        return {"weights": [list(r) for r in self.weights], "bias": list(self.bias)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Calibration:
        return cls(
            tuple(tuple(float(v) for v in row) for row in d["weights"]),
            tuple(float(v) for v in d["bias"]),
        )


@dataclass(frozen=True)
class OperatingPoint:
    """Probability thresholds (0..1) for calling a break, and then a crack."""

    break_min: float = 0.5
    crack_min: float = 0.5

    def __post_init__(self) -> None:
        for name in ("break_min", "crack_min"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 < v <= 1.0):
                raise ValueError(f"OperatingPoint.{name} must be in (0, 1], not {v!r}")


@dataclass(frozen=True)
class Decision:
    """A network's calibration and operating point (see the module doc); the defaults are the
    raw argmax."""

    calibration: Calibration | None = None
    point: OperatingPoint = field(default_factory=OperatingPoint)
    vigilant: OperatingPoint | None = None
    """The vigilant point (module doc); None: the model has none, ``point`` serves."""

    def probabilities(self, y: npt.ArrayLike) -> FloatArray | None:
        """Calibrated class probabilities float64[n, 3] of outputs ``y``, or None without a
        calibration."""
        return None if self.calibration is None else self.calibration.probabilities(y)

    def classify(
        self, y: npt.ArrayLike, vigilant: bool = False
    ) -> tuple[npt.NDArray[np.int64], FloatArray]:
        """Class indices (into :data:`CLASSES`) int64[n] and scores float64[n] of the outputs
        ``y`` float64[n, 3]: the operating point (the vigilant one if asked and present) on
        calibrated probabilities (the score is the chosen class's probability), or the raw
        argmax and its output."""
        ya = np.atleast_2d(np.asarray(y, dtype=np.float64))
        rows = np.arange(ya.shape[0])
        if self.calibration is None:
            k = np.argmax(ya, axis=1).astype(np.int64)
            return k, ya[rows, k]
        pt = self.vigilant if vigilant and self.vigilant is not None else self.point
        p = self.calibration.probabilities(ya)
        k = np.where(p[:, 2] >= pt.break_min, 2, np.where(p[:, 1] >= pt.crack_min, 1, 0)).astype(
            np.int64
        )
        return k, p[rows, k]

    def none_scores(self, y: npt.ArrayLike) -> FloatArray:
        """float64[n]: the score "none" has for outputs ``y`` float64[n, 3] (its calibrated
        probability, or its raw output without a calibration): the score of a call set aside."""
        ya = np.atleast_2d(np.asarray(y, dtype=np.float64))
        p = self.probabilities(ya)
        out: FloatArray = (ya if p is None else p)[:, 0]
        return out

    def final(self, y: FloatArray, vigilant: bool = False) -> tuple[str, float]:
        """The class of one candidate's outputs ``y`` float64[3], and its score."""
        k, score = self.classify(y, vigilant)
        return CLASSES[int(k[0])], float(score[0])

    def early(self, y: FloatArray) -> tuple[str, float]:
        """An early look's call: "break" or "none" (an early look never calls a crack)."""
        k, p = self.final(y)
        return ("break", p) if k == "break" else ("none", p)
