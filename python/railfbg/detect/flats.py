"""Wheel flats: a flat strikes the rail once a wheel turn wherever the car is, a rail defect once.

A flat on the instrumented wheelset shakes the axle box as hard as a joint or a break, every
2.2-3.6 m (the wheel's circumference), for as long as the car runs. The networks were trained to
let flats pass (``corpus``: a flat in 35 % of the feature passes) but call some of their strikes
a defect; on a car that would be a false break every few seconds of running. What tells a flat
from the rail is the series: three strikes one turn apart.

Two uses:

- the back end (:class:`FlatWatch`): a defect call at the default point is set aside (called
  "none") when the run's two earlier candidates lie one and two turns behind it, so the
  decision needs no strike still to come and waits for nothing (a series' first two strikes
  are still called: each could be a defect);
- the track map's vigilant calls (railfbg.detect.memory), which wait :data:`FLAT_REACH_M` for
  the strikes after them too (:func:`in_series`).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

WHEEL_TURN_M = (2.2, 3.6)
"""A wheel's circumference (m): freight and passenger wheels of 0.7-1.15 m diameter."""
FLAT_TOLERANCE_M = 0.15
"""How far (m) from a whole turn a wheel flat's strikes may lie (the flat's length, a sample's
travel, the odometer's scale error over two turns)."""
FLAT_REACH_M = 2 * WHEEL_TURN_M[1] + FLAT_TOLERANCE_M
"""How far (m) a series of three strikes may reach from one of them: two turns of the largest
wheel."""
WATCH_CANDIDATES = 256
"""How many of a run's latest candidates :class:`FlatWatch` keeps (bounded memory on the car;
more than a run makes in :data:`FLAT_REACH_M` at any speed the candidate stage allows)."""


def in_series(position_m: float, seen: npt.ArrayLike) -> bool:
    """Whether the candidate at odometer ``position_m`` (m) is one of three or more of a run's
    candidates (odometer m ``seen``, itself not among them) one wheel turn apart
    (:data:`WHEEL_TURN_M`, within :data:`FLAT_TOLERANCE_M`), in either direction."""
    if behind_series(position_m, seen):  # it ends a series, on either side
        return True
    d = np.asarray(seen, dtype=np.float64) - position_m
    lo, hi = WHEEL_TURN_M
    for step in d[(np.abs(d) >= lo) & (np.abs(d) <= hi)]:  # or stands in its middle
        if bool(np.any(np.abs(d + step) <= FLAT_TOLERANCE_M)):
            return True
    return False


def behind_series(position_m: float, before: npt.ArrayLike) -> bool:
    """Whether the candidate at ``position_m`` (m) ends a series: two of the run's earlier
    candidates (odometer m ``before``) lie one and two wheel turns from it on the same side
    (the way the car came)."""
    d = np.asarray(before, dtype=np.float64) - position_m
    lo, hi = WHEEL_TURN_M
    for step in d[(np.abs(d) >= lo) & (np.abs(d) <= hi)]:
        if bool(np.any(np.abs(d - 2 * step) <= FLAT_TOLERANCE_M)):
            return True
    return False


def series_mask(positions: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """For one run's candidates in the order they closed (odometer m ``positions``, NaN
    unknown): which end a series behind them (:func:`behind_series`), as :class:`FlatWatch`
    decides them one by one (the last :data:`WATCH_CANDIDATES` kept)."""
    watch = FlatWatch()
    return np.array([watch.strikes(float(x)) for x in np.asarray(positions)], dtype=bool)


class FlatWatch:
    """A run's latest candidate positions: :meth:`strikes` says whether each new one ends a
    wheel flat's series and remembers it."""

    def __init__(self) -> None:
        self._seen: deque[float] = deque(maxlen=WATCH_CANDIDATES)

    def strikes(self, position_m: float) -> bool:
        """Whether the candidate at ``position_m`` (m) ends a series behind it; False without
        odometry (NaN), which is not remembered."""
        if not math.isfinite(position_m):
            return False
        flat = bool(self._seen) and behind_series(position_m, np.fromiter(self._seen, float))
        self._seen.append(position_m)
        return flat
