"""Evaluating detectors on passes they never saw: event matching, the figures, the report.

Each test pass is run at each SNR through each detector (``Detector.detect`` with the pass's
odometry). An event within ``radius_m`` of a defect's span is a detection of it (the highest
score among them gives its class; its localisation error is the distance from the event's
position to where the wheel meets the defect); an event within ``radius_m`` of a track feature's
span is a false alarm on that feature; any other event is a false alarm on plain track, whose
length is the pass's distance less the stretches around its items.

A detector with an early network is also judged on its early events alone (the alerts an edge
sends 20 ms after an impact, before the candidate closes): how many breaks get one, how many
track features and how much plain track raise one, and how soon.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.detect.corpus import Pass
from railfbg.detect.dataset import add_noise
from railfbg.detect.detector import Detector
from railfbg.detect.events import Event

FloatArray = npt.NDArray[np.float64]

TEST_SNRS = (100.0, 30.0, 10.0, 5.0, 3.0)
DEFECT_CLASS = {"crack": "crack", "squat": "crack", "break": "break"}
CLASSES = ("none", "crack", "break")


@dataclass(frozen=True)
class Outcome:
    """What one detector did on one pass at one SNR."""

    pass_index: int
    snr: float
    speed: float
    truth: str
    """"none", "crack" or "break" (the pass's defect class; features and plain are "none")."""
    item_kind: str | None
    size_m: float
    """Defect depth (crack, squat) or gap (break), m; NaN otherwise."""
    predicted: str
    """The class of the matched event ("none" if missed), or for a defect-free pass the class
    of its strongest event ("none" if silent)."""
    loc_error_m: float
    feature_kind: str | None
    """The track feature in the pass (joint, frog, ...), if any."""
    feature_alarm: bool
    plain_alarms: int
    plain_m: float
    latency_s: float
    """From the wheel meeting the defect to the detector reporting it (NaN if missed)."""
    early_predicted: str = "none"
    """As ``predicted``, from the early events alone ("break" or "none")."""
    early_feature_alarm: bool = False
    early_plain_alarms: int = 0
    early_latency_s: float = float("nan")
    variant: str = "white"
    """The sensor: "white" (ideal, white noise at ``snr``) or "sensor" (a random gain, noise
    colour and spikes: railfbg.detect.dataset.SensorNoise)."""


@dataclass
class Summary:
    """Figures of one detector over a set of outcomes."""

    n: int = 0
    recall: dict[str, float] = field(default_factory=dict)
    detected: dict[str, float] = field(default_factory=dict)
    precision: dict[str, float] = field(default_factory=dict)
    confusion: list[list[int]] = field(default_factory=list)
    features: int = 0
    feature_alarms_per_1000: float = float("nan")
    plain_km: float = 0.0
    plain_alarms_per_100km: float = float("nan")
    loc_p95_m: float = float("nan")
    latency_p99_s: float = float("nan")
    early_break_recall: float = float("nan")
    """Share of breaks with an early event on them."""
    early_feature_alarms_per_1000: float = float("nan")
    early_plain_alarms_per_100km: float = float("nan")
    early_latency_p99_s: float = float("nan")


def _size(item: Mapping[str, Any]) -> float:
    params = item.get("params", {})
    if item["kind"] == "break":
        return float(params.get("gap", math.nan))
    return float(params.get("depth", math.nan))


def judge(
    p: Pass,
    events: Sequence[Event],
    index: int,
    snr: float,
    radius_m: float,
    reported_s: Sequence[float],
) -> Outcome:
    """Match one pass's events to its items."""
    t_meet = {
        i: float(np.interp(item["start"], p.x, np.arange(p.x.size) / p.fs))
        for i, item in enumerate(p.items)
    }
    return match(
        p.items,
        float(p.x[0]),
        float(p.x[-1]),
        np.array([e.position_m for e in events]),
        [e.kind for e in events],
        np.array([e.score for e in events]),
        index=index,
        snr=snr,
        speed=p.speed,
        radius_m=radius_m,
        latency=lambda item, best: reported_s[best] - t_meet[item],
    )


def match(
    items: Sequence[Mapping[str, Any]],
    x0: float,
    x1: float,
    pos: FloatArray,
    kinds: Sequence[str],
    scores: FloatArray,
    *,
    index: int,
    snr: float,
    speed: float,
    radius_m: float,
    latency: Callable[[int, int], float] | None = None,
) -> Outcome:
    """The outcome of events at positions ``pos`` (m) with ``kinds`` and ``scores`` on a pass
    from ``x0`` to ``x1`` (m) over ``items`` (see the module doc); ``latency(item, event)``
    gives a detection's latency (s) when known."""
    used = np.zeros(len(kinds), dtype=bool)
    truth, kind, size, predicted, loc, lat = "none", None, math.nan, "none", math.nan, math.nan
    feature_alarm = False
    feature_kind = None
    covered = 0.0
    for i_item, item in enumerate(items):
        lo, hi = item["start"] - radius_m, item["end"] + radius_m
        covered += hi - lo
        near = (pos >= lo) & (pos <= hi) if pos.size else np.zeros(0, dtype=bool)
        used |= near
        cls = DEFECT_CLASS.get(item["kind"])
        if cls is None:
            feature_kind = item["kind"]
            feature_alarm = feature_alarm or bool(near.any())
            continue
        truth, kind, size = cls, item["kind"], _size(item)
        if near.any():
            best = max((int(i) for i in np.flatnonzero(near)), key=lambda i: scores[i])
            predicted = kinds[best]
            loc = float(np.min(np.abs(pos[near] - item["start"])))
            if latency is not None:
                lat = latency(i_item, best)
    if truth == "none" and len(kinds):
        predicted = kinds[int(np.argmax(scores))]
    return Outcome(
        pass_index=index,
        snr=snr,
        speed=speed,
        truth=truth,
        item_kind=kind,
        size_m=size,
        predicted=predicted,
        loc_error_m=loc,
        feature_kind=feature_kind,
        feature_alarm=feature_alarm,
        plain_alarms=int((~used).sum()),
        plain_m=max(x1 - x0 - covered, 0.0),
        latency_s=lat,
    )


def run(
    detector: Detector,
    passes: Iterable[Pass],
    snrs: Sequence[float] = TEST_SNRS,
    *,
    seed: int = 0,
    radius_m: float = 3.0,
    block: int = 20,
    progress: Callable[[int], None] | None = None,
) -> list[Outcome]:
    """Outcomes of ``detector`` on every pass at every SNR (noise seeded per pass and SNR),
    streamed in blocks of ``block`` samples so that latency is what the car would see."""
    out = []
    for i, p in enumerate(passes):
        for k, snr in enumerate(snrs):
            rng = np.random.default_rng([seed, i, k])
            noisy = add_noise(p.accel - p.accel.mean(), snr, rng)
            events, reported = streamed(detector, noisy, p.fs, p.x, block, p.speed)
            # A final "none" only concludes an early event: not a detection.
            final = [
                (e, r)
                for e, r in zip(events, reported, strict=True)
                if e.stage == "final" and e.kind != "none"
            ]
            o = judge(p, [e for e, _ in final], i, snr, radius_m, [r for _, r in final])
            if detector.early_network is not None:
                early = [
                    (e, r) for e, r in zip(events, reported, strict=True) if e.stage == "early"
                ]
                eo = judge(p, [e for e, _ in early], i, snr, radius_m, [r for _, r in early])
                o = dataclasses.replace(
                    o,
                    early_predicted=eo.predicted,
                    early_feature_alarm=eo.feature_alarm,
                    early_plain_alarms=eo.plain_alarms,
                    early_latency_s=eo.latency_s,
                )
            out.append(o)
        if progress is not None:
            progress(i + 1)
    return out


def streamed(
    detector: Detector,
    accel: FloatArray,
    fs: float,
    x: FloatArray,
    block: int,
    speed: float | None = None,
) -> tuple[list[Event], list[float]]:
    """Events of a signal fed in blocks (positions ``x`` in m per sample, ``speed`` m/s), and
    the time (s, end of the block) each came out; the early events too when the detector has
    an early network."""
    stream = detector.stream(fs, early=detector.early_network is not None)
    events: list[Event] = []
    reported: list[float] = []
    for i in range(0, accel.size, block):
        new = stream.process(accel[i : i + block], speed, x[i : i + block])
        events += new
        reported += [min(i + block, accel.size) / fs] * len(new)
    tail = stream.flush()
    events += tail
    reported += [accel.size / fs] * len(tail)
    return events, reported


def summarise(outcomes: Sequence[Outcome]) -> Summary:
    s = Summary(n=len(outcomes))
    conf = np.zeros((3, 3), dtype=int)
    for o in outcomes:
        conf[CLASSES.index(o.truth), CLASSES.index(o.predicted)] += 1
    s.confusion = conf.tolist()
    for c in ("crack", "break"):
        i = CLASSES.index(c)
        total = conf[i].sum()
        s.recall[c] = float(conf[i, i] / total) if total else math.nan
        s.detected[c] = float(conf[i, 1:].sum() / total) if total else math.nan
        col = conf[:, i].sum()
        s.precision[c] = float(conf[i, i] / col) if col else math.nan
    with_feature = [o for o in outcomes if o.feature_kind is not None]
    s.features = len(with_feature)
    if s.features:
        s.feature_alarms_per_1000 = 1000.0 * sum(o.feature_alarm for o in with_feature) / s.features
    s.plain_km = sum(o.plain_m for o in outcomes) / 1000.0
    if s.plain_km > 0:
        s.plain_alarms_per_100km = 100.0 * sum(o.plain_alarms for o in outcomes) / s.plain_km
    loc = np.array([o.loc_error_m for o in outcomes if math.isfinite(o.loc_error_m)])
    if loc.size:
        s.loc_p95_m = float(np.percentile(loc, 95))
    lat = np.array([o.latency_s for o in outcomes if math.isfinite(o.latency_s)])
    if lat.size:
        s.latency_p99_s = float(np.percentile(lat, 99))
    breaks = [o for o in outcomes if o.truth == "break"]
    if breaks:
        s.early_break_recall = sum(o.early_predicted == "break" for o in breaks) / len(breaks)
    if s.features:
        s.early_feature_alarms_per_1000 = (
            1000.0 * sum(o.early_feature_alarm for o in with_feature) / s.features
        )
    if s.plain_km > 0:
        s.early_plain_alarms_per_100km = (
            100.0 * sum(o.early_plain_alarms for o in outcomes) / s.plain_km
        )
    elat = np.array([o.early_latency_s for o in outcomes if math.isfinite(o.early_latency_s)])
    if elat.size:
        s.early_latency_p99_s = float(np.percentile(elat, 99))
    return s


def outcome_dict(o: Outcome) -> dict[str, Any]:
    return asdict(o)
