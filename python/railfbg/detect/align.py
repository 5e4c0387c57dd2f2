"""Odometry alignment on landmarks: a run's odometer positions to the map's chainage.

Odometers disagree between runs by metres (wheel wear changes the scale, slip and resets the
offset). The model is ``chainage = offset + scale * odometer``. :func:`align` finds it from the
candidates a run saw and the map's landmarks in two steps:

1. a vote over a grid of (offset, scale) pairs (by default offsets within +-5 m in 0.25 m steps
   and scales within +-0.5 % in 0.05 % steps): each pair scores the candidates that land within
   ``radius_m`` of a landmark, each weighted by a Gaussian of its distance, so one stray
   candidate cannot outvote a line of joints;
2. least squares on the pairs the best vote matched (within ``radius_m``): offset and scale
   when the matched landmarks span at least ``min_span_m``, else the offset alone.

No landmark matched: the identity (the run is in the map's frame as far as anyone knows).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Alignment:
    """``chainage = offset_m + scale * odometer``; ``matched`` landmarks were used."""

    offset_m: float = 0.0
    scale: float = 1.0
    matched: int = 0

    def apply(self, odometer_m: npt.ArrayLike) -> FloatArray:
        return np.asarray(self.offset_m + self.scale * np.asarray(odometer_m, dtype=np.float64))


IDENTITY = Alignment()


def _nearest(sorted_marks: FloatArray, x: FloatArray) -> FloatArray:
    """Distance from each of ``x`` to the nearest of ``sorted_marks`` (non-empty)."""
    k = np.clip(np.searchsorted(sorted_marks, x), 1, sorted_marks.size - 1)
    if sorted_marks.size == 1:
        return np.asarray(np.abs(x - sorted_marks[0]))
    left, right = sorted_marks[k - 1], sorted_marks[k]
    return np.asarray(np.minimum(np.abs(x - left), np.abs(x - right)))


def align(
    odometer_m: npt.ArrayLike,
    landmarks_m: npt.ArrayLike,
    *,
    max_offset_m: float = 5.0,
    offset_step_m: float = 0.25,
    max_scale_error: float = 0.005,
    scale_step: float = 0.0005,
    radius_m: float = 1.0,
    min_span_m: float = 50.0,
) -> Alignment:
    """The alignment of candidates at ``odometer_m`` (m) on ``landmarks_m`` (m, the map's
    chainages; see the module doc)."""
    p = np.asarray(odometer_m, dtype=np.float64).ravel()
    marks = np.sort(np.asarray(landmarks_m, dtype=np.float64).ravel())
    if p.size == 0 or marks.size == 0:
        return IDENTITY
    offsets = np.arange(-max_offset_m, max_offset_m + 1e-9, offset_step_m)
    scales = 1.0 + np.arange(-max_scale_error, max_scale_error + 1e-12, scale_step)
    # Scale about the candidates' centre, so that offset and scale vote independently.
    centre = float(np.median(p))
    sigma = radius_m / 2
    # Every (scale, offset) pair's score at once: candidates x offsets per scale.
    score = np.empty((scales.size, offsets.size))
    for i, b in enumerate(scales):
        moved = (centre + b * (p - centre))[:, None] + offsets[None, :]
        d = _nearest(marks, moved.ravel()).reshape(moved.shape)
        w = np.where(d <= radius_m, np.exp(-0.5 * (d / sigma) ** 2), 0.0)
        score[i] = w.sum(axis=0)
    best_score = float(score.max())
    # Ties go to the smallest correction (no evidence, no correction).
    cost = np.abs(scales - 1)[:, None] / max_scale_error + np.abs(offsets)[None, :] / max_offset_m
    tied = score >= best_score - 1e-9
    i, j = (int(v) for v in np.unravel_index(np.argmin(np.where(tied, cost, np.inf)), score.shape))
    best = (float(offsets[j]), float(scales[i]))
    if best_score == 0.0:
        return IDENTITY
    a, b = best
    guess = centre + b * (p - centre) + a
    k = np.clip(np.searchsorted(marks, guess), 1, max(marks.size - 1, 1))
    left = marks[k - 1]
    right = marks[np.minimum(k, marks.size - 1)]
    target = np.where(np.abs(guess - left) <= np.abs(guess - right), left, right)
    ok = np.abs(guess - target) <= radius_m
    if not ok.any():
        return IDENTITY
    po, to = p[ok], target[ok]
    if float(np.ptp(to)) >= min_span_m and np.unique(to).size >= 2:
        scale, offset = np.polyfit(po, to, 1)
        if abs(scale - 1) <= 2 * max_scale_error:
            return Alignment(float(offset), float(scale), int(np.unique(to).size))
    # Offset alone, about the voted scale.
    scale = b
    offset = float(np.mean(to - scale * po))
    return Alignment(offset, float(scale), int(np.unique(to).size))
