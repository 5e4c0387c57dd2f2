"""Candidate events and their event-level features: the two-stage detector's first stage.

Stage 1 finds *that* something happened: the activity ``max_j u_j`` (each scale's detail in
units of its running noise level, railfbg.detect.noise.NoiseStream) rises above ``tau``, by
default the universal threshold sqrt(2 ln N) for N = one minute of samples (4.69 at 1 kHz:
Gaussian noise alone crosses it about once a minute per scale, so the network is not asked to
sort through noise), and the candidate lasts until the activity
has stayed below ``tau`` for ``hold`` samples (or ``max_len`` is reached). Stage 2 (the RBF
network) decides *what* happened from one feature vector per candidate, computed over the
candidate plus ``context`` samples either side:

per scale j:   log(1 + peak u_j), log10(peak |d_j|) (model units, g), log(1 + energy of u_j),
               the fraction of the span with u_j above tau, and the lag of scale j's peak
               after the finest scale's (s);
per candidate: log of its length (s), the number of separate impacts (finest-scale peaks above
               tau at least ``impact_gap`` apart), and the coarsest scale's energy after its
               first impact minus before, over the total (symmetry).

The physics behind them: a crack or squat is one short impact whose energy stays in the fine
scales; a joint or frog is a longer dip with a second impact (gap then step, wing rail then
nose) and energy down to the coarse scales; corrugation is many regular impacts; a break is one
large impact followed by the cut rail's ringing. The candidate's time is its largest finest-
scale impact (where the wheel struck), which gives its position.

Early look: ``early`` samples (20 ms at 1 kHz) after a candidate's first impact (the finest
scale above ``tau``: coarse scales, aligned, rise a little before it), while the candidate is
still open, the stream also gives an :class:`EarlyCandidate`: the same features over the span
from the candidate's context before it to that sample. A separate network trained on exactly these (see
railfbg.detect.training) can then call a break before the candidate closes, which is what lets
an alert reach the wayside within the filters' delay plus a few tens of ms; the candidate's full
classification follows when it closes. Every closed :class:`Candidate` carries its early features
too (None if it had no impact), so training needs no second pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from railfbg.detect.noise import NoiseConfig, NoiseStream

FloatArray = npt.NDArray[np.float64]
U_MAX = 1000.0
"""Noise-unit magnitudes are clipped here in the features (60 dB above the noise)."""


@dataclass(frozen=True)
class CandidateConfig:
    """Stage 1 and the feature span, in samples at the model rate; ``tau`` in noise units
    (None = sqrt(2 ln(60 fs))); the running noise level as :class:`NoiseConfig`."""

    hold: int = 60
    max_len: int = 600
    context: int = 30
    impact_gap: int = 8
    early: int = 20
    tau: float | None = None
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    features: int = 4
    """Feature set: 4 (set 3 without the inputs measured in units of the running noise level:
    the shipped one), 3 (set 2 and the event's time-scale energy map), 2 (the physics- and
    scale-aware set, :func:`_features_v2`) or 1 (the first design's). See :data:`RELATIVE`."""

    def __post_init__(self) -> None:
        if self.features not in (1, 2, 3, 4):
            raise ValueError(
                f"CandidateConfig.features must be 1, 2, 3 or 4, not {self.features!r}"
            )
        for name in ("hold", "max_len", "context", "impact_gap", "early"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"CandidateConfig.{name} must be >= 1")
        if self.hold < self.context:
            raise ValueError("CandidateConfig.hold must be >= context (the span after an end)")
        if self.early > self.hold:
            raise ValueError("CandidateConfig.early must be <= hold (its span is kept until then)")
        if self.tau is not None and not (math.isfinite(self.tau) and self.tau > 0):
            raise ValueError(f"CandidateConfig.tau must be > 0, not {self.tau}")

    def n_features(self, levels: int) -> int:
        if self.features == 1:
            return 5 * levels + 3
        n3 = 5 * levels + 5 + len(ENERGY_WINDOWS) * levels
        if self.features == 4:
            return n3 - len(relative_inputs(levels))
        return n3 if self.features == 3 else 5 * levels + 5


@dataclass(frozen=True)
class Candidate:
    """A stage-1 event: samples ``start``..``end`` (exclusive), its impact sample and features."""

    start: int
    end: int
    impact: int
    features: FloatArray
    amplitude: float
    """Largest finest-scale detail over the span with its context (model units)."""
    early_features: FloatArray | None
    """Its :class:`EarlyCandidate`'s features (None: no finest-scale impact, no early look)."""
    noise: FloatArray | None = None
    """Per scale, the running noise level (sigma, model units) over its span: what noise alone
    would have given there (a track map compares signatures above it)."""
    cut: bool = False
    """Its span lies within the cascade's reach of the recording's start or end, where the
    wavelet details are partly those of the quiet before the first sample or of the zeros
    padded after the last (a step from the signal's last value, not the rail): set by the back
    end (railfbg.detect.backend); a track map neither learns it nor judges it (its peaks are
    not the rail's)."""


@dataclass(frozen=True)
class EarlyCandidate:
    """An open candidate's first look (see the module doc), taken at sample ``at``: ``early``
    samples after its first impact."""

    start: int
    at: int
    impact: int
    features: FloatArray
    amplitude: float


Item = Candidate | EarlyCandidate


class CandidateStream:
    """Aligned details float64[n, levels] (model units) in, closed candidates out."""

    def __init__(self, levels: int, fs: float, config: CandidateConfig) -> None:
        self.levels = levels
        self.fs = float(fs)
        self.config = config
        self.tau = config.tau if config.tau is not None else math.sqrt(2.0 * math.log(60.0 * fs))
        self.reset()

    def reset(self) -> None:
        self._noise = NoiseStream(self.levels, self.config.noise)
        c = self.config.context
        self._u = np.zeros((c, self.levels))  # history before the first sample: quiet
        self._a = np.zeros((c, self.levels))
        self._base = -c  # sample index of buffer row 0
        self._n = 0  # samples whose noise level is known
        self._start: int | None = None
        self._last = 0  # last active sample of the open candidate
        self._early: EarlyCandidate | None = None  # the open candidate's early look
        self._first_hit: int | None = None  # its first finest-scale impact

    @property
    def undecided_from(self) -> int:
        """The earliest sample a candidate still to come can start at: the open candidate's
        start, else the first sample whose noise level is not known yet."""
        return self._start if self._start is not None else self._n

    def open_candidate(self) -> tuple[int, int, float] | None:
        """The open candidate as seen so far: (start, largest finest-scale impact sample, its
        magnitude in model units), or None."""
        if self._start is None:
            return None
        lo = self._start - self._base
        k = int(np.argmax(self._a[lo:, 0]))
        return self._start, self._start + k, float(self._a[lo + k, 0])

    def process(self, d: FloatArray) -> list[Item]:
        """Feed aligned details float64[n, levels]; returns the early looks taken and the
        candidates closed, in the order they happened."""
        return self._feed(*self._noise.process(d))

    def flush(self) -> list[Item]:
        """End of the recording: the open candidate closes; the stream starts afresh."""
        out = self._feed(*self._noise.process(np.zeros((0, self.levels)), final=True))
        # Quiet padding: the context after the last sample, and the early look's span.
        pad = max(self.config.context, self.config.early + 1)
        out += self._feed(np.zeros((pad, self.levels)), np.ones((pad, self.levels)), ending=True)
        if self._start is not None:
            out.append(self._close(self._last + 1))
        self.reset()
        return out

    def _feed(self, d: FloatArray, sigma: FloatArray, ending: bool = False) -> list[Item]:
        a = np.abs(d)
        u = a / sigma
        self._u = np.vstack([self._u, u])
        self._a = np.vstack([self._a, a])
        first = self._n
        self._n += 0 if ending else u.shape[0]
        cfg = self.config
        out: list[Item] = []
        hot = np.flatnonzero(u.max(axis=1) >= self.tau)
        active: list[int] = [] if ending else [int(k) + first for k in hot]
        fine: list[bool] = [] if ending else (u[hot, 0] >= self.tau).tolist()
        for k, hit in zip(active, fine, strict=True):
            if self._first_hit is not None and k > self._first_hit + cfg.early:
                self._look(out)
            if self._start is not None and (
                k - self._last > cfg.hold or k - self._start >= cfg.max_len
            ):
                out.append(self._close(self._last + 1))
            if self._start is None:
                self._start = k
            if hit and self._first_hit is None:
                self._first_hit = k
            self._last = k
        end_seen = first + u.shape[0]
        if self._first_hit is not None and end_seen - 1 >= self._first_hit + cfg.early:
            self._look(out)
        if self._start is not None and end_seen - 1 - self._last >= cfg.hold + cfg.context:
            out.append(self._close(self._last + 1))
        self._trim()
        return out

    def _look(self, out: list[Item]) -> None:
        """The open candidate's early look, once (its span is in the buffer: early <= hold)."""
        if self._early is not None or self._start is None or self._first_hit is None:
            return
        start, c = self._start, self.config.context
        at = self._first_hit + self.config.early
        lo, hi = start - c - self._base, at + 1 - self._base
        u, a = self._u[max(lo, 0) : hi], self._a[max(lo, 0) : hi]
        impact = start + int(np.argmax(self._u[start - self._base : hi, 0]))
        feats = event_features(u, a, self.tau, self.fs, self.config)
        self._early = EarlyCandidate(start, at, impact, feats, float(a[:, 0].max()))
        out.append(self._early)

    def _close(self, end: int) -> Candidate:
        if self._start is None:
            raise RuntimeError("no open candidate to close")
        start, self._start = self._start, None
        c = self.config.context
        lo, hi = start - c - self._base, end + c - self._base
        u, a = self._u[max(lo, 0) : hi], self._a[max(lo, 0) : hi]
        impact = start + int(np.argmax(self._u[start - self._base : end - self._base, 0]))
        feats = event_features(u, a, self.tau, self.fs, self.config)
        if self._first_hit is not None and self._early is None:
            raise RuntimeError("candidate closed before its early look")  # early <= hold
        early, self._early, self._first_hit = self._early, None, None
        ef = None if early is None else early.features
        return Candidate(start, end, impact, feats, float(a[:, 0].max()), ef, _sigma(u, a))

    def _trim(self) -> None:
        # Keep what an open candidate (or the next one's context) may still need.
        keep_from = (self._start if self._start is not None else self._n) - self.config.context
        drop = max(keep_from - self._base, 0)
        if drop:
            self._u = self._u[drop:]
            self._a = self._a[drop:]
            self._base += drop


def _sigma(u: FloatArray, a: FloatArray) -> FloatArray:
    """Per scale the median running noise level (model units) over a span, from its noise-unit
    magnitudes ``u`` and magnitudes ``a`` (u = a / sigma; NaN where u is 0 throughout)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(u > 0, a / np.where(u > 0, u, 1.0), np.nan)
    out = np.full(u.shape[1], np.nan)
    for j in range(u.shape[1]):
        col = s[:, j][np.isfinite(s[:, j])]
        if col.size:
            out[j] = float(np.median(col))
    return out


def event_features(
    u: FloatArray, a: FloatArray, tau: float, fs: float, cfg: CandidateConfig
) -> FloatArray:
    """One candidate's feature vector float64[cfg.n_features(levels)] (see the module doc) from
    its span's noise-unit magnitudes ``u`` and magnitudes ``a`` (float64[m, levels])."""
    if cfg.features == 4:
        full = _features_v2(u, a, tau, fs, replace(cfg, features=3))
        return np.delete(full, relative_inputs(u.shape[1]))
    if cfg.features >= 2:
        return _features_v2(u, a, tau, fs, cfg)
    levels = u.shape[1]
    out = np.empty(cfg.n_features(levels))
    peaks = u.argmax(axis=0)
    # Far above the noise, "how far" stops telling anything (a quiet sensor makes every
    # event huge): clipping keeps such events inside what the network was trained on.
    u = np.minimum(u, U_MAX)
    out[0:levels] = np.log1p(u.max(axis=0))
    out[levels : 2 * levels] = np.log10(a.max(axis=0) + 1e-6)
    out[2 * levels : 3 * levels] = np.log1p((u**2).sum(axis=0))
    out[3 * levels : 4 * levels] = (u > tau).mean(axis=0)
    out[4 * levels : 5 * levels] = (peaks - peaks[0]) / fs
    out[-3] = math.log(u.shape[0] / fs)
    above = np.flatnonzero(u[:, 0] >= tau)
    impacts = 1 + int(np.sum(np.diff(above) >= cfg.impact_gap)) if above.size else 0
    out[-2] = impacts
    e = u[:, -1] ** 2
    first = int(above[0]) if above.size else int(peaks[0])
    after, before = float(e[first:].sum()), float(e[:first].sum())
    out[-1] = (after - before) / (after + before + 1e-12)
    return out


def relative_inputs(levels: int) -> list[int]:
    """The inputs of set 3 measured in units of the running noise level (each scale's peak and
    the coarse activity before the impact), which set 4 leaves out: they change with the noise
    alone, and a detector leaning on them finds fewer breaks on cleaner signals (measured:
    docs/detection.md)."""
    return [*range(levels), 5 * levels + 4]


ENERGY_WINDOWS = ((-40, -10), (-10, -2), (-2, 3), (3, 12), (12, 40), (40, 100))
"""Windows (samples, from the finest scale's largest impact) of feature set 3's energy map."""
RING_AT = (6, 36)
"""Ring-down window after a scale's peak (samples): where a free rail end or a wheel still rings
and a single impact (a crack, a spike) has died away."""
PEAK_HALF = 3
"""Half-width (samples) of the window around a peak that holds the impact itself."""


def _features_v2(
    u: FloatArray, a: FloatArray, tau: float, fs: float, cfg: CandidateConfig
) -> FloatArray:
    """Feature set 2: per scale j, (1) log(1 + peak u_j), relative to the running level;
    (2) log10 peak |d_j| in model units (g), absolute; (3) the scale's share of the span's
    energy (the spectrum's shape, free of gain and noise); (4) the ring-down: log10 of the
    energy 6-36 samples after the scale's peak over the energy within 3 samples of it; (5) the
    lag of the scale's peak after the finest scale's (s). Per candidate: log length (s), the
    number of separate impacts (finest scale above tau, ``impact_gap`` apart; at most 10), the
    coarsest scale's energy after its first impact minus before over the total, the interval
    (s) from the first impact to the largest other one (the far end of a gap, a frog's nose
    after its wing rail; 0 for one impact), and the coarsest scale's activity (mean u^2, log)
    before the first impact (a joint's dip or a frog's ramp comes before the impact)."""
    m, levels = u.shape
    out = np.empty(cfg.n_features(levels))
    peaks = a.argmax(axis=0)
    uc = np.minimum(u, U_MAX)
    e = a**2
    total = e.sum(axis=0)
    out[0:levels] = np.log1p(uc.max(axis=0))
    out[levels : 2 * levels] = np.log10(a.max(axis=0) + 1e-6)
    out[2 * levels : 3 * levels] = total / (total.sum() + 1e-300)
    cs = np.vstack([np.zeros((1, levels)), np.cumsum(e, axis=0)])
    for j in range(levels):
        p = int(peaks[j])

        def window(lo: int, hi: int, j: int = j) -> float:
            lo, hi = min(max(lo, 0), m), min(max(hi, 0), m)
            return float(cs[hi, j] - cs[lo, j])

        at_peak = window(p - PEAK_HALF, p + PEAK_HALF + 1)
        after = window(p + RING_AT[0], p + RING_AT[1])
        out[3 * levels + j] = math.log10((after + 1e-12) / (at_peak + 1e-12))
    out[4 * levels : 5 * levels] = (peaks - peaks[0]) / fs
    above = np.flatnonzero(u[:, 0] >= tau)
    n2 = 5 * levels + 5
    out[n2 - 5] = math.log(m / fs)
    first = int(above[0]) if above.size else int(peaks[0])
    interval = 0.0
    if above.size:
        cuts = np.flatnonzero(np.diff(above) >= cfg.impact_gap) + 1
        groups = np.split(above, cuts)
        out[n2 - 4] = min(len(groups), 10)
        if len(groups) > 1:
            tops = [int(g[np.argmax(a[g, 0])]) for g in groups]
            other = max(tops[1:], key=lambda k: a[k, 0])
            interval = (other - tops[0]) / fs
    else:
        out[n2 - 4] = 0
    coarse = e[:, -1]
    after_e, before_e = float(coarse[first:].sum()), float(coarse[:first].sum())
    out[n2 - 3] = (after_e - before_e) / (after_e + before_e + 1e-12)
    out[n2 - 2] = interval
    pre = uc[: max(first - PEAK_HALF, 0), -1]
    out[n2 - 1] = math.log1p(float(np.mean(pre**2))) if pre.size else 0.0
    if cfg.features == 3:
        # The event's time-scale energy map: each scale's energy in windows around the finest
        # scale's largest impact, as shares of that scale's energy (a shape, free of gain).
        p0 = int(peaks[0])
        for w, (lo, hi) in enumerate(ENERGY_WINDOWS):
            lo_, hi_ = min(max(p0 + lo, 0), m), min(max(p0 + hi, 0), m)
            out[n2 + w * levels : n2 + (w + 1) * levels] = (cs[hi_] - cs[lo_]) / (total + 1e-300)
    return out
