"""Calibration, operating points and the candidate table, against closed forms and the
detector itself."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from railfbg.detect.calibrate import (
    VIGILANT_BUDGET,
    AlarmBudget,
    Zones,
    _lowest_threshold,
    brier,
    choose_point,
    fit_calibration,
    plain_rate,
    reliability,
)
from railfbg.detect.classes import Calibration, Decision, OperatingPoint, softmax


def test_calibration_recovers_a_known_logistic_model() -> None:
    rng = np.random.default_rng(0)
    w = np.array([[2.0, -1.0, 0.0], [0.5, 3.0, -1.0], [-1.0, 0.0, 4.0]])
    b = np.array([0.3, -0.2, -0.5])
    y = rng.normal(0.0, 1.0, (40_000, 3))
    p_true = softmax(y @ w.T + b)
    labels = np.array([rng.choice(3, p=p) for p in p_true])
    cal = fit_calibration(y, labels, l2=0.0)
    np.testing.assert_allclose(cal.probabilities(y), p_true, atol=0.03)
    # The maximum-likelihood fit beats the truth's Brier score only by sampling noise.
    assert brier(cal.probabilities(y), labels) <= brier(p_true, labels) + 1e-3


def test_reliability_of_calibrated_probabilities_is_the_diagonal() -> None:
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 1, 50_000)
    hit = rng.uniform(0, 1, p.size) < p
    for mean_p, freq, n in reliability(p, hit):
        assert abs(mean_p - freq) < 4 / np.sqrt(n)
    assert brier(np.stack([1 - p, p], axis=1), hit.astype(int)) == pytest.approx(
        2 * np.mean(p * (1 - p)), rel=0.02
    )


def test_decision_applies_the_operating_point_on_probabilities() -> None:
    identity = Calibration(((10.0, 0, 0), (0, 10.0, 0), (0, 0, 10.0)), (0.0, 0.0, 0.0))
    d = Decision(identity, OperatingPoint(break_min=0.9, crack_min=0.6))
    y = np.array([[0.0, 0.0, 0.5], [0.0, 0.1, 0.0], [0.0, 0.0, 0.0], [0.0, 0.3, 0.1]])
    k, score = d.classify(y)
    p = identity.probabilities(y)
    want = [2 if q[2] >= 0.9 else 1 if q[1] >= 0.6 else 0 for q in p]
    assert k.tolist() == want and k.tolist() == [2, 0, 0, 1]
    np.testing.assert_allclose(score, p[np.arange(4), k])
    assert Decision().final(np.array([0.1, 0.7, 0.2])) == ("crack", 0.7)  # raw argmax
    with pytest.raises(ValueError, match="break_min"):
        OperatingPoint(break_min=0.0)


def test_lowest_threshold_keeps_the_budget_and_no_lower_one_does() -> None:
    rng = np.random.default_rng(2)
    n = 5000
    zone = rng.choice(3, n, p=[0.5, 0.3, 0.2])
    feature_run = np.where(zone == 1, rng.integers(0, 400, n), -1)
    z = Zones(zone.astype(np.int64), feature_run.astype(np.int64), 400, 200.0)
    s = rng.uniform(0, 1, n)
    eligible = np.ones(n, dtype=bool)
    t, f, p = _lowest_threshold(s, z, eligible, 25.0, 5.0)

    def rates(th: float) -> tuple[float, float]:
        plain = np.sum((zone == 0) & (s >= th)) / 200.0 * 100.0
        runs = np.unique(feature_run[(zone == 1) & (s >= th)])
        return runs.size / 400 * 1000.0, plain

    assert (f, p) == rates(t) and f <= 25.0 and p <= 5.0
    lower = s[((zone == 0) | (zone == 1)) & (s < t)].max()
    fl, pl = rates(lower)
    assert fl > 25.0 or pl > 5.0
    # choose_point: a break threshold first, then cracks among the rest.
    probs = softmax(rng.normal(0, 2, (n, 3)))
    budget = AlarmBudget()
    point, reached = choose_point(probs, z, budget)
    assert reached["break_per_100km"] <= budget.break_per_100km
    assert reached["crack_per_1000_features"] <= budget.crack_per_1000_features
    assert 0 < point.break_min <= 1 and 0 < point.crack_min <= 1
    # The vigilant budget keeps plain track within its own (feature passes are free).
    _, vreached = choose_point(probs, z, VIGILANT_BUDGET)
    assert vreached["break_per_100km"] <= VIGILANT_BUDGET.break_per_100km
    assert vreached["crack_per_100km"] <= VIGILANT_BUDGET.crack_per_100km


def test_plain_rate_counts_plain_track_alarms_of_either_class_per_100_km() -> None:
    # Four candidates on 2.5 km of plain track (and one near a feature, one near a defect).
    z = Zones(np.array([0, 0, 0, 0, 1, 2]), np.array([-1, -1, -1, -1, 0, -1]), 1, 2.5)
    p = np.array(
        [
            [0.2, 0.1, 0.7],  # break (0.7 >= 0.5)
            [0.3, 0.6, 0.1],  # crack (0.6 >= 0.4)
            [0.6, 0.3, 0.1],  # neither
            [0.1, 0.45, 0.45],  # crack: below the break threshold, above the crack one
            [0.0, 0.0, 1.0],  # at a feature: not plain track
            [0.0, 0.0, 1.0],  # at a defect
        ]
    )
    assert plain_rate(p, z, OperatingPoint(break_min=0.5, crack_min=0.4)) == 3 / 2.5 * 100
    assert plain_rate(p, z, OperatingPoint(break_min=0.99, crack_min=0.99)) == 0.0
    assert plain_rate(p, Zones(z.zone, z.feature_run, 1, 0.0), OperatingPoint(0.5, 0.4)) == 0.0


def test_decision_vigilant_point_round_trips_in_the_model_file(tmp_path: Path) -> None:
    from railfbg.detect import Detector
    from railfbg.detect.config import FeatureConfig
    from railfbg.detect.rbf import RBFNetwork

    fc = FeatureConfig(kind="event")
    rng = np.random.default_rng(0)
    net = RBFNetwork.fit(
        rng.normal(size=(60, fc.n_features)), np.eye(3)[rng.integers(0, 3, 60)], n_hidden=5, seed=0
    )
    cal = Calibration(((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)), (0.0, 0.0, 0.0))
    d = Decision(cal, OperatingPoint(0.6, 0.7), OperatingPoint(0.05, 0.1))
    det = Detector(net, fc, decision=d)
    det.save(tmp_path / "m.npz")
    back = Detector.load(tmp_path / "m.npz")
    assert back.decision == d
    y = np.array([[0.0, 0.0, 0.3]])
    assert d.classify(y)[0].tolist() == [0] and d.classify(y, vigilant=True)[0].tolist() == [2]
    # Without a vigilant point, asking for it is the default point.
    plain = Decision(cal, OperatingPoint(0.6, 0.7))
    assert plain.final(y[0], vigilant=True) == plain.final(y[0])
