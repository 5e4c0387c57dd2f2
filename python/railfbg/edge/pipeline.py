"""Feature blocks in, alerts out: the detector on each axle box, stamped with odometry.

This is the edge's decision core, without threads or sockets: :class:`Pipeline` takes the
engine's :class:`FeatureBlock` s and an :class:`Odometry`, feeds each side's vertical column
straight into a detector back end (``Detector.backend()``: the engine has already decimated to
the model's rate and run the model's cascade on ``acceleration * input_scale``, see
``EngineConfig.for_detector``, so nothing is computed twice), and turns every event into an
:class:`Alert` with its absolute time, its odometer position, the speed, and an excerpt of the
acceleration (m/s^2) around it. ``railfbg run``, ``railfbg replay`` and ``railfbg demo`` all
drive this same object. Its events are the offline detector's on the same decimated
acceleration, bit for bit (tests/test_edge_chain.py), except within the cascade's lag of the end
of a stream: the car ends a stream without the zero tail an offline run flushes its cascade
with.

Early alerts: with a detector that has an early network, a candidate whose first 20 ms after its
impact look like a break is sent at once as an alert of stage "early" (unless the other rail has
a like impact at the same moment: a feature across both rails), and when the candidate closes
exactly one concluding alert follows with ``revises`` = the early alert's id: stage "final" (the
break confirmed, or a crack) or "withdrawn" (no defect, or set aside by the two-rail pairing).

Track memory (``track_map=``): both sides' back ends report their candidates to one
:class:`~railfbg.detect.memory.RunMemory` each over the same :class:`TrackMap` (each side on its
rail, ``rails``), which aligns the odometry and marks events ``known``/``change``. A known event
raises no alert (it withdraws an early one); an early look at a trusted benign site waits for the
final judgment; an event the pairing sets aside is not made a defect site; every alert carries
``known_site_m``. :meth:`Pipeline.flush` ends the run: the map learns both rails' record as one
run, and :attr:`Pipeline.runs` holds what to send (:meth:`Pipeline.checkpoint` takes a long
run's observations so far). Without a map none of this runs.
"""

from __future__ import annotations

import hashlib
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt

from railfbg.alerts.schema import Alert, Excerpt
from railfbg.detect.backend import DetectorBackend
from railfbg.detect.detector import DEFAULT_MODEL, Detector
from railfbg.detect.events import Event
from railfbg.detect.memory import RunMemory, struck_as, trusted
from railfbg.detect.trackmap import Observation, TrackMap
from railfbg.edge.engine import FeatureBlock

FloatArray = npt.NDArray[np.float64]
SIDES = ("left", "right")


class Odometry(Protocol):
    """Speed (m/s, NaN where unknown or stale) and position (m) at times ``t`` (s, Unix)."""

    def at(self, t: FloatArray) -> tuple[FloatArray, FloatArray]: ...


@dataclass
class FixedSpeed:
    """A bench's constant speed: position integrates it from the first time asked."""

    speed_mps: float
    t0: float | None = None

    def at(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        if self.t0 is None:
            self.t0 = float(t[0])
        return np.full(t.size, self.speed_mps), (t - self.t0) * self.speed_mps


class _State(Protocol):
    @property
    def speed_mps(self) -> float | None: ...


class _Bus(Protocol):
    def state(self, t: float | None = None) -> _State: ...
    def position_at(self, t: float) -> float | None: ...


@dataclass
class BusOdometry:
    """Speed and position from the vehicle bus (a live ``VehicleBus`` or an ``Odometer``):
    asked at a block's first and last sample and interpolated between (CAN speed comes at
    10-50 Hz, a block is 0.1 s)."""

    bus: _Bus

    def at(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        ends = (float(t[0]), float(t[-1]))
        p0, p1 = (self.bus.position_at(e) for e in ends)
        v = self.bus.state(ends[1]).speed_mps
        speed = np.full(t.size, math.nan if v is None else float(v))
        if p0 is None or p1 is None:
            return speed, np.full(t.size, math.nan)
        if ends[1] <= ends[0]:
            return speed, np.full(t.size, p1)
        return speed, np.interp(t, ends, (p0, p1))


@dataclass
class TrackOdometry:
    """Speed and position from a CAN log read beforehand (``railfbg.vehicle.read_log``)."""

    t: FloatArray
    speed_mps: FloatArray
    position_m: FloatArray
    stale_s: float = 0.5

    def at(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        if self.t.size == 0:
            return np.full(t.size, math.nan), np.full(t.size, math.nan)
        k = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, self.t.size - 1)
        speed = self.speed_mps[k].copy()
        speed[np.abs(t - self.t[k]) > self.stale_s] = math.nan
        return speed, np.interp(t, self.t, self.position_m)


@dataclass
class SideStats:
    """Per side: samples seen, invalid samples, events by kind, and events set aside because
    the other rail had the same event at the same moment (a feature across both rails). With a
    track map: ``known`` events not reported (they match a known benign site), ``changes``
    reported (a known site's signature grew), early looks not sent because a known benign site
    is there (``early["known"]``)."""

    samples: int = 0
    invalid: int = 0
    events: dict[str, int] = field(default_factory=lambda: {"crack": 0, "break": 0})
    paired: int = 0
    known: int = 0
    changes: int = 0
    early: dict[str, int] = field(
        default_factory=lambda: {
            "sent": 0,  # early break alerts sent
            "confirmed": 0,  # concluded as a break
            "reclassified": 0,  # concluded as a crack
            "withdrawn": 0,  # concluded as no defect or a two-rail feature
            "paired": 0,  # not sent: the other rail had a like impact at the same moment
            "known": 0,  # not sent: a known benign site of the track map is there
        }
    )


RunRecord = tuple[list[Observation], tuple[float, float] | None, list[tuple[float, str, str]]]
"""One run's record for a track map: observations, span (m) and alarms (position m, kind,
rail), the arguments of :meth:`TrackMap.observe`."""


@dataclass(frozen=True)
class Detection:
    """An event as the edge reports it: the alert and the numbers beside it."""

    alert: Alert
    side: str
    event: Event
    t_s: float
    """Unix time (s) of the event (the wheel at the defect)."""
    reported_s: float
    """Unix time (s) of the block end at which the detector decided."""
    early: Alert | None = None
    """The early alert this one concludes (``alert.revises`` is its id), if any."""


def outcomes(found: list[Detection]) -> list[Detection]:
    """What was detected, one per defect: final alerts (with the early alert they conclude),
    and early alerts not concluded (yet); withdrawn ones and their early alerts drop out."""
    concluded = {d.alert.revises for d in found if d.alert.revises is not None}
    return [
        d
        for d in found
        if d.alert.stage == "final" or (d.alert.stage == "early" and d.alert.id not in concluded)
    ]


def model_version(path: Path) -> str:
    """``<file stem>-<first 12 hex of its SHA-256>``: which model made an alert."""
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    return f"{path.stem}-{digest}"


class Pipeline:
    """One detector back end per side over the engine's blocks (see the module doc).

    ``fs`` is the blocks' rate in Hz; it must be the model's (``detector.features.fs``, the
    default), as must the blocks' cascade levels.
    """

    def __init__(
        self,
        detector: Detector,
        *,
        fleet: str,
        vehicle: str,
        columns: dict[str, int],
        fs: float | None = None,
        odometry: Odometry | None = None,
        model_version: str = "unknown",
        excerpt_s: float = 0.5,
        history_s: float = 2.0,
        pair_window_s: float = 0.02,
        pair_ratio: float = 3.0,
        early: bool = True,
        track_map: TrackMap | None = None,
        rails: dict[str, str] | None = None,
        struck: str = "all",
    ) -> None:
        if not set(columns) <= set(SIDES) or not columns:
            raise ValueError(f"columns must map some of {SIDES} to engine columns: {columns}")
        fc = detector.features
        if fs is not None and float(fs) != fc.fs:
            raise ValueError(
                f"blocks at {fs:g} Hz cannot feed a model that runs at {fc.fs:g} Hz "
                "(configure the engine with EngineConfig.for_detector)"
            )
        self.detector = detector
        self.fleet = fleet
        self.vehicle = vehicle
        self.fs = float(fc.fs)
        self.input_scale = float(fc.input_scale)
        self.levels = int(fc.levels)
        self.columns = dict(columns)
        self.odometry = odometry
        self.model_version = model_version
        self.threshold_version = (
            "adaptive" if detector.features.kind == "event" else detector.features.kind
        )
        self.excerpt = max(0, min(1024, round(excerpt_s * self.fs)))
        self._history = max(round(history_s * self.fs), self.excerpt)
        self.stats = {side: SideStats() for side in self.columns}
        self.pair_window_s = float(pair_window_s)
        self.pair_ratio = float(pair_ratio)
        # An event is released as soon as the other side has decided past it (see _alone);
        # at most it waits this long, which covers the two sides' candidates closing a few
        # blocks apart (their ringing ends at different times).
        self.pair_hold_s = 0.05 + self.pair_window_s
        self.early = bool(early) and detector.early_network is not None
        self.on_detection: Callable[[Detection], None] | None = None
        if track_map is not None and fc.kind != "event":
            raise ValueError("a track map needs a model with the candidate detector (kind event)")
        self.track_map = track_map
        """The line's sites, shared by both sides (each site carries its rail), or None."""
        self.rails = {s: (rails or {}).get(s, s) for s in self.columns}
        """The rail each side's axle box runs over ("left", "right")."""
        struck_as([], struck)  # a one-line error for forms that do not exist
        self.struck = struck
        """Which struck-like-a-feature calls the map makes (railfbg.detect.memory)."""
        self.runs: list[RunRecord] = []
        """Runs ended (each :meth:`flush`) whose record the caller has not taken yet."""
        self._memory: dict[str, RunMemory] = {}
        # Observations and alarms per side a checkpoint took, and the odometer (m) it reached.
        self._taken: dict[str, tuple[int, int]] = {}
        self._taken_to: float | None = None
        self._reset_streams()

    def _reset_streams(self) -> None:
        self._streams: dict[str, DetectorBackend] = {
            s: self.detector.backend(early=self.early) for s in self.columns
        }
        self._memory = {}
        if self.track_map is not None:
            for side, b in self._streams.items():
                m = RunMemory(self.track_map, self.detector.features, self.rails[side],
                              b.odometry.position, decision=b.decision,
                              struck=self.struck)  # fmt: skip
                b.observer = m.seen
                self._memory[side] = m
        # Early alerts sent, by (side, candidate), until their conclusion.
        self._early_sent: dict[tuple[str, int], Alert] = {}
        self._t0_ns: int | None = None  # Unix ns of the streams' first sample
        self._n = 0  # samples fed since then
        self._acc = {s: deque[float](maxlen=self._history) for s in self.columns}
        self._speed_last = 0.0
        self._held: list[tuple[str, Event, float]] = []

    def process(self, block: FeatureBlock) -> list[Detection]:
        """Feed one engine block; returns the detections that closed."""
        if block.details.ndim != 3 or block.details.shape[1] != self.levels:
            raise ValueError(
                f"block {block.index}: details of shape {block.details.shape}, expected "
                f"(columns, {self.levels}, n) for the model's {self.levels} levels"
            )
        if block.first_sample == 0 and self._n > 0:
            # The engine restarted its time base (a gap longer than it fills): new streams.
            out = self.flush()
            self._reset_streams()
        else:
            out = []
        if self._t0_ns is None:
            self._t0_ns = block.t0_ns
        n = block.n
        t = block.t0_ns / 1e9 + np.arange(n) / self.fs
        speed, pos = (
            (np.full(n, math.nan), np.full(n, math.nan))
            if self.odometry is None
            else self.odometry.at(t)
        )
        known = speed[np.isfinite(speed)]
        if known.size:
            self._speed_last = float(known[-1])
        position = pos if np.all(np.isfinite(pos)) else None
        reported = float(t[-1]) + 1.0 / self.fs
        new: list[tuple[str, Event, float]] = []
        for side, col in self.columns.items():
            a = block.acceleration[:, col]
            st = self.stats[side]
            st.samples += n
            st.invalid += int(n - np.count_nonzero(block.valid[:, col]))
            self._acc[side].extend(a.tolist())
            # Model units as the engine made them for its cascade: the same f64 product.
            x = a * self.input_scale
            stream = self._streams[side]
            found = stream.process(x, block.details[col], speed, position)
            mem = self._memory.get(side)
            if mem is not None:
                mem.span(stream.odometry.position(self._n / self.fs))
                mem.span(stream.odometry.position((self._n + n - 1) / self.fs))
                found = mem.annotate(found)
            new += [(side, e, reported) for e in found]
        self._n += n
        return out + self._decide(new, reported, final=False)

    def flush(self) -> list[Detection]:
        """End of the stream: the events still open."""
        if self._t0_ns is None:
            return []
        end = self._t0_ns / 1e9 + self._n / self.fs
        new = []
        for s in self.columns:
            found = self._streams[s].flush()
            mem = self._memory.get(s)
            new += [(s, e, end) for e in (found if mem is None else mem.annotate(found, True))]
        out = self._decide(new, end, final=True)
        self._end_run()
        return out

    def _record(self) -> tuple[RunRecord, RunRecord]:
        """Both rails' record of the run so far (the memories' :meth:`RunMemory.finish`
        without learning): all of it, and the part not yet taken by a :meth:`checkpoint`."""
        obs: list[Observation] = []
        alarms: list[tuple[float, str, str]] = []
        new_obs: list[Observation] = []
        new_alarms: list[tuple[float, str, str]] = []
        ends: list[float] = []
        for side, m in self._memory.items():
            m.finish(learn=False)
            o, span, a = m.record
            n_obs, n_alarms = self._taken.get(side, (0, 0))
            obs += o
            alarms += a
            new_obs += o[n_obs:]
            new_alarms += a[n_alarms:]
            self._taken[side] = (len(o), len(a))
            ends += [] if span is None else list(span)
        span = (min(ends), max(ends)) if ends else None
        part = span
        if span is not None and self._taken_to is not None:
            # What the checkpoints sent covered the run up to there (odometer increasing).
            part = (min(self._taken_to, span[1]), span[1])
        if span is not None:
            self._taken_to = span[1]
        return (obs, span, alarms), (new_obs, part, new_alarms)

    def _end_run(self) -> None:
        """The run's memories are done: the map learns both rails' record as one run;
        :attr:`runs` gets what no checkpoint took yet."""
        if self.track_map is None or not self._memory:
            return
        (obs, span, alarms), rest = self._record()
        t0 = 0.0 if self._t0_ns is None else self._t0_ns / 1e9
        self.track_map.observe(obs, span, alarms, now=t0 + self._n / self.fs, rails=self.run_rails)
        self.runs.append(rest)
        self._memory = {}
        self._taken, self._taken_to = {}, None

    @property
    def run_rails(self) -> tuple[str, ...]:
        """The rails a run of this car covers: one per axle box (the map's coverage)."""
        return tuple(dict.fromkeys(self.rails[s] for s in self.columns))

    def checkpoint(self) -> bool:
        """Take the run's observations so far into :attr:`runs` (to send them before the
        run ends), if no event waits for its pair (else False: try at a later block). The
        map itself learns at the run's end, as ever; detection is unchanged (every event is
        judged on the alignment its own candidate brought)."""
        if self.track_map is None or not self._memory or self._held:
            return False
        self.runs.append(self._record()[1])
        return True

    def map_counts(self) -> dict[str, int]:
        """The track map's size for health: sites, defect sites and runs (empty: no map)."""
        tm = self.track_map
        if tm is None:
            return {}
        return {"sites": len(tm), "defects": len(tm.defects()), "runs": tm.runs}

    def _decide(
        self, new: list[tuple[str, Event, float]], now_s: float, final: bool
    ) -> list[Detection]:
        """Early events are sent at once unless the other rail has their twin (both sides have
        seen the same samples by now); final ones go through the two-rail pairing."""
        out = [
            self._early(s, e, now_s)
            for s, e, _ in new
            if e.stage == "early" and not self._twin(s, e) and not self._at_known(s, e)
        ]
        return out + self._pair([x for x in new if x[1].stage != "early"], now_s, final)

    def _twin(self, side: str, e: Event) -> bool:
        """Whether the other rail has an open candidate with a like impact within the pairing
        window of this early look (a feature across both rails: no early alert for it)."""
        if self.pair_ratio <= 0 or len(self.columns) != 2:
            return False
        for o in self.columns:
            seen = self._streams[o].open_candidate() if o != side else None
            if seen is None or abs(seen[0] - e.t) > self.pair_window_s:
                continue
            if self._alike(seen[1], e.amplitude):
                self.stats[side].early["paired"] += 1
                return True
        return False

    def _at_known(self, side: str, e: Event) -> bool:
        """Whether an early look is at a benign site the map trusts: it waits for the final
        judgment (which compares the signature) instead of alerting at once."""
        mem = self._memory.get(side)
        if mem is None or self.track_map is None:
            return False
        site = self.track_map.near(e.position_m, self.rails[side])
        if site is None or not trusted(site):
            return False
        self.stats[side].early["known"] += 1
        return True

    def _alike(self, a: float, b: float) -> bool:
        """Two rails' impact amplitudes within ``pair_ratio`` of each other."""
        hi, lo = max(a, b), min(a, b)
        return math.isfinite(hi) and lo > 0 and hi / lo <= self.pair_ratio

    def _early(self, side: str, e: Event, reported_s: float) -> Detection:
        d = self._detection(side, e, reported_s, stage="early")
        self._early_sent[(side, e.candidate)] = d.alert
        self.stats[side].early["sent"] += 1
        return d

    def _conclude(self, side: str, e: Event, now_s: float, withdrawn: bool) -> Detection | None:
        """The alert for a final event: ordinary, or concluding the early alert sent for its
        candidate (None: nothing to say, a "none" event with no early alert)."""
        early = self._early_sent.pop((side, e.candidate), None)
        if early is None:
            return None if withdrawn or e.kind == "none" else self._detection(side, e, now_s)
        st = self.stats[side].early
        if withdrawn or e.kind == "none":
            st["withdrawn"] += 1
            return self._detection(side, e, now_s, stage="withdrawn", early=early)
        st["confirmed" if e.kind == early.kind else "reclassified"] += 1
        return self._detection(side, e, now_s, early=early)

    def _pair(
        self, new: list[tuple[str, Event, float]], now_s: float, final: bool
    ) -> list[Detection]:
        """Set aside events seen on both rails at once with like amplitudes (a joint or a
        crossing spans both rails; a break or a crack is in one), release the rest.

        An event waits :attr:`pair_hold_s` for its partner. Amplitudes more than ``pair_ratio``
        apart are not a pair: a break felt through the axle on the other wheel is much weaker
        there, and is still reported. A set-aside event that had an early alert withdraws it."""
        # A "none" event only withdraws an early alert: it is not a rail event to pair; nor is
        # a known one (the map holds a benign site like it there).
        for s, e, _ in new:
            if e.known:
                self.stats[s].known += 1
        out = [
            d
            for s, e, _ in new
            if (e.kind == "none" or e.known) and (d := self._conclude(s, e, now_s, True))
        ]
        pool = self._held + [x for x in new if x[1].kind != "none" and not x[1].known]
        gone: set[int] = set()
        if self.pair_ratio > 0 and len(self.columns) == 2:
            for i, (si, ei, _) in enumerate(pool):
                for j in range(i + 1, len(pool)):
                    sj, ej, _ = pool[j]
                    if si == sj or i in gone or j in gone:
                        continue
                    if abs(ei.t - ej.t) > self.pair_window_s:
                        continue
                    if self._alike(ei.amplitude, ej.amplitude):
                        gone |= {i, j}
                        self.stats[si].paired += 1
                        self.stats[sj].paired += 1
        self._held = []
        for k, (side, e, rep) in enumerate(pool):
            if k in gone:
                mem = self._memory.get(side)
                if mem is not None:
                    mem.set_aside(e.candidate)  # a feature across both rails, not a defect
                d = self._conclude(side, e, now_s, withdrawn=True)
            elif final or self.pair_ratio <= 0 or self._alone(side, e, now_s - rep):
                d = self._conclude(side, e, now_s, withdrawn=False)
            else:
                self._held.append((side, e, rep))
                continue
            if d is not None:
                out.append(d)
        return out

    def _alone(self, side: str, e: Event, waited_s: float) -> bool:
        """Whether no partner can come for ``e`` any more: the other side has decided
        everything up to past the window (or the event has waited :attr:`pair_hold_s`)."""
        if waited_s >= self.pair_hold_s - 1e-9:
            return True
        others = [s for s in self.columns if s != side]
        return all(self._streams[o].undecided_from_s > e.t + self.pair_window_s for o in others)

    def _detection(
        self,
        side: str,
        e: Event,
        reported_s: float,
        stage: str = "final",
        early: Alert | None = None,
    ) -> Detection:
        t0_ns = self._t0_ns if self._t0_ns is not None else 0
        t_ns = t0_ns + round(e.t * 1e9)
        if stage == "final":
            self.stats[side].events[e.kind] = self.stats[side].events.get(e.kind, 0) + 1
            self.stats[side].changes += bool(e.change)
        known_site = None
        if self.track_map is not None and math.isfinite(e.position_m):
            site = self.track_map.near(e.position_m, self.rails[side], benign=True)
            known_site = None if site is None else abs(site.chainage_m - e.position_m)
        kind = early.kind if stage == "withdrawn" and early is not None else e.kind
        # The excerpt: the last samples of this side around the event, as far as they reach.
        hist = np.fromiter(self._acc[side], dtype=np.float64)
        first = self._n - hist.size  # stream index of hist[0]
        k = round(e.t * self.fs) - first
        half = self.excerpt // 2
        lo, hi = max(k - half, 0), min(k + half, hist.size)
        samples = hist[lo:hi] if hi > lo else np.zeros(0)
        excerpt = Excerpt(
            fs_hz=self.fs,
            t0_ns=t0_ns + round((first + lo) / self.fs * 1e9),
            samples=tuple(float(v) for v in samples if math.isfinite(v)),
        )
        alert = Alert.new(
            fleet=self.fleet,
            vehicle=self.vehicle,
            side=side,
            kind=kind,
            score=min(max(e.score, 0.0), 1.0) if math.isfinite(e.score) else 0.0,
            odometer_m=e.position_m if math.isfinite(e.position_m) else 0.0,
            speed_mps=self._speed_last,
            model_version=self.model_version,
            threshold_version=self.threshold_version,
            detected_ns=t_ns,
            excerpt=excerpt,
            stage=stage,
            revises=None if early is None else early.id,
            known_site_m=known_site,
        )
        d = Detection(alert, side, e, t_ns / 1e9, reported_s, early)
        if self.on_detection is not None:
            self.on_detection(d)
        return d


def load_detector(model: str) -> tuple[Detector, str]:
    """The detector named in a config ("default" = the wheel's) and its version string."""
    path = DEFAULT_MODEL if model == "default" else Path(model)
    det = Detector.load(path)
    return det, model_version(path)
