"""One detector run against a track map: alignment, ``Event.known``, and what the map learns.

:class:`RunMemory` listens to the back end's closed candidates (``DetectorBackend.observer``),
keeps the run's odometry aligned on the map's landmarks as they are passed (railfbg.detect.align,
re-estimated at every candidate from all the run's candidates so far), annotates each event as
it comes out (corrected position, ``known``, ``change``), and at the end of the run
(:meth:`finish`, called by the stream's ``flush``) adds every candidate to the map with the run's
final alignment, and makes the site of every alarm a defect site. The map is read, never
written, until then: ``known`` always refers to the map as it was before the run.

Vigilance: where the map has passed a place on at least :data:`VIGILANT_RUNS` runs and never
seen a candidate there, a candidate is judged at the model's vigilant operating point
(railfbg.detect.classes) instead of its default one. Something new at a place the map knows to
be quiet is far more likely a defect than the same impact met on a first run, where joints and
frogs are what most impacts are; near a benign site the default point (and ``known``) decides
as before. At a defect site every candidate is the defect seen again: it is reported as at
least the site's kind (a crack found once and struck more softly on the next run is still that
crack), with the network's probability of that kind as its score.

Struck like a feature: at a vigilant place, a candidate that strikes at least as hard, over its
scales, as the line's typical site at its speed (:meth:`RunMemory.typical`: the median fit of
the map's established benign sites, its joints, frogs and switches) is called a break, and a
short impact nearly as hard on the finest scale, not tilted to the coarse scales against the
typical site as plain track's long waves are, a crack when its energy is tilted to the fine
scales and a break when it is not, whatever the network says (:func:`struck_as`). A rail that
has parted strikes the wheel as a joint does (a gap, a dip, the far end's impact), and the
network was trained to let joints pass; under an empty car its free ends hardly sag and it
strikes no harder than a joint; a crack or a squat is one short impact whose energy stays in
the fine scales, where the irregularities of plain track are weakest. The map knows where the
line's joints are and how hard they strike, and a joint does not appear overnight. The
reference is the line's own sites as the sensors that taught the map read them (a car's gain
error counts only as far as it differs from theirs), and the run's noise raises it (3 noise
sigmas per scale, as in :meth:`Site.compare`).

The recording's edges: a candidate within the cascade's reach of the recording's first or last
sample (``Candidate.cut``) is partly the quiet before the signal or the zeros after it (a step
from the signal's last value, not the rail). The map neither learns it nor aligns on it, no
vigilant or struck call is made on it (the default point's call stands, as without a map), and
at a benign site it is ``known``.

Wheel flats: a flat strikes the rail once a wheel turn wherever the car is, so the map cannot
learn it and every strike lands where it has seen nothing. A vigilant call is therefore
decided only once the run is :data:`FLAT_REACH_M` past it, and set aside (the default point's
call stands) when the run saw three or more candidates one turn apart with it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from railfbg.detect.align import IDENTITY, Alignment, align
from railfbg.detect.candidates import Candidate
from railfbg.detect.classes import CLASSES, Decision
from railfbg.detect.config import FeatureConfig
from railfbg.detect.events import Event
from railfbg.detect.flats import FLAT_REACH_M, in_series
from railfbg.detect.trackmap import (
    MIN_RUNS_FOR_CHANGE,
    REF_SPEED,
    Observation,
    Site,
    TrackMap,
    above_noise,
    peaks_of,
    same_rail,
)

FloatArray = npt.NDArray[np.float64]
ALIGN_WINDOW = 400
"""Candidates the running alignment uses (the latest): bounded work per candidate."""
ALIGN_REACH_M = 5.0
"""How far (m) a candidate may lie from a landmark and still align the run on it (the
alignment's offset range)."""
VIGILANT_RUNS = 2
"""Runs that must have passed a place, seeing nothing there, before it is judged vigilantly."""
SHADOW_M = 2.0
"""No vigilance this close (m) to a benign site: the map's matching radius
(railfbg.detect.trackmap.TOLERANCE_M) and the aligned odometry's residual error (about half a
metre). Whatever else shakes the axle box near a feature on every run (the bogie's other
wheelset striking it a wheelbase away) is a site of its own once seen."""


TYPICAL_SITES = 3
"""Established sites the line's typical strike needs (fewer: no such reference)."""
IMPACT_MARGIN = 0.2
"""Decades a short impact's finest scale may lie under the line's typical site's and still be
called a defect at a vigilant place (0.63 times its peak; :func:`struck_as`)."""
CRACK_TILT = 0.3
"""Decades by which a crack's finest scale must stand higher against the typical site's than
its coarsest scale does (a factor 2: a crack's short impact keeps its energy in the fine
scales; a parted rail's dip reaches the coarse ones; :func:`struck_as`)."""


def trusted(site: Site) -> bool:
    """Whether a benign site is established enough to make an event known: marked known, an
    asset, or learned and seen on at least half the runs that passed it, and there from the
    first runs (not a newcomer that appeared after :data:`VIGILANT_RUNS` quiet passes: a
    defect the detector let pass when it appeared must never be learned away)."""
    if site.is_defect:
        return False
    if site.marked_known or site.source == "asset":
        return True
    if site.quiet_before >= VIGILANT_RUNS:
        return False
    return site.runs_seen >= 1 and site.runs_seen >= 0.5 * max(site.runs_passed, 1)


STRUCK_FORMS = ("all", "breaks", "off")
"""Which struck-like-a-feature calls a run against a map makes (:func:`struck_as`): ``all``
(as shipped: the break and impact forms), ``breaks`` (the break form alone: as hard as the
line's typical site over the scales), ``off`` (none: the vigilant point decides alone). Each
drops new breaks and cracks found for fewer stray alarms (docs/detection.md, *Held-out
physics*, gives the figures); the maintenance team reading the alarms chooses."""


def struck_as(excess: npt.ArrayLike, forms: str = "all") -> str:
    """What an impact is by how hard it strikes against the line's typical site: ``excess``
    per scale, finest first, in decades (log10 of its peak over the typical site's); ``forms``
    one of :data:`STRUCK_FORMS` (the forms below that may call it).

    - "break": as hard overall (the mean over the scales at least 0: the geometric mean of its
      peaks over the typical's at least 1; a parted rail strikes as a joint does, some scales
      more and some less);
    - else an *impact*: its finest scale at most :data:`IMPACT_MARGIN` decades under the
      typical's, and standing at least as high against it as its coarsest scale does (plain
      track's irregularities are long waves: they reach the coarse scales more than a joint
      does). "crack" when the finest stands :data:`CRACK_TILT` decades higher than the
      coarsest (a crack's energy stays in the fine scales), else "break": a parted rail under
      a light wheel (an empty car) whose free ends hardly sag, struck about as hard as a joint;
    - else "none" (also for no scales, or a scale that is not a number)."""
    if forms not in STRUCK_FORMS:
        raise ValueError(f"struck forms {forms!r}: expected one of {', '.join(STRUCK_FORMS)}")
    e = np.asarray(excess, dtype=np.float64).ravel()
    if forms == "off" or e.size == 0 or not bool(np.all(np.isfinite(e))):
        return "none"
    if float(np.mean(e)) >= 0.0:
        return "break"
    if forms == "breaks":
        return "none"
    fine, tilt = float(e[0]), float(e[0] - e[-1])
    if fine < -IMPACT_MARGIN or tilt < 0.0:
        return "none"
    return "crack" if tilt >= CRACK_TILT else "break"


class RunMemory:
    """See the module doc. ``rail`` is the rail this detector's sensor sits over ("" unknown);
    ``odometer(t)`` the run's odometer (m) at stream time t (s), for the speed at a candidate
    (the signatures are fitted against speed). ``defer``: hold every event until
    :meth:`finish` and judge them all on the whole run's alignment (``Detector.detect``, which
    has the whole run; a stream on the car judges each event as it comes, on the alignment so
    far). ``decision``: the back end's, whose vigilant point (if any) applies where the map
    has looked and found nothing (module doc). ``struck``: which struck-like-a-feature calls
    are made (:data:`STRUCK_FORMS`)."""

    def __init__(
        self,
        track_map: TrackMap,
        features: FeatureConfig,
        rail: str = "",
        odometer: Callable[[float], float] | None = None,
        defer: bool = False,
        decision: Decision | None = None,
        struck: str = "all",
    ) -> None:
        if features.kind != "event":
            raise ValueError("a track map needs the candidate detector (features kind 'event')")
        struck_as([], struck)  # a one-line error for forms that do not exist
        self.struck = struck
        self.map = track_map
        self.rail = rail
        self._set = features.candidates.features
        self._levels = features.levels
        self._marks = track_map.landmarks(rail)
        self._odo: list[float] = []
        self._anchors: list[float] = []  # odometer m of the candidates like a landmark nearby
        self._peaks: list[FloatArray] = []
        self._kinds: list[str] = []
        self._cut: list[bool] = []  # cut by the recording's start or end: not the rail's
        self._speeds: list[float] = []
        self._odometer = odometer
        self._defer = defer
        self._held: list[Event] = []
        self._by_start: dict[int, int] = {}
        self._alarms: list[tuple[float, str, int]] = []  # odometer m, kind, candidate
        self._span = (math.inf, -math.inf)  # odometer m: the lowest and highest reached
        self._changes: list[Event] = []  # change events of candidates the network called none
        self._noise: list[FloatArray | None] = []  # log10 noise sigma per scale
        self._decision = decision if decision is not None and decision.vigilant else None
        self._outputs: dict[int, tuple[Event, FloatArray]] = {}  # candidate -> (seen, outputs)
        self._pending: list[tuple[Event, Event]] = []  # (default call, vigilant call) waiting
        self._typical: tuple[object, FloatArray, FloatArray] | None = None
        self.alignment: Alignment = IDENTITY
        self.record: tuple[
            list[Observation], tuple[float, float] | None, list[tuple[float, str, str]]
        ] = ([], None, [])
        """What :meth:`finish` gave (or would give) the map."""

    def seen(
        self,
        c: Candidate,
        kind: str,
        t: float,
        position_m: float,
        outputs: FloatArray | None = None,
    ) -> None:
        """The back end's observer: one closed candidate at odometer ``position_m`` (m), what
        the default point called it, and the network's ``outputs`` (for the vigilant point)."""
        if not math.isfinite(position_m):
            return  # no odometry: nothing to place on the map
        self._cut.append(c.cut)
        if self._decision is not None and outputs is not None and not c.cut:
            e = Event(t, position_m, kind, 0.0, c.amplitude, candidate=c.start)
            self._outputs[c.start] = (e, np.asarray(outputs, dtype=np.float64))
        self._by_start[c.start] = len(self._odo)
        self._odo.append(position_m)
        self._peaks.append(peaks_of(c.features, self._set, self._levels))
        with np.errstate(divide="ignore", invalid="ignore"):
            self._noise.append(None if c.noise is None else np.log10(c.noise))
        self._kinds.append(kind)
        self._speeds.append(self._speed(t))
        if self._marks.size and not c.cut and self._anchors_on(position_m, kind):
            self._anchors.append(position_m)
            self.alignment = align(self._anchors[-ALIGN_WINDOW:], self._marks)
        if kind == "none" and not c.cut:
            # The network saw nothing, but a known site's grown signature is still reported.
            pos = float(self.alignment.apply(position_m))
            site = self.map.near(pos, self.rail)
            if (
                site is not None
                and trusted(site)
                and site.runs_seen > 0
                and site.compare(*self._signature(-1)) == "change"
            ):
                e = Event(t, position_m, "crack", 0.0, c.amplitude, candidate=c.start)
                self._changes.append(e)

    def _anchors_on(self, position_m: float, kind: str) -> bool:
        """Whether the candidate just seen at odometer ``position_m``, called ``kind`` at the
        default point, may align the run: anything the detector let pass, and a defect call
        only where its signature is like the benign site within :data:`ALIGN_REACH_M`, known
        from :data:`MIN_RUNS_FOR_CHANGE` runs or more (or an asset not passed yet: the register
        says what is there). A defect unlike the landmark beside it
        (a break 4 m past a joint) is no evidence that the odometer is off, and must not be
        moved onto the joint."""
        if kind == "none":
            return True
        near = self.alignment.apply(position_m)
        site = self.map.near(float(near), self.rail, ALIGN_REACH_M, benign=True)
        if site is None or 0 < site.n < MIN_RUNS_FOR_CHANGE:
            return False  # a signature of few runs is too loose to vouch for a defect call
        return site.compare(*self._signature(-1)) == "like"  # no signature: the register's

    def _signature(self, i: int) -> tuple[FloatArray, float, FloatArray | None]:
        """Candidate ``i``'s log10 peaks, speed and log10 noise (the arguments of
        :meth:`Site.compare`)."""
        return self._peaks[i], self._speeds[i], self._noise[i]

    def _speed(self, t: float) -> float:
        """m/s over the half second before ``t`` (what the odometer knows by then)."""
        dt = min(0.5, t)
        if self._odometer is None or not dt > 0:
            return float("nan")
        return abs(self._odometer(t) - self._odometer(t - dt)) / dt

    def typical(self, speed: float) -> FloatArray | None:
        """Per scale, the log10 peak (g) the line's typical site strikes at ``speed`` (m/s):
        the median, over the map's established benign sites on this rail (trusted, with a
        signature of :data:`MIN_RUNS_FOR_CHANGE` runs or more: its joints, frogs and
        switches, not one-off candidates), of each site's fit at that speed. None without a
        finite speed or with fewer than :data:`TYPICAL_SITES` such sites."""
        if self._typical is None or self._typical[0] != self.map.version:
            fits = [
                s.speed_fit()
                for s in self.map.sites
                if same_rail(s.rail, self.rail)
                and s.n >= MIN_RUNS_FOR_CHANGE
                and s.runs_seen >= MIN_RUNS_FOR_CHANGE
                and trusted(s)
            ]
            if len({a.size for a, _ in fits}) != 1:  # none, or another model's scales too
                fits = []
            a, b = (np.array([f[k] for f in fits], dtype=np.float64) for k in (0, 1))
            self._typical = (self.map.version, a, b)
        _, a, b = self._typical
        if len(a) < TYPICAL_SITES or not (math.isfinite(speed) and speed > 0.1):
            return None
        return np.asarray(np.median(a + b * math.log10(speed / REF_SPEED), axis=0))

    def _struck(self, i: int) -> str:
        """What candidate ``i`` is by how hard it strikes against the line's typical site at
        its speed (:meth:`typical`, raised to what the run's noise alone reaches there):
        :func:`struck_as`; "none" without a reference."""
        if not 0 <= i < len(self._peaks):
            return "none"
        peaks, speed, noise = self._signature(i)
        want = self.typical(speed)
        if want is None or want.size != peaks.size:
            return "none"
        return struck_as(peaks - above_noise(want, noise), self.struck)

    def span(self, position_m: float) -> None:
        """An odometer position (m) the run reached (the block ends)."""
        if math.isfinite(position_m):
            self._span = (min(self._span[0], position_m), max(self._span[1], position_m))

    def _vigilant_at(self, position_m: float) -> bool:
        """Whether a candidate at ``position_m`` (m, corrected), at no defect site, is judged
        at the vigilant point: the map has passed there on :data:`VIGILANT_RUNS` runs or more
        and holds no trusted benign site near (:func:`trusted`: a site seen on fewer than half
        the runs that passed it explains nothing, and may be a defect the detector let pass
        when it first appeared)."""
        if any(trusted(s) for s in self.map.within(position_m, self.rail, SHADOW_M)):
            return False
        return self.map.passes_at(position_m, self.rail) >= VIGILANT_RUNS

    def _with_vigilance(self, events: list[Event], final: bool = False) -> list[Event]:
        """``events`` judged where the map says more than the default point (module doc): at
        a defect site as at least its kind, at a vigilant place at the vigilant point; and the
        candidates the default point let pass (no event) that either makes a defect. A
        vigilant call waits until the run is :data:`FLAT_REACH_M` past it (or ``final``): a
        series of impacts one wheel turn apart is a wheel flat, not the rail."""
        out: list[Event] = []
        if self._outputs and self._decision is not None:
            for e in events:
                seen = self._outputs.pop(e.candidate, None) if e.stage == "final" else None
                self._sort(e, None if seen is None else seen[1], out, True)
            # What is left was called "none" by the default point and gave no event.
            for e, y in self._outputs.values():
                self._sort(e, y, out, False)
            self._outputs = {}
        else:
            out = list(events)
        reach = self._span[1]
        keep = []
        odo = np.asarray(self._odo) if self._pending else np.zeros(0)
        for default, called in self._pending:
            if not final and reach - called.position_m < FLAT_REACH_M:
                keep.append((default, called))
            elif not in_series(called.position_m, odo):
                out.append(called)
            elif default.kind != "none":
                out.append(default)
        self._pending = keep
        return sorted(out, key=lambda e: e.t)

    def _sort(self, e: Event, y: FloatArray | None, out: list[Event], given: bool) -> None:
        """Event ``e`` (``given`` by the back end, else a candidate it let pass) to ``out`` as
        the map judges it, or to the vigilant calls waiting."""
        j, vigilant = (e, False) if y is None else self._judged(e, y)
        if vigilant:
            self._pending.append((e, j))
        elif given or j.kind != "none":
            out.append(j)

    def _judged(self, e: Event, y: FloatArray) -> tuple[Event, bool]:
        """Event ``e`` (the default point's call) with the map's say (module doc), and whether
        the say is the vigilant point's."""
        assert self._decision is not None
        site = self._site(e)
        if site is not None and trusted(site):
            return e, False
        kv, score = self._decision.final(y, vigilant=True)
        if site is not None and site.is_defect:  # at least its kind
            if CLASSES.index(kv) < CLASSES.index(site.kind):
                kv = site.kind
                score = self._probability(y, kv)
        elif not self._vigilant_at(self._place(e)):
            return e, False
        elif kv != "break":
            struck = self._struck(self._by_start.get(e.candidate, -1))
            if CLASSES.index(struck) > CLASSES.index(kv):
                kv, score = struck, self._probability(y, struck)
        if CLASSES.index(kv) <= CLASSES.index(e.kind):  # none < crack < break
            return e, False
        return dataclasses.replace(e, kind=kv, score=score), site is None or not site.is_defect

    def _probability(self, y: FloatArray, kind: str) -> float:
        """The network's calibrated probability of ``kind`` for outputs ``y`` (0 without a
        calibration)."""
        assert self._decision is not None
        p = self._decision.probabilities(y)
        return 0.0 if p is None else float(np.atleast_2d(p)[0, CLASSES.index(kind)])

    def _place(self, e: Event) -> float:
        return float(self.alignment.apply(e.position_m))

    def _site(self, e: Event) -> Site | None:
        return self.map.near(self._place(e), self.rail)

    def annotate(self, events: list[Event], final: bool = False) -> list[Event]:
        """The events with corrected positions and ``known`` / ``change`` (module doc), the
        vigilant calls, and the change events of candidates the network called "none" (kind
        "crack", score 0). ``final``: the run's last events (the vigilant calls still waiting
        for the run to pass them are decided now)."""
        if self._changes:
            events = sorted(events + self._changes, key=lambda e: e.t)
            self._changes = []
        if self._defer:
            self._held += events
            return []
        out = []
        for e in self._with_vigilance(events, final):
            pos = self._place(e)
            i = self._by_start.get(e.candidate)
            if e.stage != "final" or e.kind == "none" or i is None:
                out.append(dataclasses.replace(e, position_m=pos))
                continue
            known = change = False
            site = self.map.near(pos, self.rail)
            if site is not None and not site.is_defect:
                # Cut by the recording's edge, its peaks are not the rail's: the site explains
                # an impact there, and no change can be told.
                verdict = "like" if self._cut[i] else site.compare(*self._signature(i))
                change = verdict == "change" and site.runs_seen > 0
                # A person's mark outweighs an unlike signature (another speed, another car),
                # never a change.
                like = verdict == "like" or (site.marked_known and verdict != "change")
                known = like and trusted(site)
            if not known:
                self._alarms.append((e.position_m, e.kind, e.candidate))
            out.append(dataclasses.replace(e, position_m=pos, known=known, change=change))
        return out

    def set_aside(self, candidate: int) -> None:
        """The caller did not report the alarm of ``candidate`` (the edge's two-rail pairing
        set it aside as a feature across both rails): its site is not made a defect site."""
        self._alarms = [a for a in self._alarms if a[2] != candidate]

    def finish(self, now: float | None = None, learn: bool = True) -> list[Event]:
        """End of the run: the map learns what the run saw (module doc). Returns the events
        held (``defer``), judged on the whole run's alignment, else []. ``learn`` False: the
        map is left as it is and what it would learn is kept in :attr:`record` (observations,
        span, alarms: the arguments of :meth:`TrackMap.observe`, over this memory's
        :attr:`rail`), for a caller that joins several runs' records into one (the edge's two
        rails) or sends them on."""
        if self._marks.size and self._anchors:
            self.alignment = align(self._anchors, self._marks)
        held: list[Event] = []
        if self._defer:
            self._defer, events, self._held = False, self._held, []
            held = self.annotate(events, final=True)
        fix = self.alignment.apply
        obs = [
            Observation(float(fix(x)), p, k, self.rail, v)
            for x, p, k, v, cut in zip(
                self._odo, self._peaks, self._kinds, self._speeds, self._cut, strict=True
            )
            if not cut
        ]
        span = None
        if self._span[0] <= self._span[1]:
            lo, hi = fix(self._span[0]), fix(self._span[1])
            span = (float(lo), float(hi))
        alarms = [(float(fix(x)), k, self.rail) for x, k, _ in self._alarms]
        self.record = (obs, span, alarms)
        if learn:
            self.map.observe(obs, span, alarms, time.time() if now is None else now, self.rail)
        return held
