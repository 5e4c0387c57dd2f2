"""The detector's back end: aligned (acceleration, details) blocks in, events out.

The front end (``railfbg.detect.detector.DetectorStream``: resampling to the model's rate, the
input scale, the db3 cascade) serves offline work; on the car the engine computes exactly the same
blocks (crates/engine) and hands them here directly, so each stage runs once. What happens here:
the cascade's raw columns are lined up with the signal (:class:`ScaleAligner`), then either the
candidate stage and its networks (``kind="event"``: a defect call that ends a wheel flat's
series of strikes one turn apart is set aside, railfbg.detect.flats) or the paper's per-sample
rows, network and hysteresis (``kind="paper"``), and every event is stamped with time and
odometry.

Times are seconds from the back end's first sample minus ``delay_s`` (the resampler's group
delay when a front end resampled; 0 on the car, whose block times have it taken out already).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from railfbg.detect.candidates import Candidate, CandidateStream, EarlyCandidate
from railfbg.detect.classes import Decision
from railfbg.detect.config import FeatureConfig, Network, SpeedLookup
from railfbg.detect.events import Event, EventRule, EventTracker, Segment, kind_of
from railfbg.detect.features import FeatureStream, ScaleAligner, ScaleStream, paper_rows
from railfbg.detect.flats import FlatWatch

FloatArray = npt.NDArray[np.float64]
Observer = Callable[[Candidate, str, float, float, "FloatArray | None"], None]
"""What :attr:`DetectorBackend.observer` is called with (see there)."""


class RowStream:
    """Model-rate samples (model units) in, the paper's input rows out: the same code for
    training, evaluation and detection. ``speed`` gives m/s per returned row (NaN unknown) for
    the speed-band thresholds."""

    def __init__(self, fc: FeatureConfig) -> None:
        self.config = fc
        self._scales = ScaleStream(fc.wavelet, fc.levels)
        self._fixed = FeatureStream(fc.thresholds, fc.wavelet, fc.levels).thresholds
        self.emitted = 0

    def process(self, x: FloatArray, speed: SpeedLookup | None = None) -> FloatArray:
        return self.rows(*self._scales.process(x), speed)

    def flush(self, speed: SpeedLookup | None = None) -> FloatArray:
        rows = self.rows(*self._scales.flush(), speed)
        self.emitted = 0
        return rows

    def rows(self, xs: FloatArray, ds: FloatArray, speed: SpeedLookup | None) -> FloatArray:
        """Rows for aligned samples ``xs`` and details ``ds`` (the next ones of the stream)."""
        fc = self.config
        if fc.bands is None:
            t: npt.ArrayLike = self._fixed
        else:
            v = None if speed is None else speed(self.emitted, xs.size)
            t = fc.bands.lookup(v, xs.size)
        rows = paper_rows(xs, ds, t)
        self.emitted += rows.shape[0]
        return rows


class Odometry:
    """Odometer (m) and speed (m/s) per fed block, bounded (events are never older than the
    feature lag plus one open event), so memory stays flat on the edge. Times are seconds of
    the stream the blocks belong to."""

    def __init__(self) -> None:
        self._position = 0.0
        self._t: deque[float] = deque(maxlen=8192)
        self._x: deque[float] = deque(maxlen=8192)
        self._spd_end: deque[float] = deque(maxlen=4096)
        self._spd_v: deque[float] = deque(maxlen=4096)

    def track(
        self,
        t0: float,
        n: int,
        fs: float,
        speed: float | npt.ArrayLike | None,
        position: npt.ArrayLike | None,
    ) -> None:
        """Record ``n`` samples at ``fs`` Hz from time ``t0`` (s): ``speed`` (m/s, scalar or per
        sample, NaN unknown) and/or ``position`` (m per sample)."""
        if n == 0:
            return
        t1 = t0 + n / fs
        v = None
        if speed is not None:
            v = np.broadcast_to(np.asarray(speed, dtype=np.float64), (n,))
            if np.any(v < 0) or np.any(np.isinf(v)):
                raise ValueError("speed must be non-negative m/s (NaN where unknown)")
            known = v[np.isfinite(v)]
            self._spd_end.append(t1)
            self._spd_v.append(float(known.mean()) if known.size else float("nan"))
        if position is not None:
            p = np.broadcast_to(np.asarray(position, dtype=np.float64), (n,))
            if not np.all(np.isfinite(p)):
                raise ValueError("position must be finite metres")
            # The given positions are those of the first and last samples (not the block end).
            x0, x1 = float(p[0]), float(p[-1])
            t1 = t0 + (n - 1) / fs
        elif v is not None:
            # Integrated speed (unknown stretches add nothing: position is then a lower bound).
            x0 = self._position
            x1 = x0 + float(np.nansum(v)) / fs
        else:
            return
        # Block ends only: positions between are interpolated linearly (exact for a speed
        # that is constant within a block, as CAN speed is at block rates).
        self._t.extend((t0, t1))
        self._x.extend((x0, x1))
        self._position = x1

    def position(self, t: float) -> float:
        """Odometer (m) at stream time ``t`` (s), NaN when none was given."""
        if not self._t:
            return float("nan")
        return float(np.interp(t, np.array(self._t), np.array(self._x)))

    def speeds(self, t: FloatArray) -> FloatArray | None:
        """Speed (m/s) at stream times ``t`` (the block that holds each), None if never given."""
        if not self._spd_end:
            return None
        ends = np.array(self._spd_end)
        k = np.searchsorted(ends, t, side="right")
        v = np.append(np.array(self._spd_v), np.nan)
        out: FloatArray = v[np.minimum(k, ends.size)]
        return out


class DetectorBackend:
    """Aligned model-rate blocks in, events out (see the module doc). Build it with
    ``Detector.backend()``; :meth:`process` takes ``x`` float64[n] (acceleration at the model
    rate in model units: m/s^2 times ``features.input_scale``) and ``details`` float64[levels,
    n], the cascade's columns for those samples as ``WaveletCascade.process(x).details`` gives
    them."""

    def __init__(
        self,
        features: FeatureConfig,
        rule: EventRule,
        network: Network,
        early_network: Network | None = None,
        decision: Decision | None = None,
        early_decision: Decision | None = None,
        delay_s: float = 0.0,
    ) -> None:
        fc = features
        self.features = fc
        self.rule = rule
        self.network = network
        self.early_network = early_network
        self.decision = decision or Decision()
        self.early_decision = early_decision or Decision()
        self.delay_s = float(delay_s)
        self.odometry = Odometry()
        delays = list(ScaleStream(fc.wavelet, fc.levels).delays)
        self._align = ScaleAligner(delays)
        self._rows = RowStream(fc) if fc.kind == "paper" else None
        self._cands = (
            CandidateStream(fc.levels, fc.fs, fc.candidates) if fc.kind == "event" else None
        )
        self._events = EventTracker(rule)
        self._early_sent: set[int] = set()  # candidates (first sample) with an early event
        self._flats = FlatWatch()
        self.observer: Observer | None = None
        """Called with every closed candidate, its decision ("none", "crack", "break"), its time
        (s), odometer position (m) and the network's outputs (float64[3], None for a one-output
        network), before its event (if any) is returned: how a track map sees every candidate of
        a run (railfbg.detect.memory). None: nobody listens."""
        self._n = 0

    @property
    def undecided_from_s(self) -> float:
        """Stream time (s) before which every event has been reported: nothing still to come
        can start earlier. Known for the candidate stage; 0 (nothing known) otherwise."""
        if self._cands is None:
            return 0.0
        return self._cands.undecided_from / self.features.fs - self.delay_s

    def open_candidate(self) -> tuple[float, float] | None:
        """The open candidate's largest impact so far: (stream time s, amplitude in model
        units), or None (no candidate open, or no candidate stage)."""
        seen = None if self._cands is None else self._cands.open_candidate()
        if seen is None:
            return None
        return seen[1] / self.features.fs - self.delay_s, seen[2]

    @property
    def lag_s(self) -> float:
        """How far (s) the decisions trail the back end's input: cascade alignment and the
        candidate stage, plus the event rule's hold (the front end adds its resampler's)."""
        return (self.features.lag + self.rule.hold_samples) / self.features.fs

    def process(
        self,
        x: npt.ArrayLike,
        details: npt.ArrayLike,
        speed: float | npt.ArrayLike | None = None,
        position: npt.ArrayLike | None = None,
    ) -> list[Event]:
        """Feed a block; returns the events that closed. ``speed`` (m/s) and ``position`` (m)
        are scalars or per sample of this block, as for ``Detector.detect``."""
        xa = np.ascontiguousarray(x, dtype=np.float64)
        fs = self.features.fs
        self.odometry.track(self._n / fs, xa.size, fs, speed, position)
        self._n += xa.size
        return self.feed(xa, details)

    def feed(self, x: FloatArray, details: npt.ArrayLike) -> list[Event]:
        """:meth:`process` without odometry (a front end records it at its own rate)."""
        xs, ds = self._align.process(x, details)
        return self._decide(xs, ds)

    def flush(self, tail: tuple[FloatArray, FloatArray] | None = None) -> list[Event]:
        """End of the recording: the events still open. ``tail`` (``lag`` zeros and their
        cascade columns: ``ScaleStream.tail``) completes the last samples held back for
        alignment; without it they are dropped (on the car, the stream simply ends)."""
        out: list[Event] = []
        samples = self._align.emitted + self._align.pending  # the recording's, aligned
        if tail is not None:
            xs, ds = self._align.process(*tail, limit=self._align.pending)
            out += self._decide(xs, ds, samples)
        self._align.reset()
        if self._cands is not None:
            return out + self._classify(self._cands.flush(), samples)
        segs = self._events.flush()
        if self._rows is not None:
            self._rows.emitted = 0
        return out + self._to_events(segs)

    def _decide(self, xs: FloatArray, ds: FloatArray, ending_at: int | None = None) -> list[Event]:
        if self._cands is not None:
            return self._classify(self._cands.process(ds), ending_at)
        if self._rows is None:
            raise RuntimeError("a back end needs candidates or rows")
        rows = self._rows.rows(xs, ds, self._speed_of)
        return self._to_events(self._events.process(self._score(rows)))

    def _cut(self, c: Candidate, ending_at: int | None) -> Candidate:
        """``c`` marked ``cut`` (railfbg.detect.candidates.Candidate) if its span comes within
        the cascade's lag of the recording's first sample or of ``ending_at`` (its sample
        count, known when it ends)."""
        reach = self._align.lag
        near_end = ending_at is not None and c.end > ending_at - reach
        return dataclasses.replace(c, cut=True) if c.start < reach or near_end else c

    def _classify(
        self, items: list[Candidate | EarlyCandidate], ending_at: int | None = None
    ) -> list[Event]:
        out: list[Event] = []
        items = [self._cut(c, ending_at) if isinstance(c, Candidate) else c for c in items]
        cands = [c for c in items if isinstance(c, Candidate)]
        looks = [c for c in items if isinstance(c, EarlyCandidate)]
        early = {}
        if looks and self.early_network is not None:
            pe = self.early_network.predict(np.vstack([c.features for c in looks]))
            early = {c.start: row for c, row in zip(looks, pe, strict=True)}
        final = {}
        if cands:
            pf = self.network.predict(np.vstack([c.features for c in cands]))
            final = {c.start: row for c, row in zip(cands, pf, strict=True)}
        for c in items:  # in the order they happened: an early look before its candidate
            if isinstance(c, EarlyCandidate):
                row = early.get(c.start)
                if row is None:
                    continue
                k, p = self.early_decision.early(row)
                if k == "break":
                    self._early_sent.add(c.start)
                    s = Segment(c.start, c.at, c.impact, p, "break", c.amplitude)
                    out += self._to_events([s], stage="early")
                continue
            row = final[c.start]
            if row.ndim == 1:  # one output per class: none, crack, break
                k, p = self.decision.final(row)
                t = self._time(c)
                pos = self.odometry.position(t)
                if self._flats.strikes(pos) and k != "none":  # a wheel flat's (flats.py)
                    k, p = "none", float(self.decision.none_scores(row)[0])
                self._observe(c, k, row, t, pos)
                concludes = c.start in self._early_sent
                self._early_sent.discard(c.start)
                if k != "none" or concludes:
                    s = Segment(c.start, c.end, c.impact, p, k, c.amplitude)
                    out += self._to_events([s])
            else:
                above = float(row) >= self.rule.open_level
                t = self._time(c)
                k = kind_of(float(row), self.rule) if above else "none"
                self._observe(c, k, None, t, self.odometry.position(t))
                if above:
                    out += self._to_events([Segment(c.start, c.end, c.impact, float(row))])
        return out

    def _time(self, c: Candidate) -> float:
        """Stream time (s) of candidate ``c``'s impact."""
        return c.impact / self.features.fs - self.delay_s

    def _observe(
        self, c: Candidate, kind: str, outputs: FloatArray | None, t: float, position_m: float
    ) -> None:
        if self.observer is not None:
            self.observer(c, kind, t, position_m, outputs)

    def _score(self, rows: FloatArray) -> FloatArray:
        if rows.shape[0] == 0:
            return np.zeros(0)
        return self.network.predict(rows)

    def _speed_of(self, first: int, n: int) -> FloatArray | None:
        t = (first + np.arange(n)) / self.features.fs - self.delay_s
        return self.odometry.speeds(t)

    def _to_events(self, segs: list[Segment], stage: str = "final") -> list[Event]:
        fs = self.features.fs
        out = []
        for s in segs:
            t = s.peak / fs - self.delay_s
            out.append(
                Event(
                    t=t,
                    position_m=self.odometry.position(t),
                    kind=s.kind or kind_of(s.score, self.rule),
                    score=s.score,
                    amplitude=s.amplitude,
                    stage=stage,
                    candidate=s.start if self._cands is not None else -1,
                )
            )
        return out
