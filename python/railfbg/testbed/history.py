"""A track map learned from earlier runs of a trip's line: what the car would know by now.

The demo's line has joints, a frog and a switch that a car running it every day would have met
many times before the day a rail breaks. :func:`learn_line` runs the same line (the same
profile and features, its defects left out: they appear on the day of the demo) at other speeds
and noise through the detector with a :class:`~railfbg.detect.TrackMap`, one run per axle box
(left and right rail), so that the map holds every feature with its signature. The history runs
go straight from the simulator to :meth:`Detector.detect` (no interrogator, no UDP): the edge
then reads the map from disk like one it learned itself.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from railfbg.detect.dataset import add_noise
from railfbg.detect.detector import Detector
from railfbg.detect.trackmap import DEFECT_KINDS, TrackMap
from railfbg.testbed.interrogator_sim import TripSignal
from railfbg.testbed.trip import Trip

HISTORY_SPEEDS = (0.85, 1.0, 1.15)
"""History runs' speeds, as fractions of the trip's (a line is run at about its line speed)."""


def history_speeds(n: int) -> tuple[float, ...]:
    """``n`` speed factors spread over :data:`HISTORY_SPEEDS`' range (1: the trip's own)."""
    if n < 1:
        raise ValueError(f"history runs must be >= 1, not {n}")
    if n == 1:
        return (1.0,)
    lo, hi = HISTORY_SPEEDS[0], HISTORY_SPEEDS[-1]
    return tuple(round(lo + (hi - lo) * k / (n - 1), 4) for k in range(n))


HISTORY_SNR = 100.0
"""White-noise power ratio added to the history runs (the interrogator's noise is about this)."""
SQUAT_KINDS = ("squat",)


def learn_line(
    trip: Trip,
    detector: Detector | None = None,
    speeds: Sequence[float] = HISTORY_SPEEDS,
    snr: float = HISTORY_SNR,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> TrackMap:
    """The map learned from one run per speed factor in ``speeds`` over ``trip``'s line without
    its defects (module doc); ``progress(done, total)`` after each run of one rail."""
    det = detector or Detector.load()
    benign = tuple(
        it for it in trip.items if it.kind not in DEFECT_KINDS and it.kind not in SQUAT_KINDS
    )
    tm = TrackMap()
    rng = np.random.default_rng([seed, 19])
    total, done = 2 * len(speeds), 0
    for factor in speeds:
        run = trip.with_(speed=trip.speed * float(factor), items=benign)
        parts = list(TripSignal(run).sections())
        sides = {
            "left": np.concatenate([p[1] for p in parts]),
            "right": np.concatenate([p[2] for p in parts]),
        }
        n = sides["left"].size
        position = np.arange(n) * (run.speed / run.sim_rate)
        for rail, accel in sides.items():
            noisy = add_noise(accel, snr, rng)
            det.detect(noisy, run.sim_rate, position=position, track_map=tm, rail=rail)
            done += 1
            if progress is not None:
                progress(done, total)
    return tm
