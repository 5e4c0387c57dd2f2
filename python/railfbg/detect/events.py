"""From the network's per-sample output to one event per physical defect.

The output is trained to 0 (no defect), 0.7 (impending break / crack) and 1.0 (break). A sample
belongs to a class when the output is nearest that class's level; an event opens when the output
rises to ``open_level`` and closes only when it has stayed below ``close_level`` for
``hold_samples`` (hysteresis, so one defect's ringing does not split into several events). Its
time is that of the peak output; its score is the median output over its samples at or above
``open_level`` (the level the network settled to: the peak overshoots, and a mean is pulled
down by the rising and falling edges), and its kind is the class of that score.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

CRACK_LEVEL = 0.7
BREAK_LEVEL = 1.0
_MAX_LEVELS = 100_000  # samples kept per open event: bounded memory on a stuck-high output


@dataclass(frozen=True)
class Event:
    """A detected defect: ``t`` in s from the start of the signal, ``position_m`` along the
    track (NaN when no speed or odometry was given), ``kind`` "crack" or "break", ``score`` the
    network's output for it, ``amplitude`` the largest finest-scale detail over it (model units,
    g for the shipped model; NaN where the detector does not measure it)."""

    t: float
    position_m: float
    kind: str
    score: float
    amplitude: float = float("nan")
    stage: str = "final"
    """"early": an open candidate's first look called it a break (its conclusion follows);
    "final": the full classification. A final event of ``kind`` "none" only ever concludes an
    early one (what looked like a break was not a defect)."""
    candidate: int = -1
    """The candidate's first sample at the model rate: links an early event to its final one
    (-1 for the per-sample detector, which has no candidates)."""
    known: bool = False
    """With a track map: the event matches a benign site the map held before this run, with a
    like signature (railfbg.detect.trackmap). Never True at a defect site."""
    change: bool = False
    """With a track map: the event is at a known benign site whose signature grew markedly (its
    peak more than twice beyond the site's spread): reported, not known."""


@dataclass(frozen=True)
class EventRule:
    """Hysteresis on the network output (levels in output units, hold in samples)."""

    open_level: float = 0.45
    close_level: float = 0.25
    hold_samples: int = 50
    break_above: float = (CRACK_LEVEL + BREAK_LEVEL) / 2
    """Event scores at or above this are breaks, below it cracks."""

    def __post_init__(self) -> None:
        if not 0 < self.close_level <= self.open_level < self.break_above:
            raise ValueError(
                "EventRule needs 0 < close_level <= open_level < break_above, got "
                f"{self.close_level}, {self.open_level}, {self.break_above}"
            )
        if self.hold_samples < 1:
            raise ValueError(f"EventRule.hold_samples must be >= 1, not {self.hold_samples}")


@dataclass(frozen=True)
class Segment:
    """An event as sample indices: where it starts and ends, its peak's index, and its score."""

    start: int
    end: int
    peak: int
    score: float
    kind: str | None = None
    """The class when a classifier decided it (else it follows from the score)."""
    amplitude: float = float("nan")


class EventTracker:
    """Streaming hysteresis: feed output blocks, get the segments that closed. Chunk-invariant."""

    def __init__(self, rule: EventRule) -> None:
        self.rule = rule
        self.reset()

    def reset(self) -> None:
        self._n = 0  # samples seen
        # [start, peak index, peak value, last sample above close_level]
        self._open: list[float] | None = None
        self._levels: list[float] = []  # outputs >= open_level of the open event (capped)

    def process(self, y: npt.ArrayLike) -> list[Segment]:
        ya = np.asarray(y, dtype=np.float64)
        out: list[Segment] = []
        r = self.rule
        # Only samples near the levels need Python-level work; the rest is skipped in bulk.
        for i in np.flatnonzero(ya >= r.close_level):
            k = self._n + int(i)
            if self._open is not None and k - int(self._open[3]) > r.hold_samples:
                out.append(self._close())
            v = float(ya[i])
            if self._open is None:
                if v >= r.open_level:
                    self._open = [k, k, v, k]
                    self._levels = [v]
            else:
                self._open[3] = k
                if v > self._open[2]:
                    self._open[1], self._open[2] = k, v
                if v >= r.open_level and len(self._levels) < _MAX_LEVELS:
                    self._levels.append(v)
        self._n += ya.size
        if self._open is not None and self._n - 1 - int(self._open[3]) >= r.hold_samples:
            out.append(self._close())
        return out

    def flush(self) -> list[Segment]:
        """Close an event still open at the end of the signal."""
        return [self._close()] if self._open is not None else []

    def _close(self) -> Segment:
        if self._open is None:
            raise RuntimeError("no open event to close")
        start, peak, _, last = self._open
        self._open = None
        return Segment(int(start), int(last) + 1, int(peak), float(np.median(self._levels)))


def kind_of(score: float, rule: EventRule) -> str:
    """ "break" or "crack" for an event's peak output."""
    return "break" if score >= rule.break_above else "crack"
