"""Calibrated scores and operating points, fitted on passes the networks were not trained on.

Calibration: a multinomial logistic map from a network's three outputs to class probabilities
(``p = softmax(W y + b)``, railfbg.detect.classes.Calibration), fitted by maximum likelihood with
a small L2 penalty on the calibration candidates. Its reliability is measured (reliability
curve, Brier score) on physics held out from training (railfbg.detect.heldout).

Operating points: the false-alarm rates a maintenance team can live with are stated up front
(:class:`AlarmBudget`: alarms per 1000 track features passed and per 100 km of plain track, for
breaks and for cracks), and each class's probability threshold is the lowest that keeps its
alarms on the calibration passes within them: the most recall the budget allows. A break is
decided first (its threshold alone sets its alarms); cracks are then called among what is not a
break. Both thresholds, the budget and the rates reached are written into the model file.

The vigilant point serves only where a track map has looked and found nothing, and at defect
sites (railfbg.detect.memory): there the map, not the threshold, keeps the features' alarms
away, so it is chosen the same way on the plain-track budget alone (:data:`VIGILANT_BUDGET`:
every feature pass may alarm; plain track gets the track-memory goal of 1 stray alarm per 100
km, 0.7 for breaks and 0.3 for cracks), and it is never stricter than the default point.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.optimize

from railfbg.detect.classes import Calibration, OperatingPoint, softmax
from railfbg.detect.evaluate import DEFECT_CLASS
from railfbg.detect.table import Table

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

ZONES = ("plain", "feature", "defect")


@dataclass(frozen=True)
class AlarmBudget:
    """False alarms allowed per class: per 1000 track features passed and per 100 km of plain
    track, on one axle box without a track map. The defaults split issue 14's goals 70/30
    between breaks and cracks (a missed break can derail a train, a missed crack is found on
    the next run): 10 per 100 km of plain track as 7 + 3, and 80 % of its 50 per 1000
    features as 28 + 12. The fifth held in reserve is for physics the model never saw: on
    held-out physics the end-to-end trained committees raised 11 % more feature alarms than
    the budget they were chosen for (54.9 per 1000 at 35 + 15; docs/detection.md)."""

    break_per_1000_features: float = 28.0
    break_per_100km: float = 7.0
    crack_per_1000_features: float = 12.0
    crack_per_100km: float = 3.0


VIGILANT_BUDGET = AlarmBudget(
    break_per_1000_features=1000.0,
    break_per_100km=0.7,
    crack_per_1000_features=1000.0,
    crack_per_100km=0.3,
)
"""The vigilant point's budget (module doc): 1000 per 1000 feature passes is no limit; plain
track, where vigilance applies, gets the track-memory goal (<= 1 stray alarm per 100 km), split
70/30 as the default budget is. A budget of 7 + 3 per 100 km (the single-pass goal) gave 16-18
stray alarms per 100 km on 24 held-out route lines (docs/detection.md)."""


def fit_calibration(y: npt.ArrayLike, labels: npt.ArrayLike, l2: float = 1e-3) -> Calibration:
    """The multinomial logistic calibration of outputs ``y`` float64[n, 3] to ``labels``
    int64[n] (0 none, 1 crack, 2 break); starts from the identity (the raw outputs)."""
    ya = np.asarray(y, dtype=np.float64)
    lab = np.asarray(labels, dtype=np.int64)
    if ya.ndim != 2 or ya.shape[1] != 3 or lab.shape != (ya.shape[0],) or ya.shape[0] == 0:
        raise ValueError("calibration needs outputs float64[n, 3] and n labels")
    onehot = np.eye(3)[lab]
    n = ya.shape[0]

    def loss(theta: FloatArray) -> tuple[float, FloatArray]:
        w, b = theta[:9].reshape(3, 3), theta[9:]
        p = softmax(ya @ w.T + b)
        nll = -float(np.sum(onehot * np.log(np.maximum(p, 1e-300)))) / n
        g = (p - onehot) / n  # d loss / d logits
        gw = g.T @ ya + 2 * l2 * w
        gb = g.sum(axis=0)
        return nll + l2 * float(np.sum(w**2)), np.concatenate([gw.ravel(), gb])

    theta0 = np.concatenate([np.eye(3).ravel() * 3.0, np.zeros(3)])
    res = scipy.optimize.minimize(loss, theta0, jac=True, method="L-BFGS-B")
    w, b = res.x[:9].reshape(3, 3), res.x[9:]
    return Calibration(tuple(tuple(float(v) for v in r) for r in w), tuple(float(v) for v in b))


def brier(p: npt.ArrayLike, labels: npt.ArrayLike) -> float:
    """The multiclass Brier score: mean over rows of sum_k (p_k - [label == k])^2."""
    pa = np.asarray(p, dtype=np.float64)
    onehot = np.eye(pa.shape[1])[np.asarray(labels, dtype=np.int64)]
    return float(np.mean(np.sum((pa - onehot) ** 2, axis=1)))


def reliability(
    p: npt.ArrayLike, hit: npt.ArrayLike, bins: int = 10
) -> list[tuple[float, float, int]]:
    """Reliability curve of probabilities ``p`` for events ``hit`` (bool): per bin of ``p``,
    (mean predicted, observed frequency, count); empty bins left out."""
    pa = np.asarray(p, dtype=np.float64)
    ha = np.asarray(hit, dtype=bool)
    edges = np.linspace(0.0, 1.0, bins + 1)
    k = np.clip(np.searchsorted(edges, pa, side="right") - 1, 0, bins - 1)
    out = []
    for b in range(bins):
        m = k == b
        if m.any():
            out.append((float(pa[m].mean()), float(ha[m].mean()), int(m.sum())))
    return out


@dataclass(frozen=True)
class Zones:
    """Where each candidate of a table lies: ``zone`` int64[n] (index into :data:`ZONES`: near
    no item, near a track feature, near a defect), ``feature_run`` int64[n] (its run where the
    zone is a feature, else -1); the number of feature passes (runs with a feature) and the
    plain track covered (km) over all runs."""

    zone: IntArray
    feature_run: IntArray
    n_feature_runs: int
    plain_km: float


def zones(table: Table, radius_m: float = 3.0) -> Zones:
    """Each candidate's zone (see :class:`Zones`), with the evaluation's matching radius."""
    zone = np.zeros(table.run.size, dtype=np.int64)
    feature_run = np.full(table.run.size, -1, dtype=np.int64)
    plain_m = 0.0
    n_feat = 0
    for r, (run, rows) in enumerate(zip(table.runs, table.run_rows(), strict=True)):
        pos = table.position[rows]
        covered = 0.0
        has_feature = False
        for item in run["items"]:
            lo, hi = item["start"] - radius_m, item["end"] + radius_m
            covered += hi - lo
            near = (pos >= lo) & (pos <= hi)
            if item["kind"] in DEFECT_CLASS:
                zone[rows[near]] = 2
            else:
                has_feature = True
                sel = rows[near & (zone[rows] < 2)]
                zone[sel] = 1
                feature_run[sel] = r
        n_feat += has_feature
        plain_m += max(run["x1"] - run["x0"] - covered, 0.0)
    return Zones(zone, feature_run, n_feat, plain_m / 1000.0)


def _lowest_threshold(
    scores: FloatArray, z: Zones, eligible: npt.NDArray[np.bool_], per_1000: float, per_100km: float
) -> tuple[float, float, float]:
    """The lowest threshold t in (0, 1] with alarms (``scores >= t`` among ``eligible`` rows)
    within both budgets, and the two rates reached there."""
    plain = eligible & (z.zone == 0)
    feat = eligible & (z.zone == 1)
    cands = np.unique(np.concatenate([[1.0], scores[plain | feat]]))
    plain_s = np.sort(scores[plain])
    # A feature pass alarms when any of its candidates does: its highest score decides.
    uniq, inv = np.unique(z.feature_run[feat], return_inverse=True)
    top = np.zeros(uniq.size)
    np.maximum.at(top, inv, scores[feat])
    top.sort()

    def rates(t: float) -> tuple[float, float]:
        n_plain = plain_s.size - int(np.searchsorted(plain_s, t, side="left"))
        n_feat = top.size - int(np.searchsorted(top, t, side="left"))
        f = 1000.0 * n_feat / z.n_feature_runs if z.n_feature_runs else 0.0
        p = 100.0 * n_plain / z.plain_km if z.plain_km > 0 else 0.0
        return f, p

    # Rates only fall as t rises: bisect over the candidate thresholds.
    lo, hi = 0, cands.size - 1
    while lo < hi:
        mid = (lo + hi) // 2
        f, p = rates(float(cands[mid]))
        if f <= per_1000 and p <= per_100km:
            hi = mid
        else:
            lo = mid + 1
    t = max(float(cands[lo]), 1e-6)
    f, p = rates(t)
    return t, f, p


def choose_point(
    p: FloatArray, z: Zones, budget: AlarmBudget
) -> tuple[OperatingPoint, dict[str, Any]]:
    """The operating point for calibrated probabilities ``p`` float64[n, 3] of a table's
    candidates in zones ``z`` (module doc), and what it reaches on them."""
    everyone = np.ones(p.shape[0], dtype=bool)
    tb, fb, pb = _lowest_threshold(
        p[:, 2], z, everyone, budget.break_per_1000_features, budget.break_per_100km
    )
    not_break = p[:, 2] < tb
    tc, fc, pc = _lowest_threshold(
        p[:, 1], z, not_break, budget.crack_per_1000_features, budget.crack_per_100km
    )
    reached = {
        "budget": asdict(budget),
        "break_per_1000_features": round(fb, 2),
        "break_per_100km": round(pb, 2),
        "crack_per_1000_features": round(fc, 2),
        "crack_per_100km": round(pc, 2),
        "feature_passes": z.n_feature_runs,
        "plain_km": round(z.plain_km, 1),
    }
    return OperatingPoint(break_min=tb, crack_min=tc), reached


def plain_rate(p: FloatArray, z: Zones, point: OperatingPoint) -> float:
    """Alarms per 100 km of plain track that ``point`` raises on calibrated probabilities
    ``p`` float64[n, 3] of a table's candidates in zones ``z`` (0 with no plain track)."""
    alarm = (p[:, 2] >= point.break_min) | (p[:, 1] >= point.crack_min)
    n = int(np.count_nonzero(alarm & (z.zone == 0)))
    return 100.0 * n / z.plain_km if z.plain_km > 0 else 0.0


def finite_rows(x: FloatArray) -> npt.NDArray[np.bool_]:
    """Rows of ``x`` with every value finite (an early look exists)."""
    return np.all(np.isfinite(x), axis=1) if x.size else np.zeros(x.shape[0], dtype=bool)
