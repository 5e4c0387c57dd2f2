"""Track memory: the sites along a line, learned run by run, so that only what is new alarms.

A :class:`TrackMap` holds :class:`Site` s: places along the line (chainage in m, the rail) where
the axle box is shaken, with the signature of what shook it: per wavelet scale log10 of the
candidate's peak detail (g), fitted against log10 speed over the runs that saw it, and its
spread about that fit. Sites come from
an asset register (``source="asset"``: joints, frogs, switches the railway knows of), from
candidates seen on earlier runs (``"learned"``, kind ``"feature"``), or from alarms (``"defect"``,
kind ``"crack"`` or ``"break"``).

The rules (docs/detection.md, "Track memory"):

- a detector run with a map (``Detector.detect(..., track_map=tm)``) first aligns its odometry
  on the landmarks it passes (railfbg.detect.align), then marks an event ``known`` where it
  matches a benign site held before the run with a like signature, then adds every candidate
  it saw to the map (:meth:`TrackMap.observe`);
- nothing dangerous is learned away: an event that is not known makes its site a defect site,
  which is never known and never evicted until :meth:`TrackMap.mark_repaired`;
- a known site whose peak grows by more than a factor 2 beyond its spread is a *change*: the
  event is reported (``known`` False, ``change`` True; a candidate the network called "none"
  gives an event of kind "crack") and the site becomes a defect site;
- ``confidence`` says how sure the map is of a site: runs that saw it over runs that passed it,
  shrunk towards 0 for few runs;
- the map also keeps its *coverage*: how many runs over each rail have passed each stretch of
  the line (:meth:`TrackMap.passes_at`), so that a detector knows where the map has looked and
  found nothing (railfbg.detect.memory judges a new candidate there at the vigilant operating
  point). A run covers the rails of the axle boxes that made it: ``Detector.detect`` is one
  axle box's run over its rail, the car's pipeline records both of its axle boxes as one run.

Files are JSON (format ``railfbg.trackmap``, version 1), written atomically.
"""

from __future__ import annotations

import bisect
import csv
import itertools
import json
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.errors import RailfbgError

FORMAT = "railfbg.trackmap"
VERSION = 1
SOURCES = ("asset", "learned", "defect")
RAILS = ("left", "right", "")
DEFECT_KINDS = ("crack", "break")
MAX_SITES = 5000
MAX_COVERAGE = 2000
"""Stretches the coverage keeps (the shortest are merged into a neighbour beyond it)."""
COVERAGE_STEP_M = 0.1
"""Span ends are rounded to this (m): runs that start a few cm apart make one stretch."""
"""Default bound on the sites of a map (a 400 km line with a joint every 100 m)."""
TOLERANCE_M = 1.5
"""Default matching radius (m) after alignment: an event's position error is well under a
metre once the odometry is aligned, and a wider radius would let a defect beside a feature
hide in the feature's site."""
SPREAD_PRIOR = 0.25
"""Prior spread (decades of log10 peak g) of a site's signature from run to run (speed, load,
sensor), worth :data:`SPREAD_PRIOR_WEIGHT` observations: a site seen once or twice at similar
speeds would otherwise have a spread near zero."""
SPREAD_PRIOR_WEIGHT = 2.0
"""Observations the prior spread is worth."""
NOISE_PEAK = 3.0
"""The peak (in the run's noise sigmas per scale) that noise alone reaches over a candidate's
span: a scale's peak below it says nothing of the site (see :meth:`Site.compare`)."""
REF_SPEED = 20.0
"""Speed (m/s) a signature is quoted at (``Site.mean``)."""
PRIOR_SLOPE = 0.8
"""Prior slope of log10 peak against log10 speed: impacts grow with speed, joints (measured on
the route corpus: 0.2-0.5) less than frogs and switches (1.3-2.1)."""
SLOPE_WEIGHT = 0.05
"""Weight of the prior slope, in units of the spread of log10 speed squared (about two runs
at speeds 10-30 m/s): a site seen at one speed keeps the prior slope."""
MIN_RUNS_FOR_CHANGE = 3
"""A change needs a signature from at least this many runs (fewer say too little)."""
LIKE_SIGMAS = 3.0
"""A candidate's signature is like its site's when no scale's log10 peak lies more than this
many spreads above the site's fit at the candidate's speed."""
CHANGE_FACTOR = 2.0
"""A known site's peak that grows by more than this factor beyond one spread above its fit is a
change (checked before the like band: a site with a wide spread calls a change sooner)."""

FloatArray = npt.NDArray[np.float64]


class TrackMapError(RailfbgError, ValueError):
    """A track map or asset file that cannot be read: one line naming the file (and line)."""


@dataclass
class Site:
    """One place along the line. ``chainage_m`` (m, the map's frame: the asset register's, else
    the first run's odometer), ``rail`` ("left", "right" or "" when unknown), ``kind`` (the
    asset kind, "feature" when learned, "crack"/"break" for a defect site), ``source`` (one of
    :data:`SOURCES`). Signature: ``n`` candidates seen and the sums of a per scale regression
    of y = log10 peak |detail| (g) on u = log10(speed / :data:`REF_SPEED`) (``su``, ``suu``,
    and per scale ``sy``, ``suy``, ``syy``; u = 0 where the speed is unknown), so that a frog
    passed at 10 m/s and at 30 m/s is still one signature. ``runs_seen`` / ``runs_passed``: runs that
    had a candidate here / runs whose span covered it; ``first_run``/``last_run`` (the map's
    run counter) and ``first_time``/``last_time`` (unix s) of the sightings (-1 / NaN: never
    seen). ``was``: for a defect site, the kind it had before (restored on repair), else ""."""

    chainage_m: float
    rail: str = ""
    kind: str = "feature"
    source: str = "learned"
    n: int = 0
    su: float = 0.0
    suu: float = 0.0
    sy: list[float] = field(default_factory=list)
    suy: list[float] = field(default_factory=list)
    syy: list[float] = field(default_factory=list)
    runs_seen: int = 0
    runs_passed: int = 0
    first_run: int = -1
    last_run: int = -1
    first_time: float = float("nan")
    last_time: float = float("nan")
    was: str = ""
    marked_known: bool = False
    """Marked a known feature (or a false alarm) by a person: known even when its signature is
    unlike (another speed, another car), never when it changes."""
    quiet_before: int = 0
    """Runs that had passed a learned site's place, seeing nothing there, before its first
    sighting: a site that appeared where the map had looked and found nothing is a newcomer
    (railfbg.detect.memory never trusts it to explain anything: a feature does not appear
    overnight, a defect does)."""

    @property
    def is_defect(self) -> bool:
        return self.source == "defect"

    @property
    def confidence(self) -> float:
        """How sure the map is that something benign is here, 0..1: runs seen over runs passed
        plus one (a site seen on 1 of 1 run is 0.5, on 4 of 4 runs 0.8); an asset counts as
        one sighting. 0 for a defect site (it is never trusted as benign)."""
        if self.is_defect:
            return 0.0
        if self.marked_known:
            return 1.0
        prior = 1 if self.source == "asset" else 0
        return (self.runs_seen + prior) / (self.runs_passed + prior + 1)

    def _fit(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per scale (intercept at u = 0, slope, residual sum of squares), the slope shrunk
        towards :data:`PRIOR_SLOPE`."""
        n = self.n
        sy, suy, syy = (np.asarray(v, dtype=np.float64) for v in (self.sy, self.suy, self.syy))
        ubar, ybar = self.su / n, sy / n
        sxx = max(self.suu - n * ubar**2, 0.0)
        sxy = suy - n * ubar * ybar
        syy_c = np.maximum(syy - n * ybar**2, 0.0)
        slope = (sxy + SLOPE_WEIGHT * PRIOR_SLOPE) / (sxx + SLOPE_WEIGHT)
        intercept = ybar - slope * ubar
        rss = np.maximum(syy_c - 2 * slope * sxy + slope**2 * sxx, 0.0)
        return intercept, slope, rss

    @property
    def mean(self) -> list[float]:
        """Per scale log10 peak |detail| (g) expected at :data:`REF_SPEED` (empty: none)."""
        return [] if self.n == 0 else self._fit()[0].tolist()

    def spread(self, speed: float = float("nan"), predictive: bool = False) -> FloatArray:
        """Per scale spread (decades) of the signature about its fit, with
        :data:`SPREAD_PRIOR` worth :data:`SPREAD_PRIOR_WEIGHT` observations (what ``railfbg
        trackmap show`` reports). ``predictive``: the spread :meth:`compare` judges with, that
        of the next candidate's log10 peak at
        ``speed`` (m/s; NaN: the reference speed): the residual spread of the runs seen (2
        parameters fitted) with the prior worth :data:`SPREAD_PRIOR_WEIGHT` observations,
        widened by the fit's own uncertainty there (few runs, or a speed far from those
        seen, make it wider)."""
        if self.n == 0:
            return np.full(len(self.sy), SPREAD_PRIOR)
        n, rss = self.n, self._fit()[2]
        k = SPREAD_PRIOR_WEIGHT
        if not predictive:
            return np.asarray(np.sqrt((rss + k * SPREAD_PRIOR**2) / (n + k)))
        var = (rss + k * SPREAD_PRIOR**2) / (max(n - 2, 0) + k)
        ubar = self.su / n
        sxx = max(self.suu - n * ubar**2, 0.0) + SLOPE_WEIGHT
        lever = 1.0 + 1.0 / n + (_u(speed) - ubar) ** 2 / sxx
        return np.asarray(np.sqrt(var * lever))

    def speed_fit(self) -> tuple[FloatArray, FloatArray]:
        """Per scale, the signature's log10 peak (g) at :data:`REF_SPEED` and its slope against
        log10 speed (``expected`` at speed v is the first plus the second times
        log10(v / REF_SPEED))."""
        a, b, _ = self._fit()
        return a, b

    def expected(self, speed: float) -> FloatArray:
        """Per scale log10 peak expected at ``speed`` (m/s; NaN: the reference speed)."""
        a, b, _ = self._fit()
        return np.asarray(a + b * _u(speed))

    def add(self, peaks: FloatArray, speed: float = float("nan")) -> None:
        """Add one candidate's log10 peaks, seen at ``speed`` (m/s, NaN unknown)."""
        if self.n == 0 or len(self.sy) != peaks.size:
            self.n, self.su, self.suu = 0, 0.0, 0.0
            self.sy, self.suy, self.syy = [[0.0] * peaks.size for _ in range(3)]
        u = _u(speed)
        self.n += 1
        self.su += u
        self.suu += u * u
        self.sy = (np.asarray(self.sy) + peaks).tolist()
        self.suy = (np.asarray(self.suy) + u * peaks).tolist()
        self.syy = (np.asarray(self.syy) + peaks**2).tolist()

    def compare(
        self,
        peaks: FloatArray,
        speed: float = float("nan"),
        noise: FloatArray | None = None,
    ) -> str:
        """The verdict on a candidate's log10 peaks (seen at ``speed`` m/s) against this site:
        "change" (some scale's peak more than :data:`CHANGE_FACTOR` times above the expected
        plus one spread, on a signature of :data:`MIN_RUNS_FOR_CHANGE` runs or more), "like"
        (no scale more than :data:`LIKE_SIGMAS` spreads above the expected) or "unlike". A site
        with no signature yet (an asset never passed) is like anything. ``noise``: the run's
        log10 noise sigma (g) per scale at the candidate, if known: what is expected at a scale
        is then at least the peak noise alone reaches there (:data:`NOISE_PEAK`), so a noisier
        run than the site's history neither makes a change nor an unlike signature."""
        if self.n == 0 or len(self.sy) != peaks.size:
            return "like"
        want = above_noise(self.expected(speed), noise)
        wide = self.spread(speed, predictive=True)
        grown = np.any(peaks - (want + wide) > math.log10(CHANGE_FACTOR))
        if grown and self.runs_seen >= MIN_RUNS_FOR_CHANGE:
            return "change"
        # What the map does not know of a site widens the band only up to the prior's: a
        # signature from two runs does not excuse a break four times its size.
        band = LIKE_SIGMAS * np.minimum(wide, SPREAD_PRIOR)
        # Weaker than the site's signature is like it: a frog passed faster than ever before
        # rings less than the fit's extrapolation says, and what is weaker than the feature
        # there is not a danger the map could tell apart from it.
        return "like" if bool(np.all(peaks - want <= band)) else "unlike"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("first_time", "last_time"):
            if not math.isfinite(d[k]):
                d[k] = None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Site:
        d = dict(d)
        for k in ("first_time", "last_time"):
            if d.get(k) is None:
                d[k] = float("nan")
        site = cls(**d)
        if site.source not in SOURCES or site.rail not in RAILS:
            raise ValueError(f"source {site.source!r} or rail {site.rail!r} unknown")
        if not math.isfinite(site.chainage_m) or not len(site.sy) == len(site.suy) == len(site.syy):
            raise ValueError("bad chainage or signature")
        return site


@dataclass(frozen=True)
class Observation:
    """One closed candidate of a run: position (m, corrected), its log10 peaks per scale, what
    the detector decided ("none", "crack", "break"), the rail and the speed."""

    position_m: float
    peaks: FloatArray
    kind: str
    rail: str = ""
    speed: float = float("nan")
    """m/s at the candidate (NaN unknown)."""


def same_rail(a: str, b: str) -> bool:
    """Whether rails ``a`` and ``b`` may be the same ("" unknown matches either)."""
    return not a or not b or a == b


def _nearest(sites: Iterable[Site], position_m: float, benign: bool = False) -> Site | None:
    """The site :meth:`TrackMap.near` picks among ``sites`` (all in reach)."""
    best: Site | None = None
    for s in sites:
        if benign and s.is_defect:
            continue
        d = abs(s.chainage_m - position_m)
        if (
            best is None
            or (s.is_defect and not best.is_defect)
            or (s.is_defect == best.is_defect and d < abs(best.chainage_m - position_m))
        ):
            best = s
    return best


def above_noise(want: FloatArray, noise: FloatArray | None) -> FloatArray:
    """Per scale log10 peaks ``want`` (g) raised to at least what the run's noise alone reaches
    there (:data:`NOISE_PEAK` sigmas of the log10 noise sigma ``noise``; unchanged where the
    noise is not known for every scale)."""
    if noise is None or noise.size != want.size:
        return want
    return np.asarray(np.log10(10.0**want + NOISE_PEAK * 10.0**noise))


def _source_of(was: str) -> str:
    """The source a defect site goes back to when cleared: an asset kind's, else learned."""
    return "asset" if was and was != "feature" else "learned"


def _u(speed: float) -> float:
    """log10(speed / REF_SPEED), 0 where the speed is unknown or not positive."""
    return math.log10(speed / REF_SPEED) if math.isfinite(speed) and speed > 0.1 else 0.0


class TrackMap:
    """The sites along a line (see the module doc). ``TrackMap()`` is empty and learns the line
    as runs go by; ``max_sites`` bounds it (least seen, oldest benign sites go first; defect
    sites are never evicted); ``tolerance_m`` is the matching radius (m)."""

    def __init__(
        self,
        sites: Iterable[Site] = (),
        *,
        runs: int = 0,
        max_sites: int = MAX_SITES,
        tolerance_m: float = TOLERANCE_M,
    ) -> None:
        if max_sites < 1 or not tolerance_m > 0:
            raise ValueError("TrackMap needs max_sites >= 1 and tolerance_m > 0")
        self.sites: list[Site] = sorted(sites, key=lambda s: s.chainage_m)
        self.runs = int(runs)
        """Runs recorded so far (the run counter of ``Site.first_run``/``last_run``)."""
        self.max_sites = int(max_sites)
        self.tolerance_m = float(tolerance_m)
        self.coverage: dict[str, list[tuple[float, float, int]]] = {}
        """Per rail ("" unknown), the (from m, to m, runs) stretches of the line the runs over
        that rail have passed, sorted, disjoint."""
        self._edits = 0  # changes made through the methods (the lookup index's key)
        self._index_of: tuple[tuple[int, int, int], FloatArray, list[Site]] | None = None
        self._cover_of: dict[str, tuple[tuple[int, int, int], FloatArray]] = {}

    def __len__(self) -> int:
        return len(self.sites)

    @property
    def version(self) -> tuple[int, int, int]:
        """Changes so far (the sites list, its length, the edits made through the methods): a
        key for what a reader derives from the map and keeps."""
        return (id(self.sites), len(self.sites), self._edits)

    # -- files ---------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "runs": self.runs,
            "max_sites": self.max_sites,
            "tolerance_m": self.tolerance_m,
            "sites": [s.to_dict() for s in self.sites],
            "coverage": {rail: [list(c) for c in cs] for rail, cs in self.coverage.items()},
        }

    def save(self, path: str | Path) -> None:
        """Write the map as JSON, atomically (a temporary file beside it, then a rename: a
        crash leaves the old map or the new one, never half of one)."""
        p = Path(path)
        text = json.dumps(self.to_dict(), indent=1)
        fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent or ".")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> TrackMap:
        """Read a map written by :meth:`save`; anything else is a :class:`TrackMapError`."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except OSError as exc:
            raise TrackMapError(f"{p}: cannot read ({exc.strerror or exc})") from None
        except (ValueError, UnicodeDecodeError) as exc:
            raise TrackMapError(f"{p}: not a track map (not JSON: {exc})") from None
        return cls.parse(data, str(p))

    @classmethod
    def parse(cls, data: Any, where: str) -> TrackMap:
        """The map of a decoded file or message (:meth:`to_dict`'s layout, format and
        version checked); anything else is a :class:`TrackMapError` starting with ``where``."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise TrackMapError(f"{where}: not a track map (format is not {FORMAT!r})")
        if data.get("version") != VERSION:
            raise TrackMapError(f"{where}: track map version {data.get('version')!r} unsupported")
        try:
            return cls.from_dict(data)
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise TrackMapError(f"{where}: bad track map contents ({exc})") from None

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrackMap:
        """The map of :meth:`to_dict`'s layout (a file's or a message's contents, the format
        already checked); a bad field is a KeyError, TypeError or ValueError."""
        sites = [Site.from_dict(d) for d in data["sites"]]
        tm = cls(
            sites,
            runs=int(data["runs"]),
            max_sites=int(data["max_sites"]),
            tolerance_m=float(data["tolerance_m"]),
        )
        for rail, stretches in dict(data.get("coverage", {})).items():  # older maps: none
            if rail not in RAILS:
                raise ValueError(f"coverage of an unknown rail {rail!r}")
            cover = []
            for lo, hi, n in stretches:
                a, b, k = float(lo), float(hi), int(n)
                if not (math.isfinite(a) and math.isfinite(b) and a < b and k > 0):
                    raise ValueError(f"bad coverage stretch {[lo, hi, n]!r}")
                cover.append((a, b, k))
            cover.sort()
            if any(x[1] > y[0] for x, y in itertools.pairwise(cover)):
                raise ValueError(f"coverage stretches of rail {rail!r} overlap")
            tm.coverage[rail] = cover
        return tm

    @classmethod
    def from_assets(cls, path: str | Path, **kwargs: Any) -> TrackMap:
        """A map from an asset register: CSV with a header ``chainage_m,kind[,rail]`` (kind
        any name, e.g. bolted_joint, frog, switch; rail left/right or empty). A bad row is a
        :class:`TrackMapError` naming the file and line."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise TrackMapError(f"{p}: cannot read ({exc.strerror or exc})") from None
        except UnicodeDecodeError:
            raise TrackMapError(f"{p}: not a text (CSV) file") from None
        rows = csv.reader(text.splitlines())
        header = [h.strip() for h in next(rows, [])]
        if header[:2] != ["chainage_m", "kind"] or header[2:] not in ([], ["rail"]):
            raise TrackMapError(
                f"{p}:1: the header must be chainage_m,kind[,rail], not {','.join(header)!r}"
            )
        sites = []
        for line, row in enumerate(rows, start=2):
            if not any(c.strip() for c in row):
                continue
            where = f"{p}:{line}"
            if len(row) not in (2, len(header)):
                raise TrackMapError(f"{where}: {len(row)} fields, expected {len(header)}")
            try:
                chainage = float(row[0])
            except ValueError:
                raise TrackMapError(f"{where}: chainage_m {row[0]!r} is not a number") from None
            if not math.isfinite(chainage):
                raise TrackMapError(f"{where}: chainage_m {row[0]!r} is not finite")
            kind = row[1].strip()
            if not kind or kind in DEFECT_KINDS:
                raise TrackMapError(f"{where}: kind {kind!r} is not an asset kind")
            rail = row[2].strip() if len(row) > 2 else ""
            if rail not in RAILS:
                raise TrackMapError(f"{where}: rail {rail!r} must be left, right or empty")
            sites.append(Site(chainage, rail, kind, "asset"))
        return cls(sites, **kwargs)

    # -- queries and marks -----------------------------------------------------------------

    def within(
        self, position_m: float, rail: str = "", tolerance_m: float | None = None
    ) -> list[Site]:
        """The sites on ``rail`` (either side unknown matches any) within the tolerance (m,
        default the map's) of ``position_m``, nearest chainage order aside. A bisection of the
        sites sorted by chainage (kept while ``sites`` is the same list of the same length and
        the map's methods changed nothing): a lookup costs log(sites), not a scan."""
        tol = self.tolerance_m if tolerance_m is None else tolerance_m
        x, order = self._index()
        lo = int(np.searchsorted(x, position_m - tol, side="left"))
        hi = int(np.searchsorted(x, position_m + tol, side="right"))
        return [s for s in order[lo:hi] if same_rail(rail, s.rail)]

    def _index(self) -> tuple[FloatArray, list[Site]]:
        key = self.version
        if self._index_of is None or self._index_of[0] != key:
            order = sorted(self.sites, key=lambda s: s.chainage_m)
            x = np.array([s.chainage_m for s in order], dtype=np.float64)
            self._index_of = (key, x, order)
        return self._index_of[1], self._index_of[2]

    def near(
        self,
        position_m: float,
        rail: str = "",
        tolerance_m: float | None = None,
        benign: bool = False,
    ) -> Site | None:
        """The nearest site on ``rail`` (either side unknown matches any) within the tolerance
        of ``position_m``, or None. A defect site wins over a benign one in reach: what is near
        a defect is judged by the defect. ``benign``: the nearest benign site, defects aside."""
        return _nearest(self.within(position_m, rail, tolerance_m), position_m, benign)

    def landmarks(self, rail: str = "") -> FloatArray:
        """Chainages (m) of the sites a run can align on: assets, and benign learned sites with
        a confidence of 0.5 or more (seen on the one run that passed them, on 2 of 3, ...: not
        the one-off candidates of plain track). Sorted."""
        out = [
            s.chainage_m
            for s in self.sites
            if same_rail(rail, s.rail)
            and (s.source == "asset" or (s.runs_seen >= 1 and s.confidence >= 0.5))
        ]
        return np.array(sorted(out), dtype=np.float64)

    def mark_known(self, position_m: float, rail: str = "", kind: str = "feature") -> Site:
        """A person says what is at ``position_m`` is benign (a false alarm, a known feature):
        the site there (a new one if none) becomes a known benign site; a defect site's
        signature is kept, as what the feature looks like."""
        s = self.near(position_m, rail)
        if s is None:
            s = Site(float(position_m), rail, kind, "learned")
            self._insert(s)
        if s.is_defect:  # the feature it was (an asset stays one), else what the person says
            s.kind, s.source, s.was = s.was or kind, _source_of(s.was), ""
        s.marked_known = True
        self._edits += 1
        return s

    def mark_repaired(self, position_m: float, rail: str = "") -> Site | None:
        """A defect at ``position_m`` was repaired: its site is cleared (removed, or back to
        the feature it was, with a fresh signature: the repaired joint looks new). Returns the
        site cleared, None if no defect site is there."""
        s = self.near(position_m, rail)
        if s is None or not s.is_defect:
            return None
        if s.was:
            s.kind, s.source, s.was = s.was, _source_of(s.was), ""
            s.n, s.su, s.suu, s.sy, s.suy, s.syy = 0, 0.0, 0.0, [], [], []
            s.runs_seen = s.runs_passed = 0
        else:
            self.sites.remove(s)
        self._edits += 1
        return s

    def defects(self) -> list[Site]:
        return [s for s in self.sites if s.is_defect]

    def passes_at(self, position_m: float, rail: str = "") -> int:
        """How many recorded runs over ``rail`` passed ``position_m`` (m, the map's frame)."""
        return int(self._passes(np.array([position_m], dtype=np.float64), rail)[0])

    def _passes(self, x: FloatArray, rail: str) -> npt.NDArray[np.int64]:
        stretches = self.coverage.get(rail)
        if not stretches:
            return np.zeros(x.size, dtype=np.int64)
        key = (id(stretches), len(stretches), self._edits)
        cached = self._cover_of.get(rail)
        if cached is None or cached[0] != key:
            cached = (key, np.array(stretches, dtype=np.float64))
            self._cover_of[rail] = cached
        c = cached[1]
        i = np.searchsorted(c[:, 0], x, side="right") - 1
        inside = (i >= 0) & (x <= c[np.maximum(i, 0), 1])
        return np.where(inside, c[np.maximum(i, 0), 2], 0).astype(np.int64)

    def _cover(self, lo: float, hi: float, rail: str) -> None:
        """One more run over ``rail`` passed [lo, hi] (m): the coverage counts it (see
        :data:`MAX_COVERAGE`)."""
        step = COVERAGE_STEP_M
        lo, hi = math.floor(lo / step) * step, math.ceil(hi / step) * step
        old = self.coverage.get(rail, [])
        cuts = np.unique(np.array([lo, hi, *(x for c in old for x in c[:2])]))
        mids = 0.5 * (cuts[:-1] + cuts[1:])
        counts = self._passes(mids, rail) + ((mids >= lo) & (mids <= hi))
        out: list[tuple[float, float, int]] = []
        for a, b, n in zip(cuts[:-1].tolist(), cuts[1:].tolist(), counts.tolist(), strict=True):
            if n == 0:
                continue
            if out and out[-1][1] == a and out[-1][2] == n:
                out[-1] = (out[-1][0], b, n)
            else:
                out.append((a, b, n))
        while len(out) > MAX_COVERAGE:
            # The shortest stretch joins a touching neighbour, counted at the lower of the two
            # (the map never claims to have looked more often than it did), or is dropped.
            i = min(range(len(out)), key=lambda k: out[k][1] - out[k][0])
            touching = [
                k
                for k in (i - 1, i + 1)
                if 0 <= k < len(out) and out[min(i, k)][1] == out[max(i, k)][0]
            ]
            if not touching:
                del out[i]
                continue
            a, b = sorted((i, touching[0]))
            out[a : b + 1] = [(out[a][0], out[b][1], min(out[a][2], out[b][2]))]
        self.coverage[rail] = out

    # -- learning --------------------------------------------------------------------------

    def observe(
        self,
        observations: Sequence[Observation],
        span_m: tuple[float, float] | None,
        alarms: Sequence[tuple[float, str, str]] = (),
        now: float | None = None,
        rails: str | Sequence[str] = "",
    ) -> None:
        """Record one run over ``rails`` (a rail, or the rails of a car's axle boxes that ran
        together; "" unknown): every candidate it saw (``observations``, corrected positions),
        the span it covered (m, for the coverage of each rail and the ``runs_passed`` of the
        sites on them) and its ``alarms`` (position m, kind, rail: the events not known), whose
        sites become defect sites. Then bound the map."""
        self.runs += 1
        run = self.runs
        t = float(now) if now is not None else float("nan")
        covered = (rails,) if isinstance(rails, str) else tuple(dict.fromkeys(rails))
        if span_m is not None:
            lo, hi = min(span_m), max(span_m)
            for rail in covered:
                self._cover(lo, hi, rail)
            for s in self.sites:
                on_rail = any(same_rail(r, s.rail) for r in covered)
                if on_rail and lo - self.tolerance_m <= s.chainage_m <= hi + self.tolerance_m:
                    s.runs_passed += 1
        seen: set[int] = set()
        created: set[int] = set()  # sites this run found first: nothing was there before
        # The run's candidates match the sites as they were before it (one index, and no
        # dependence on the order of the candidates), and the sites it created.
        before = self.within
        fresh_x: list[float] = []
        fresh: list[Site] = []
        tol = self.tolerance_m
        for o in observations:
            lo = bisect.bisect_left(fresh_x, o.position_m - tol)
            hi = bisect.bisect_right(fresh_x, o.position_m + tol)
            new = [f for f in fresh[lo:hi] if same_rail(o.rail, f.rail)]
            found = _nearest(before(o.position_m, o.rail) + new, o.position_m)
            if found is None:
                s = Site(float(o.position_m), o.rail, "feature", "learned")
                # Every run the coverage counts here passed it, seeing nothing (and this one).
                s.runs_passed = max(1, self.passes_at(s.chainage_m, o.rail))
                s.quiet_before = s.runs_passed - 1
                k = bisect.bisect_left(fresh_x, s.chainage_m)
                fresh_x.insert(k, s.chainage_m)
                fresh.insert(k, s)
                created.add(id(s))
            else:
                s = found
            if s.source == "learned" and not s.is_defect and s.n:
                # A learned site's place is the mean of its sightings (the map's frame).
                s.chainage_m += (o.position_m - s.chainage_m) / (s.n + 1)
            s.add(np.asarray(o.peaks, dtype=np.float64), o.speed)
            if id(s) not in seen:
                seen.add(id(s))
                s.runs_seen += 1
                if s.first_run < 0:
                    s.first_run, s.first_time = run, t
                s.last_run, s.last_time = run, t
        self.sites.extend(fresh)
        self._edits += 1
        for pos, kind, rail in alarms:
            hit = self.near(pos, rail)
            if hit is None:
                self._insert(Site(float(pos), rail, kind, "defect", first_run=run, last_run=run))
            elif not hit.is_defect:
                was = "" if id(hit) in created else hit.kind
                hit.was, hit.kind, hit.source, hit.marked_known = was, kind, "defect", False
            elif kind == "break":
                hit.kind = "break"  # a crack that became a break stays a break
        self.sites.sort(key=lambda x: x.chainage_m)
        self._edits += 1
        self._bound()

    def _insert(self, s: Site) -> None:
        self.sites.append(s)
        self.sites.sort(key=lambda x: x.chainage_m)
        self._edits += 1

    def _bound(self) -> None:
        extra = len(self.sites) - self.max_sites
        if extra <= 0:
            return
        benign = [s for s in self.sites if not s.is_defect and not s.marked_known]
        # Learned before assets, the least seen first, the longest unseen first among those.
        benign.sort(key=lambda s: (s.source == "asset", s.runs_seen, s.last_run))
        drop = {id(s) for s in benign[:extra]}
        self.sites = [s for s in self.sites if id(s) not in drop]
        self._edits += 1


def peaks_of(features: FloatArray, feature_set: int, levels: int) -> FloatArray:
    """A candidate's log10 peak |detail| (g) per scale from its feature vector (set 4 drops the
    noise-relative peaks that sets 1-3 put first: railfbg.detect.candidates)."""
    lo = 0 if feature_set == 4 else levels
    return np.asarray(features[lo : lo + levels], dtype=np.float64)
