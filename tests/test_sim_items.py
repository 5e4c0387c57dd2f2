"""The randomised corpus's simulator items: wheel flats, held breaks and height steps, and the
rail sections, against their closed forms."""

from __future__ import annotations

import numpy as np

from railfbg.sim import Scenario, TrackItem, simulate
from railfbg.sim.params import RAIL_SECTIONS
from railfbg.sim.profile import GAP_DEPTH, STEP_RECOVERY, build_profile
from railfbg.sim.solver import build_model

# Nominal masses per metre of the sections (kg/m): EN 13674-1 and AREMA tables.
NOMINAL_KG_PER_M = {"UIC60": 60.21, "136RE": 67.57, "UIC54": 54.77, "115RE": 56.9, "90ARA": 44.6}


def test_rail_sections_weigh_what_the_tables_say() -> None:
    for name, section in RAIL_SECTIONS.items():
        assert abs(section.area * 7850.0 / NOMINAL_KG_PER_M[name] - 1) < 0.01, name


def test_a_wheel_flat_dips_once_a_turn() -> None:
    turn, length, depth = 2.9, 0.06, 0.4e-3
    flat = TrackItem("wheel_flat", 1.0, depth=depth, length=length, circumference=turn, count=3)
    p = build_profile((flat,), 0.0, 10.0, 1e-4, 0.46)
    for n in range(3):  # the haversine's bottom, mid-chord, once a turn
        assert abs(p.depth_at(1.0 + n * turn + length / 2) - depth) < 1e-12
        assert p.depth_at(1.0 + n * turn + length + 0.01) == 0.0
    assert p.depth_at(1.0 + 3 * turn + length / 2) == 0.0  # count = 3 turns only


def test_a_wheel_flat_strikes_at_the_turn_period() -> None:
    v, turn = 15.0, 2.9
    scen = Scenario.from_dict(
        {
            "speed": v,
            "track_length": 12.0,
            "start_position": 1.0,
            "duration": 0.7,
            "items": [
                {
                    "kind": "wheel_flat",
                    "position": 2.0,
                    "length": 0.08,
                    "depth": 0.6e-3,
                    "circumference": turn,
                    "count": 3,
                }
            ],
        }
    )
    a = simulate(scen).acceleration["wheel"]
    peaks = []
    for n in range(3):  # the largest upward kick after each strike (the wheel lands)
        k0 = round((2.0 + n * turn - 1.0) / v * 1000)
        peaks.append(k0 + int(np.argmax(a[k0 : k0 + 25])))
    np.testing.assert_allclose(np.diff(peaks), turn / v * 1000, atol=2)


def test_a_held_break_keeps_the_rail_whole_and_opens_its_surface() -> None:
    base = {"speed": 10.0, "track_length": 8.0, "start_position": 1.0, "duration": 0.4}
    free = {"kind": "break", "position": 3.0, "gap": 0.06}
    held = {**free, "held": True}
    m_free = build_model(Scenario.from_dict({**base, "items": [free]}))
    m_held = build_model(Scenario.from_dict({**base, "items": [held]}))
    assert len(m_free.mesh.seg_elem) == 2 and len(m_held.mesh.seg_elem) == 1
    assert m_held.profile.depth_at(3.03) == GAP_DEPTH
    assert m_free.profile.depth_at(3.03) < 1e-3  # a cut rail's gap is in the mesh, not here


def test_a_break_step_settles_over_the_far_rail() -> None:
    step = -1.0e-3  # the far end stands 1 mm high: the wheel strikes it
    brk = TrackItem("break", 2.0, gap=0.05, step=step, held=True)
    p = build_profile((brk,), 0.0, 6.0, 1e-4, 0.46)
    assert abs(p.depth_at(2.05 + 1e-4) - step) < 1e-6
    assert abs(p.depth_at(2.05 + STEP_RECOVERY / 2) - step / 2) < 1e-6
    assert p.depth_at(2.05 + STEP_RECOVERY + 0.01) == 0.0
    assert p.depth_at(1.9) == 0.0


def test_held_is_only_for_breaks() -> None:
    import pytest

    with pytest.raises(ValueError, match="held"):
        Scenario.from_dict(
            {"items": [{"kind": "crack", "position": 1.0, "held": True}], "track_length": 5.0}
        )
