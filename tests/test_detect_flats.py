"""Wheel flats (railfbg.detect.flats): a defect call that ends a series of strikes one wheel
turn apart is set aside, by the back end and by the table judge alike."""

from __future__ import annotations

import numpy as np
import pytest

from railfbg.detect import heldout, table
from railfbg.detect.corpus import Pass
from railfbg.detect.flats import (
    FLAT_TOLERANCE_M,
    WATCH_CANDIDATES,
    WHEEL_TURN_M,
    FlatWatch,
    behind_series,
    in_series,
    series_mask,
)
from test_detect_trackmap import FS, line, rule_detector


def test_three_strikes_one_turn_apart_make_a_series() -> None:
    assert behind_series(105.8, [100.0, 102.9])
    assert behind_series(94.2, [100.0, 97.1])  # an odometer that counts down
    assert not behind_series(102.9, [100.0])  # two strikes: either could be the rail
    assert not behind_series(105.8, [100.0, 103.5])  # not one turn apart
    # The wheel's circumference bounds the turn: 2.2-3.6 m.
    lo, hi = WHEEL_TURN_M
    assert behind_series(100.0 + 2 * (hi - 0.01), [100.0, 100.0 + hi - 0.01])
    assert behind_series(100.0 + 2 * (lo + 0.01), [100.0, 100.0 + lo + 0.01])
    assert not behind_series(100.0 + 2 * (hi + 0.2), [100.0, 100.0 + hi + 0.2])
    assert not behind_series(100.0 + 2 * (lo - 0.2), [100.0, 100.0 + lo - 0.2])
    # Within the tolerance of a whole turn, and not beyond it.
    tol = FLAT_TOLERANCE_M
    assert behind_series(105.8 + tol - 0.01, [100.0, 102.9])
    assert not behind_series(105.8 + tol + 0.01, [100.0, 102.9])
    # in_series looks both ways: the middle strike is in the series too.
    assert in_series(102.9, [100.0, 105.8]) and not behind_series(102.9, [100.0, 105.8])
    assert not in_series(102.9, [100.0, 110.0])


def test_the_watch_decides_each_candidate_on_the_ones_before_it_and_stays_bounded() -> None:
    w = FlatWatch()
    got = [w.strikes(x) for x in (10.0, 12.9, 15.8, 18.7, 40.0, float("nan"))]
    assert got == [False, False, True, True, False, False]
    np.testing.assert_array_equal(series_mask([10.0, 12.9, 15.8, 18.7, 40.0]), got[:5])
    # A run of many candidates: only the latest are kept, and a series still shows.
    w = FlatWatch()
    for k in range(3 * WATCH_CANDIDATES):
        w.strikes(1000.0 + 0.01 * k)
    assert len(w._seen) == WATCH_CANDIDATES
    assert not w.strikes(5000.0) and not w.strikes(5002.9) and w.strikes(5005.8)


def _flat_and_lone(amp: float) -> tuple[np.ndarray, np.ndarray]:
    """A run at 20 m/s: a wheel of 2.9 m circumference with a flat striking from 100 m, six
    times, and one lone strike of the same size at 300 m."""
    return line([(100.0 + 2.9 * k, amp) for k in range(6)] + [(300.0, amp)])


@pytest.mark.parametrize(("amp", "kind"), [(20.0, "crack"), (40.0, "break")])
def test_a_flat_is_called_only_until_its_strikes_make_a_series(amp: float, kind: str) -> None:
    det = rule_detector()  # calls every one of these strikes a defect on its own
    x, odo = _flat_and_lone(amp)
    got = [(round(e.position_m, 1), e.kind) for e in det.detect(x, FS, position=odo)]
    assert got == [(100.0, kind), (102.9, kind), (300.0, kind)]
    # Streamed in blocks of any size: the same events.
    s = det.stream(FS)
    streamed = []
    for k in range(0, x.size, 997):
        streamed += s.process(x[k : k + 997], position=odo[k : k + 997])
    streamed += s.flush()
    assert [(round(e.position_m, 1), e.kind) for e in streamed] == got
    # Without odometry nothing tells a turn: every strike is called.
    assert [e.kind for e in det.detect(x, FS)] == [kind] * 7


def test_strikes_at_another_spacing_are_all_called() -> None:
    x, odo = line([(100.0 + 5.0 * k, 40.0) for k in range(5)])  # 5 m apart: no wheel
    assert [e.kind for e in rule_detector().detect(x, FS, position=odo)] == ["break"] * 5


def test_the_table_judge_sets_aside_what_the_back_end_does() -> None:
    det = rule_detector()
    x, odo = _flat_and_lone(40.0)
    p = Pass(x, odo, FS, [], {"speed": 20.0})
    tab = table.build([p], det.features, [table.Variant(None)], workers=1)
    kind, _ = heldout.final_calls(det, tab)
    called = tab.position[kind > 0]
    want = [e.position_m for e in det.detect(x, FS, position=odo) if e.kind != "none"]
    np.testing.assert_allclose(called, want, atol=1e-9)
    assert kind.size == 7 and called.size == 3
    # The rows training's calibration leaves out of the alarm budget are the same ones.
    assert tab.flat_series().tolist() == [False, False, True, True, True, True, False]
