"""Track memory: the map file, the asset register, alignment, and the rules of Event.known.

The detector here is the real candidate stage with a toy network whose rule is known (on the
finest scale's log10 peak, input 0: above 0.5 a crack, above 1.5 a break), so each test knows
what the detector calls, and the map's decisions are what is under test.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from railfbg.cli import main
from railfbg.detect import Detector, Event, Site, TrackMap, TrackMapError
from railfbg.detect.align import align
from railfbg.detect.candidates import Candidate
from railfbg.detect.config import FeatureConfig
from railfbg.detect.trackmap import Observation

FS = 1000.0
SPEED = 20.0
PULSE = np.array([1.0, -0.8, 0.5, -0.3, 0.15, -0.05])


class Rule:
    """Toy network on input 0 (log10 peak |d1|): above 0.5 a crack, above 1.5 a break."""

    n_inputs = FeatureConfig(kind="event").n_features

    def predict(self, x: npt.ArrayLike) -> npt.NDArray[np.float64]:
        f = np.atleast_2d(np.asarray(x, dtype=np.float64))[:, 0]
        k = (f > 0.5).astype(int) + (f > 1.5).astype(int)
        out: npt.NDArray[np.float64] = np.eye(3)[k] * 0.9 + 0.05
        return out


def rule_detector() -> Detector:
    return Detector(Rule(), FeatureConfig(kind="event"))


def line(
    impacts: list[tuple[float, float]],
    *,
    length: float = 400.0,
    seed: int = 0,
    offset: float = 0.0,
    scale: float = 1.0,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """A run at 20 m/s: white noise (0.05 m/s^2) and a short ringing impact of amplitude
    (m/s^2) at each true chainage (m); returns (accel, odometer = offset + scale * chainage)."""
    n = int(length / SPEED * FS)
    x = np.random.default_rng(seed).normal(0.0, 0.05, n)
    for pos, amp in impacts:
        k = round(pos / SPEED * FS)
        x[k : k + PULSE.size] += amp * PULSE
    return x, offset + scale * np.arange(n) * SPEED / FS


def alarms(events: list[Event]) -> list[Event]:
    return [e for e in events if e.stage == "final" and e.kind != "none" and not e.known]


def at(events: list[Event], pos: float, tol: float = 1.0) -> list[Event]:
    return [e for e in events if abs(e.position_m - pos) <= tol]


# -- files --------------------------------------------------------------------------------


def _sample_map() -> TrackMap:
    tm = TrackMap(max_sites=50, tolerance_m=1.2)
    tm.sites.append(Site(10.0, "left", "bolted_joint", "asset"))
    tm.observe(
        [Observation(10.2, np.array([0.1, -0.2, -0.3, -0.5]), "none", "left")],
        (0.0, 100.0),
        now=1.7e9,
    )
    tm.observe([], (0.0, 100.0), alarms=[(55.0, "break", "")], now=1.7e9 + 60)
    return tm


def test_save_load_round_trip(tmp_path: Path) -> None:
    tm = _sample_map()
    p = tmp_path / "line.json"
    tm.save(p)
    back = TrackMap.load(p)
    assert back.to_dict() == tm.to_dict()
    assert [s.kind for s in back.sites] == ["bolted_joint", "break"]
    joint = back.sites[0]
    assert (joint.runs_seen, joint.runs_passed, joint.n) == (1, 2, 1)
    assert joint.confidence == pytest.approx((1 + 1) / (2 + 1 + 1))
    assert joint.last_time == 1.7e9 and np.isnan(back.sites[1].first_time)
    assert back.runs == 2 and back.max_sites == 50 and back.tolerance_m == 1.2
    assert sorted(f.name for f in tmp_path.iterdir()) == ["line.json"]  # no temporary left


@pytest.mark.parametrize(
    ("text", "what"),
    [
        ("{not json", "not JSON"),
        (json.dumps({"format": "railfbg.detector", "version": 1}), "format is not"),
        (json.dumps({"format": "railfbg.trackmap", "version": 99}), "version 99"),
        (
            json.dumps(
                {
                    "format": "railfbg.trackmap",
                    "version": 1,
                    "runs": 0,
                    "max_sites": 5,
                    "tolerance_m": 1.0,
                    "sites": [{"chainage_m": 1.0, "source": "rumour"}],
                }
            ),
            "bad track map contents",
        ),
    ],
)
def test_corrupt_or_foreign_map_is_one_line_naming_the_file(
    tmp_path: Path, text: str, what: str
) -> None:
    p = tmp_path / "m.json"
    p.write_text(text)
    with pytest.raises(TrackMapError, match=what) as exc:
        TrackMap.load(p)
    assert str(exc.value).startswith(str(p)) and "\n" not in str(exc.value)
    assert isinstance(exc.value, ValueError)


def test_from_assets(tmp_path: Path) -> None:
    p = tmp_path / "assets.csv"
    p.write_text("chainage_m,kind,rail\n100.0,bolted_joint,left\n\n820,frog,\n")
    tm = TrackMap.from_assets(p)
    assert [(s.chainage_m, s.kind, s.rail, s.source) for s in tm.sites] == [
        (100.0, "bolted_joint", "left", "asset"),
        (820.0, "frog", "", "asset"),
    ]
    assert tm.sites[0].confidence == 0.5  # a register entry counts as one sighting of one


@pytest.mark.parametrize(
    ("text", "where", "what"),
    [
        ("chainage,kind\n1,frog\n", 1, "header"),
        ("chainage_m,kind\n1,frog\nabc,frog\n", 3, "not a number"),
        ("chainage_m,kind,rail\n1,frog,middle\n", 2, "rail 'middle'"),
        ("chainage_m,kind\n1,frog\n2,break\n", 3, "not an asset kind"),
        ("chainage_m,kind\nnan,frog\n", 2, "not finite"),
        ("chainage_m,kind,rail\n1,frog,left,x\n", 2, "4 fields"),
    ],
)
def test_from_assets_errors_name_file_and_line(
    tmp_path: Path, text: str, where: int, what: str
) -> None:
    p = tmp_path / "assets.csv"
    p.write_text(text)
    with pytest.raises(TrackMapError, match=what) as exc:
        TrackMap.from_assets(p)
    assert str(exc.value).startswith(f"{p}:{where}:")


# -- alignment ------------------------------------------------------------------------------


def test_alignment_recovers_offset_and_scale() -> None:
    marks = np.array([20.0, 47.0, 95.0, 150.0, 160.0, 233.0, 300.0, 371.0])
    offset, scale = 2.6, 1.0025  # chainage = offset + scale * odometer
    odo = (marks - offset) / scale
    strays = np.array([5.0, 120.0, 260.0])  # candidates at no landmark
    a = align(np.concatenate([odo, strays]), marks)
    assert a.matched == marks.size
    assert a.offset_m == pytest.approx(offset, abs=1e-6)
    assert a.scale == pytest.approx(scale, abs=1e-9)
    np.testing.assert_allclose(a.apply(odo), marks, atol=1e-6)


def test_alignment_without_landmarks_is_the_identity() -> None:
    a = align([10.0, 20.0], [])
    assert (a.offset_m, a.scale, a.matched) == (0.0, 1.0, 0)
    assert align([10.0], [500.0]).matched == 0  # out of reach: no evidence


def test_detect_reports_the_position_aligned_on_the_asset_register(tmp_path: Path) -> None:
    joints = [50.0, 130.0, 210.0, 290.0, 370.0]
    p = tmp_path / "assets.csv"
    p.write_text("chainage_m,kind\n" + "".join(f"{c},bolted_joint\n" for c in joints))
    tm = TrackMap.from_assets(p)
    x, odo = line([(c, 5.0) for c in joints], offset=-2.5, scale=1.003)  # joints call cracks
    events = rule_detector().detect(x, FS, position=odo, track_map=tm)
    assert len(events) == len(joints) and all(e.known for e in events)
    np.testing.assert_allclose([e.position_m for e in events], joints, atol=0.05)
    assert all(s.runs_seen == 1 and s.n == 1 for s in tm.sites)


# -- the rules ------------------------------------------------------------------------------


def test_a_learned_joint_becomes_known_after_history_runs() -> None:
    det, tm = rule_detector(), TrackMap()
    joint = 150.0
    # Two history runs: the joint gives a candidate the detector does not call (peak 2).
    for seed, offset in ((1, 0.0), (2, 1.5)):
        x, odo = line([(joint, 2.0), (300.0, 2.0)], seed=seed, offset=offset)
        assert alarms(det.detect(x, FS, position=odo, track_map=tm)) == []
    site = tm.near(joint)
    assert site is not None and site.source == "learned" and site.runs_seen == 2
    # A harder pass calls it a crack: a like signature at a site seen on every run, so known.
    x, odo = line([(joint, 3.5), (300.0, 2.0)], seed=3, offset=-1.0)
    events = det.detect(x, FS, position=odo, track_map=tm)
    assert [e.kind for e in events] == ["crack"] and events[0].known and not events[0].change
    # The same pass with no history raises the alarm.
    assert [e.known for e in det.detect(x, FS, position=odo, track_map=TrackMap())] == [False]


def test_a_break_at_a_learned_site_is_never_known() -> None:
    det, tm = rule_detector(), TrackMap()
    for seed in (1, 2, 3):
        x, odo = line([(150.0, 2.0), (300.0, 2.0)], seed=seed)
        det.detect(x, FS, position=odo, track_map=tm)
    for seed in (4, 5, 6):  # the rail breaks at the joint; the next runs see the same break
        x, odo = line([(150.0, 60.0), (300.0, 2.0)], seed=seed)
        events = det.detect(x, FS, position=odo, track_map=tm)
        assert [(e.kind, e.known) for e in events] == [("break", False)]
    site = tm.near(150.0)
    assert site is not None and site.is_defect and site.kind == "break" and site.was == "feature"
    assert site.confidence == 0.0


def test_a_break_seen_again_and_again_stays_an_alarm_until_repaired() -> None:
    det, tm = rule_detector(), TrackMap()
    for seed in range(4):
        x, odo = line([(220.0, 60.0)], seed=seed)
        assert [e.known for e in det.detect(x, FS, position=odo, track_map=tm)] == [False]
    assert [s.kind for s in tm.defects()] == ["break"]
    cleared = tm.mark_repaired(220.0)
    assert cleared is not None and tm.defects() == [] and tm.near(220.0) is None
    assert tm.mark_repaired(220.0) is None  # nothing left to repair


def test_repairing_a_defect_at_a_feature_restores_the_feature() -> None:
    tm = TrackMap([Site(100.0, "", "frog", "asset")])
    tm.observe([], (0.0, 400.0), alarms=[(100.3, "crack", "")])
    assert tm.sites[0].is_defect and tm.sites[0].was == "frog"
    tm.mark_repaired(100.0)
    s = tm.sites[0]
    assert (s.kind, s.source, s.n, s.runs_seen) == ("frog", "asset", 0, 0)


def test_a_signature_that_more_than_doubles_is_a_change() -> None:
    det, tm = rule_detector(), TrackMap()
    for seed in range(4):
        x, odo = line([(150.0, 1.0)], seed=seed)  # a quiet joint: a candidate, not called
        det.detect(x, FS, position=odo, track_map=tm)
    # Its peak five times higher (a signature of four runs allows about three): still not
    # called by the network, but a change.
    x, odo = line([(150.0, 5.0)], seed=9)
    events = det.detect(x, FS, position=odo, track_map=tm)
    assert [(e.kind, e.known, e.change) for e in events] == [("crack", False, True)]
    site = tm.near(150.0)
    assert site is not None and site.is_defect


def test_marking_a_false_alarm_makes_it_known() -> None:
    det, tm = rule_detector(), TrackMap()
    x, odo = line([(150.0, 5.0)], seed=1)
    assert not det.detect(x, FS, position=odo, track_map=tm)[0].known
    tm.mark_known(150.0, kind="bolted_joint")
    site = tm.near(150.0)
    assert site is not None and not site.is_defect and site.kind == "bolted_joint"
    x, odo = line([(150.0, 5.0)], seed=2, offset=0.7)
    assert [e.known for e in det.detect(x, FS, position=odo, track_map=tm)] == [True]


def test_the_map_stays_bounded_and_keeps_defects() -> None:
    tm = TrackMap(max_sites=10)
    peaks = np.zeros(4)
    tm.observe([Observation(1000.0 + 10 * k, peaks, "none") for k in range(5)], (990, 1060))
    tm.observe([Observation(1000.0 + 10 * k, peaks, "none") for k in range(5)], (990, 1060))
    tm.observe([], (0, 500), alarms=[(250.0, "break", "")])
    tm.observe([Observation(float(k * 5), peaks, "none") for k in range(30)], (0, 150))
    assert len(tm) == 10
    assert [t.chainage_m for t in tm.defects()] == [250.0]
    # The sites seen twice outlive the ones seen once.
    assert sum(1 for s in tm.sites if s.chainage_m >= 1000.0) == 5


GOLDEN = [  # the events of this signal before track memory existed (commit 3811cf6)
    ("0x1.3fdf3b645a1cbp+1", "0x1.8fd70a3d70a3fp+5", "crack", "0x1.e9e20dabcd6cdp+1", 2480),
    ("0x1.7fef9db22d0e5p+2", "0x1.dfeb851eb8520p+6", "break", "0x1.30c292cd0092cp+5", 5972),
    ("0x1.3ff7ced916873p+3", "0x1.8ff5c28f5c291p+7", "break", "0x1.7d881b7936c50p+8", 9962),
    ("0x1.eff7ced916873p+3", "0x1.35fae147ae149p+8", "crack", "0x1.30dbb14fec4d9p+4", 15472),
    ("0x1.37fbe76c8b439p+4", "0x1.85fae147ae148p+8", "break", "0x1.3136ca9e053a0p+7", 19464),
]


def test_detect_without_a_map_is_unchanged_bit_for_bit() -> None:
    x, odo = line([(50, 3.0), (120, 30.0), (200, 300.0), (310, 15.0), (390, 120.0)], seed=4)
    det = rule_detector()
    events = det.detect(x, FS, position=odo)
    got = [(e.t.hex(), e.position_m.hex(), e.kind, e.amplitude.hex(), e.candidate) for e in events]
    assert got == GOLDEN
    assert all(e.score.hex() == "0x1.e666666666667p-1" for e in events)  # 0.9 + 0.05
    assert not any(e.known or e.change for e in events)
    # An empty map reads nothing and aligns nothing: the same events, bit for bit.
    assert det.detect(x, FS, position=odo, track_map=TrackMap()) == events


def test_a_map_needs_the_candidate_detector() -> None:
    from railfbg.detect.rbf import RBFNetwork

    fc = FeatureConfig()
    net = RBFNetwork.fit(
        np.random.default_rng(0).normal(size=(40, fc.n_features)),
        np.random.default_rng(1).random(40),
        n_hidden=4,
        seed=0,
    )
    with pytest.raises(ValueError, match="candidate detector"):
        Detector(net, fc).detect(np.zeros(100), FS, track_map=TrackMap())


# -- the command ----------------------------------------------------------------------------


def test_trackmap_command_import_show_export_diff_mark(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assets = tmp_path / "assets.csv"
    assets.write_text("chainage_m,kind\n100,bolted_joint\n820,frog\n")
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["trackmap", "import", str(assets), "-o", str(a)]) == 0
    tm = TrackMap.load(a)
    tm.observe([], (0, 1000), alarms=[(820.2, "break", ""), (500.0, "crack", "")])
    tm.save(b)
    capsys.readouterr()
    assert main(["trackmap", "diff", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "~     820.00  frog (asset) -> break (defect)" in out
    assert "+     500.00  crack (defect)" in out and "2 differences" in out
    assert main(["trackmap", "show", str(b)]) == 0
    assert "3 sites, 1 runs, 2 defect sites" in capsys.readouterr().out
    csv_out = tmp_path / "b.csv"
    assert main(["trackmap", "export", str(b), "-o", str(csv_out)]) == 0
    rows = csv_out.read_text().splitlines()
    assert rows[0].startswith("chainage_m,rail,kind,source") and len(rows) == 4
    assert main(["trackmap", "export", str(b), "--format", "json"]) == 0
    assert [d["kind"] for d in json.loads(capsys.readouterr().out)] == [
        "bolted_joint",
        "crack",
        "break",
    ]
    assert main(["trackmap", "mark", str(b), "820", "repaired"]) == 0
    assert TrackMap.load(b).near(820.0).kind == "frog"  # type: ignore[union-attr]
    assert main(["trackmap", "mark", str(b), "820", "repaired"]) == 1
    assert "no defect site" in capsys.readouterr().err


def test_trackmap_command_bad_files_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("chainage_m,kind\n12,\n")
    assert main(["trackmap", "import", str(bad), "-o", str(tmp_path / "m.json")]) == 1
    err = capsys.readouterr().err.strip()
    assert f"{bad}:2: kind '' is not an asset kind" in err and "\n" not in err
    assert main(["trackmap", "show", str(bad)]) == 1
    assert "not a track map" in capsys.readouterr().err


def test_a_stream_is_one_run_judged_as_it_goes(tmp_path: Path) -> None:
    joints = [50.0, 130.0, 210.0, 290.0, 370.0]
    tm = TrackMap([Site(c, "", "bolted_joint", "asset") for c in joints])
    x, odo = line([(c, 5.0) for c in joints] + [(250.0, 60.0)], offset=2.0, scale=0.998)
    s = rule_detector().stream(FS, track_map=tm)
    got: list[Event] = []
    for lo in range(0, x.size, 20):
        got += s.process(x[lo : lo + 20], position=odo[lo : lo + 20])
    assert all(site.runs_seen == 0 for site in tm.sites)  # nothing learned before the run ends
    got += s.flush()
    assert [(e.kind, e.known) for e in got] == [("crack", True)] * 3 + [("break", False)] + [
        ("crack", True)
    ] * 2
    np.testing.assert_allclose(
        [e.position_m for e in got], [*joints[:3], 250, *joints[3:]], atol=0.1
    )
    assert [t.chainage_m for t in tm.defects()] == [pytest.approx(250.0, abs=0.1)]
    assert tm.runs == 1 and all(t.runs_seen == 1 for t in tm.sites if t.source == "asset")


def test_route_judging_counts_each_alarm_where_it_falls() -> None:
    from railfbg.detect import routes

    fs, n = 1000.0, 20001
    truth = np.linspace(0.0, 400.0, n)
    run = routes.Run(np.zeros(n), truth, truth + 1.0, fs, ((53.0, "break"),), 20.0, 30.0, 1, 0)

    def ev(pos: float, known: bool = False) -> Event:  # an event where the wheel was at pos
        return Event(pos / 20.0, pos + 1.0, "break", 0.9, known=known)

    tally = routes.Tally()
    events = [ev(53.5), ev(12.6), ev(37.5, known=True), ev(100.0)]
    routes.judge(run, events, {}, 0, tally)
    n_features = len(routes.FEATURES)
    assert (tally.feature_passes, tally.feature_alarms, tally.plain_alarms) == (n_features, 1, 1)
    assert tally.new["break"] == [1, 1] and tally.known_defects == 0
    assert tally.plain_m == pytest.approx(400.0 - 2 * 2.0 - n_features * 2 * 3.0)
    row = tally.row()
    assert row["alarms_per_1000_features"] == pytest.approx(1000.0 / n_features)
    assert row["break_recall_new"] == 1.0 and np.isnan(row["crack_recall_new"])


def test_route_judging_splits_new_defects_by_the_cars_load() -> None:
    import dataclasses

    from railfbg.detect import routes

    fs, n = 1000.0, 20001
    truth = np.linspace(0.0, 400.0, n)
    loaded = routes.Run(np.zeros(n), truth, truth, fs, ((53.0, "break"),), 20.0, 30.0, 0, 0)
    both = ((53.0, "break"), (304.0, "break"), (171.0, "crack"))
    empty = dataclasses.replace(loaded, defects=both, loaded=False)
    tally, seen = routes.Tally(), {}
    routes.judge(loaded, [Event(53.0 / 20.0, 53.0, "break", 0.9)], seen, 0, tally)
    # The empty car's run: the break at 53 m is not new any more; the one at 304 m is, and is
    # missed; the crack is new and found.
    routes.judge(empty, [Event(171.0 / 20.0, 171.0, "crack", 0.9)], seen, 1, tally)
    assert tally.new == {"break": [1, 2], "crack": [1, 1]}
    assert tally.new_empty == {"break": [0, 1], "crack": [1, 1]}
    assert tally.again["break"] == [0, 1]
    row = tally.row()
    assert (row["break_recall_new_loaded"], row["break_recall_new_empty"]) == (1.0, 0.0)
    assert np.isnan(row["crack_recall_new_loaded"]) and row["crack_recall_new_empty"] == 1.0
    assert row["breaks_new_empty"] == 1.0
    total = routes.Tally()
    total.add(tally)
    total.add(tally)
    assert total.new_empty == {"break": [0, 2], "crack": [2, 2]}


def test_route_inspection_marks_false_alarms_and_keeps_the_defects_found() -> None:
    from railfbg.detect import routes

    fs, n = 1000.0, 20001
    truth = np.linspace(0.0, 400.0, n)
    run = routes.Run(np.zeros(n), truth, truth + 1.0, fs, ((53.0, "break"),), 20.0, 30.0, 1, 0)
    tm = routes.asset_map()
    # The run's alarms made defect sites: one at the frog (no defect there), one at the break.
    tm.observe([], (0.0, 400.0), [(137.5, "break", ""), (53.4, "break", "")])
    assert sorted(s.chainage_m for s in tm.defects()) == [53.4, 137.5]
    events = [
        Event(138.0 / 20.0, 137.5, "break", 0.9),  # the wheel was at 138 m: 0.5 m from the frog
        Event(54.5 / 20.0, 53.4, "break", 0.9),  # at 54.5 m: 1.5 m from the break
        Event(300.0 / 20.0, 299.0, "crack", 0.9, known=True),  # known: no alarm to inspect
    ]
    routes._inspect(tm, run, events)
    assert [s.chainage_m for s in tm.defects()] == [53.4]
    frog = tm.near(137.5)
    assert frog is not None and (frog.kind, frog.source, frog.marked_known) == (
        "frog",
        "asset",
        True,
    )
    assert tm.near(299.0) is None


def test_a_randomised_line_keeps_its_track_and_car_and_changes_only_the_load() -> None:
    from railfbg.detect import routes
    from railfbg.detect.corpus import draw_physics

    # The load given replaces the drawn one and leaves every other draw as it was.
    free = draw_physics(np.random.default_rng([7, 18]))
    same = draw_physics(np.random.default_rng([7, 18]), load=free["tags"]["load"])
    assert same["tags"] == free["tags"]  # the tags' load is rounded to 1e-4
    assert same["overrides"] == pytest.approx(free["overrides"], rel=1e-4)
    empty = routes.line_physics(7, 0.0)["overrides"]
    full = routes.line_physics(7, 1.0)["overrides"]
    differ = {k for k in full if full[k] != empty[k]}
    assert differ == {"vehicle.carbody_mass", "vehicle.k1", "vehicle.c1"}
    assert full["vehicle.carbody_mass"] - empty["vehicle.carbody_mass"] == pytest.approx(14.0e3)

    runs = routes.route_runs(1, 1, 7, physics="randomised")
    assert [r.tags["rail"] for r in runs] == [free["tags"]["rail"]] * 2
    for r in runs:
        lo, hi = routes.LOADED if r.loaded else routes.EMPTY
        assert lo <= r.tags["load"] <= hi
        assert r.tags["stiffness"] == free["tags"]["stiffness"]
        assert routes.describe(r).startswith(free["tags"]["rail"] + " x")
    presets = routes.route_runs(1, 1, 7)
    assert [r.speed for r in presets] == [r.speed for r in runs]  # the same draws per run
    assert routes.describe(presets[0]) == "presets"
    assert not np.allclose(presets[0].accel, runs[0].accel)
    with pytest.raises(ValueError, match="physics must be one of presets, randomised"):
        routes.route_runs(1, 1, 7, physics="random")


def test_evaluate_routes_cli_writes_every_map_and_history_count(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from railfbg.detect import routes

    out = tmp_path / "routes"
    argv = ["evaluate-routes", "-o", str(out), "--history", "1", "--tests", "1", "--lines", "1"]
    assert main(argv) == 0
    assert "# Route evaluation: track memory" in capsys.readouterr().out
    assert "; the map's struck calls: all" in (out / "routes.md").read_text()
    result = json.loads((out / "routes.json").read_text())
    assert set(result) == {"none", *routes.MAPS}
    assert all(set(result[m]) == {"0", "1"} for m in routes.MAPS)
    # One test run of one line: every feature passed once, the defects of the first test run.
    first = [kind for t, _, kind in routes.DEFECTS if t == 0]
    for cells in result.values():
        for row in cells.values():
            assert row["feature_passes"] == len(routes.FEATURES)
            assert (row["breaks_new"], row["cracks_new"]) == (
                first.count("break"),
                first.count("crack"),
            )
            assert 0.0 < row["plain_km"] < routes.LINE_M / 1000.0
    assert (out / "routes.md").read_text().count("| assets, inspected |") == 2
    assert (out / "routes.png").read_bytes()[:4] == b"\x89PNG"
    # A nonsense count is a one-line usage error.
    assert main(["evaluate-routes", "-o", str(out), "--tests", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--tests" in err and "\n" not in err and "Traceback" not in err
    with pytest.raises(SystemExit) as bad:
        main([*argv, "--physics", "random"])
    assert bad.value.code == 2
    with pytest.raises(SystemExit) as bad:
        main([*argv, "--struck", "some"])
    assert bad.value.code == 2
    # Held-out physics: the line's track and car are named in the report.
    assert main([*argv, "--physics", "randomised", "--seed", "3"]) == 0
    drawn = routes.describe(routes.route_runs(0, 1, 3, physics="randomised")[0])
    named = f"randomised physics (the lines' track and car: {drawn})"
    assert named in (out / "routes.md").read_text()


# -- coverage and vigilance ---------------------------------------------------------------


def test_coverage_counts_the_runs_over_each_stretch_and_round_trips(tmp_path: Path) -> None:
    tm = TrackMap([Site(150.0, "left", "frog", "asset"), Site(60.0, "", "bolted_joint", "asset")])
    for span in ((0.0, 100.0), (50.0, 200.0), (-10.0, 20.0)):
        tm.observe([], span, rails="left")
    tm.observe([], (0.0, 200.0), rails="right")  # the other rail: its own count
    assert tm.coverage["left"] == [
        (-10.0, 0.0, 1),
        (0.0, 20.0, 2),
        (20.0, 50.0, 1),
        (50.0, 100.0, 2),
        (100.0, 200.0, 1),
    ]
    assert [tm.passes_at(x, "left") for x in (-5, 10, 30, 75, 150, 250)] == [1, 2, 1, 2, 1, 0]
    assert [tm.passes_at(x, "right") for x in (-5, 10, 150)] == [0, 1, 1]
    assert tm.passes_at(10.0) == 0  # no run of an unknown rail
    # A car's two axle boxes as one run over both rails: each rail's count, each site once.
    tm.observe([], (0.0, 200.0), rails=("left", "right"))
    assert (tm.passes_at(150.0, "left"), tm.passes_at(150.0, "right")) == (2, 2)
    # A site is passed by the runs over its rail; a site of either rail by every run.
    assert [s.runs_passed for s in tm.sites] == [4, 2]
    tm.save(tmp_path / "m.json")
    assert TrackMap.load(tmp_path / "m.json").coverage == tm.coverage
    # A map written before coverage existed loads with none.
    d = tm.to_dict()
    del d["coverage"]
    (tmp_path / "old.json").write_text(json.dumps(d))
    assert TrackMap.load(tmp_path / "old.json").coverage == {}
    for bad, what in (({"left": [[0, 10, 1], [5, 20, 1]]}, "overlap"), ({"up": []}, "rail")):
        d["coverage"] = bad
        (tmp_path / "bad.json").write_text(json.dumps(d))
        with pytest.raises(TrackMapError, match=rf"bad\.json: bad track map contents.*{what}"):
            TrackMap.load(tmp_path / "bad.json")


def test_a_new_site_counts_the_runs_that_passed_it_before() -> None:
    tm = TrackMap()
    for _ in range(3):
        tm.observe([], (0.0, 100.0), rails="left")
    tm.observe([Observation(30.0, np.zeros(4), "none", "left")], (0.0, 100.0), rails="left")
    (site,) = tm.sites
    assert (site.runs_seen, site.runs_passed) == (1, 4)
    assert site.confidence == pytest.approx(1 / 5)


def test_coverage_stays_bounded_and_never_overclaims(monkeypatch: pytest.MonkeyPatch) -> None:
    import railfbg.detect.trackmap as trackmap

    monkeypatch.setattr(trackmap, "MAX_COVERAGE", 8)
    tm = TrackMap()
    spans = [(10.0 * k, 10.0 * k + 5.0 + k) for k in range(12)] + [(0.0, 300.0)]
    for lo, hi in spans:
        tm.observe([], (lo, hi))
    assert len(tm.coverage[""]) <= 8
    xs = np.linspace(-5.0, 305.0, 3101)
    truth = np.array([sum(lo <= x <= hi for lo, hi in spans) for x in xs])
    got = np.array([tm.passes_at(x) for x in xs])
    assert np.all(got <= truth)  # merged stretches count the lower of the two
    assert np.all(got[(xs > 0.5) & (xs < 299.5)] >= 1)


class Graded:
    """Toy network giving log-probabilities on input 0 (log10 peak |d1|): p_break 0.9 above
    1.5, 0.3 between 0.5 and 1.5 (the crack band of :class:`Rule`), else 0.01; p_crack 0.01.
    With the identity calibration the probabilities are exactly these."""

    n_inputs = FeatureConfig(kind="event").n_features

    def predict(self, x: npt.ArrayLike) -> npt.NDArray[np.float64]:
        f = np.atleast_2d(np.asarray(x, dtype=np.float64))[:, 0]
        pb = np.where(f > 1.5, 0.9, np.where(f > 0.5, 0.3, 0.01))
        out: npt.NDArray[np.float64] = np.log(np.stack([0.99 - pb, np.full_like(pb, 0.01), pb], 1))
        return out


def vigilant_detector() -> Detector:
    from railfbg.detect.classes import Calibration, Decision, OperatingPoint

    identity = Calibration(((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)), (0.0, 0.0, 0.0))
    d = Decision(identity, OperatingPoint(0.5, 0.5), OperatingPoint(0.2, 0.5))
    return Detector(Graded(), FeatureConfig(kind="event"), decision=d)


def test_a_new_impact_where_the_map_saw_nothing_is_judged_vigilantly() -> None:
    det, tm = vigilant_detector(), TrackMap()
    new = [(150.0, 2.0), (250.0, 3.5)]  # a quiet joint, and a new impact in the crack band
    x, odo = line(new, seed=9)
    # On its own, or on the map's first or second run over the place, the default point decides.
    assert alarms(det.detect(x, FS, position=odo)) == []
    assert alarms(det.detect(x, FS, position=odo, track_map=TrackMap())) == []
    x1, odo1 = line([(150.0, 2.0)], seed=1)
    det.detect(x1, FS, position=odo1, track_map=tm)
    assert tm.passes_at(250.0) == 1
    assert alarms(det.detect(x, FS, position=odo, track_map=TrackMap.from_dict(tm.to_dict()))) == []
    x2, odo2 = line([(150.0, 2.0)], seed=2, offset=1.0)
    det.detect(x2, FS, position=odo2, track_map=tm)
    # Two runs passed 250 m and saw nothing there: the new impact is called at the vigilant point.
    events = alarms(det.detect(x, FS, position=odo, track_map=TrackMap.from_dict(tm.to_dict())))
    assert [(e.kind, round(e.score, 6)) for e in events] == [("break", 0.3)]
    assert abs(events[0].position_m - 250.0) < 1.0
    # The same impact within 2 m of the joint is not: the default decides there.
    x3, odo3 = line([(150.0, 2.0), (151.8, 3.5)], seed=3)
    events = det.detect(x3, FS, position=odo3, track_map=TrackMap.from_dict(tm.to_dict()))
    assert len(at(events, 151.8)) == 0 and alarms(events) == []
    # A stream on the car judges it the same way, as it goes.
    s = det.stream(FS, track_map=TrackMap.from_dict(tm.to_dict()))
    got = []
    for k in range(0, x.size, 997):
        got += s.process(x[k : k + 997], position=odo[k : k + 997])
    got += s.flush()
    assert [(e.kind, round(e.score, 6)) for e in alarms(got)] == [("break", 0.3)]


def test_the_recordings_edges_are_neither_judged_nor_learned_by_the_map() -> None:
    det, tm = vigilant_detector(), TrackMap()
    for seed in (1, 2):  # two quiet runs: the whole line is vigilant but the joint at 150 m
        x, odo = line([(150.0, 2.0)], seed=seed)
        det.detect(x, FS, position=odo, track_map=tm)
    assert tm.passes_at(399.0) == 2 and tm.passes_at(1.0) == 2

    def run(lo: int, hi: int) -> tuple[list[Event], list[bool], TrackMap]:
        """A run whose samples lo..hi stand 10 m/s^2 higher: a step up and down, or, at either
        end, a step against the quiet before the first sample or the zeros padded after the
        last; the alarms, which candidates were cut and the map after."""
        x, odo = line([(150.0, 2.0)], seed=7)
        x[lo:hi] += 10.0
        m = TrackMap.from_dict(tm.to_dict())
        s = det.stream(FS, track_map=m)
        cuts: list[bool] = []
        seen = s.backend.observer
        assert seen is not None

        def observer(c: Candidate, *rest: Any) -> None:
            cuts.append(c.cut)
            seen(c, *rest)

        s.backend.observer = observer
        events = s.process(x, position=odo) + s.flush()
        return alarms(events), cuts, m

    # Inside the line the steps are the rail's: a new impact where the map saw nothing is
    # called at the vigilant point, and learned.
    got, cuts, m = run(15000, 15020)
    assert [(e.kind, round(e.score, 6)) for e in got] == [("break", 0.3)]
    assert abs(got[0].position_m - 300.0) < 1.0 and not any(cuts)
    site = m.near(300.0)
    assert site is not None and site.is_defect
    # At the end of the recording (and at its start) the same step is the edge's: the default
    # point lets it pass, and the map neither calls it nor learns it.
    n = round(400.0 / SPEED * FS)
    for lo, hi in ((n - 20, n), (0, 20)):
        got, cuts, m = run(lo, hi)
        assert got == [] and cuts.count(True) == 1
        assert [round(site.chainage_m) for site in m.sites] == [150]


class Quiet(Graded):
    """Toy network that calls nothing anything: p_break 0.01 whatever the input."""

    def predict(self, x: npt.ArrayLike) -> npt.NDArray[np.float64]:
        n = np.atleast_2d(np.asarray(x, dtype=np.float64)).shape[0]
        return np.log(np.tile([0.98, 0.01, 0.01], (n, 1)))


def test_an_impact_as_hard_as_the_lines_joints_where_the_map_saw_nothing_is_a_defect() -> None:
    det = vigilant_detector()
    det = Detector(Quiet(), det.features, decision=det.decision)
    joints = [(50.0, 2.0), (100.0, 2.0), (150.0, 2.0), (200.0, 2.0)]
    tm, few = TrackMap(), TrackMap()
    for seed in (1, 2, 3):  # three quiet runs: each joint a site with a signature of 3 runs
        x, odo = line(joints, seed=seed)
        det.detect(x, FS, position=odo, track_map=tm)
        x, odo = line(joints[:2], seed=seed)
        det.detect(x, FS, position=odo, track_map=few)
    assert all(s.n == 3 for s in tm.sites) and len(tm.sites) == 4

    def called(
        impacts: list[tuple[float, float]],
        m: TrackMap | None,
        short: float = 0.0,
        struck: str = "all",
    ) -> list[tuple[str, float]]:
        """The alarms of a run with ``impacts`` besides the joints, and a short impact of
        amplitude ``short`` at 250 m (one sample up, one down: its energy in the finest scale)."""
        x, odo = line(joints + impacts, seed=7)
        k = round(250.0 / SPEED * FS)
        x[k : k + 2] += short * np.array([1.0, -1.0])
        copy = None if m is None else TrackMap.from_dict(m.to_dict())
        events = alarms(det.detect(x, FS, position=odo, track_map=copy, struck=struck))
        return [(e.kind, round(e.position_m)) for e in events]

    # 1.5 times a joint's strike at 250 m: the network calls it nothing, on its own or with a
    # map; where the map has passed twice, seen nothing and knows how hard its joints strike,
    # it is a break.
    assert called([(250.0, 3.0)], None) == []
    assert called([(250.0, 3.0)], tm) == [("break", 250)]
    # Half a joint's strike is not; nor is any strike where the map knows fewer than 3 sites.
    assert called([(250.0, 1.0)], tm) == []
    assert called([(250.0, 3.0)], few) == []
    bare = TrackMap()  # two runs passed and saw nothing at all: no joints to compare with
    for _ in range(2):
        bare.observe([], (0.0, 400.0))
    x, odo = line([(250.0, 3.0)], seed=7)
    assert alarms(det.detect(x, FS, position=odo, track_map=bare)) == []
    # A wheel flat strikes that hard once a turn (2.9 m) wherever the car is: set aside.
    assert called([(300.0 + 2.9 * k, 3.0) for k in range(6)], tm) == []
    # A short impact as hard as a joint's on the finest scale, weaker on the coarser ones (a
    # crack or a squat): a crack. Half as hard there: nothing.
    assert called([], None, short=2.0) == []
    assert called([], tm, short=2.0) == [("crack", 250)]
    assert called([], tm, short=1.0) == []
    # The operator's choice of forms: the break form alone keeps the break and drops the
    # crack; none at all leaves both to the network, which calls them nothing.
    assert called([(250.0, 3.0)], tm, struck="breaks") == [("break", 250)]
    assert called([], tm, short=2.0, struck="breaks") == []
    assert called([(250.0, 3.0)], tm, struck="off") == []
    assert called([], tm, short=2.0, struck="off") == []
    with pytest.raises(ValueError, match="struck forms 'some': expected one of all, breaks, off"):
        called([], tm, struck="some")


def test_struck_as_weighs_the_scales_together_for_a_break_and_the_fine_ones_for_an_impact() -> None:
    from railfbg.detect.memory import CRACK_TILT, IMPACT_MARGIN, struck_as

    # Harder than the typical site on most scales, softer on the finest: as hard overall.
    assert struck_as([-0.1, 0.1, 0.2, 0.1]) == "break"
    assert struck_as([0.375, -0.125, -0.125, -0.125]) == "break"  # mean exactly 0
    assert struck_as([0.375, -0.125, -0.125, -0.25]) == "crack"  # mean < 0, fine, tilted
    # Nearly as hard on the finest scale, its energy tilted to it: a crack.
    fine = -IMPACT_MARGIN + 0.01
    assert struck_as([fine, -0.4, -0.5, fine - CRACK_TILT - 0.01]) == "crack"
    assert struck_as([fine, -0.4, -0.5, fine - CRACK_TILT]) == "crack"  # tilt exactly CRACK_TILT
    # Nearly as hard on the finest scale and less tilted: a parted rail under a light wheel.
    assert struck_as([-0.15, -0.2, -0.3, -0.15 - CRACK_TILT + 0.05]) == "break"
    assert struck_as([-0.15, -0.3, -0.3, -0.15]) == "break"  # no tilt at all
    # Tilted to the coarse scales (plain track's long waves), or too soft on the finest: nothing.
    assert struck_as([-0.15, -0.1, -0.1, -0.14]) == "none"
    assert struck_as([-IMPACT_MARGIN - 0.05, -0.6, -0.8, -1.0]) == "none"
    assert struck_as([-0.5, -0.5, -0.5, -0.5]) == "none"
    assert struck_as([]) == "none"
    assert struck_as([0.5, float("nan"), 0.5, 0.5]) == "none"
    # The break form alone, or no form at all.
    assert struck_as([-0.1, 0.1, 0.2, 0.1], "breaks") == "break"
    assert struck_as([-0.15, -0.3, -0.3, -0.15], "breaks") == "none"  # the impact form's break
    assert struck_as([fine, -0.4, -0.5, fine - CRACK_TILT], "breaks") == "none"
    assert struck_as([0.5, 0.5, 0.5, 0.5], "off") == "none"


def test_a_defect_site_is_judged_vigilantly_on_every_later_run() -> None:
    det, tm = vigilant_detector(), TrackMap()
    x, odo = line([(220.0, 60.0)], seed=0)  # a break, called at the default point
    assert [e.kind for e in alarms(det.detect(x, FS, position=odo, track_map=tm))] == ["break"]
    # Next run the same break rings less (a slower car): the default point would let it pass.
    x, odo = line([(220.0, 3.5)], seed=1)
    assert alarms(det.detect(x, FS, position=odo)) == []
    events = alarms(det.detect(x, FS, position=odo, track_map=tm))
    assert [(e.kind, e.known) for e in events] == [("break", False)]


def test_a_defect_site_reports_even_what_the_network_calls_nothing() -> None:
    det, tm = vigilant_detector(), TrackMap()
    x, odo = line([(220.0, 60.0)], seed=0)
    assert [e.kind for e in alarms(det.detect(x, FS, position=odo, track_map=tm))] == ["break"]
    # The break struck so softly that even the vigilant point calls it nothing (p_break 0.01).
    x, odo = line([(220.0, 0.6)], seed=1)
    events = alarms(det.detect(x, FS, position=odo, track_map=tm))
    assert [(e.kind, e.known, round(e.score, 6)) for e in events] == [("break", False, 0.01)]


def test_a_site_that_appears_where_the_map_saw_nothing_is_never_trusted() -> None:
    det, tm = vigilant_detector(), TrackMap()
    for seed in (1, 2):  # two quiet runs over 250 m
        x, odo = line([(150.0, 2.0)], seed=seed)
        det.detect(x, FS, position=odo, track_map=tm)
    # A small new impact the vigilant point lets pass (p_break 0.01): the map learns a site...
    x, odo = line([(150.0, 2.0), (250.0, 0.6)], seed=3)
    assert alarms(det.detect(x, FS, position=odo, track_map=tm)) == []
    site = tm.near(250.0)
    assert site is not None and site.source == "learned" and site.quiet_before == 2
    # ...that it never trusts: seen on every run from then on, the same impact grown into the
    # crack band is still judged vigilantly (a break, p 0.3), never known.
    for seed in range(4, 9):
        x, odo = line([(150.0, 2.0), (250.0, 0.6)], seed=seed)
        det.detect(x, FS, position=odo, track_map=tm)
    assert site.runs_seen == 6 and site.runs_passed == 8
    x, odo = line([(150.0, 2.0), (250.0, 3.5)], seed=9)
    events = alarms(det.detect(x, FS, position=odo, track_map=tm))
    assert [(e.kind, round(e.score, 6)) for e in events] == [("break", 0.3)]
    # The joint, there from the first run, is trusted: the same impact there is left to the
    # default point, which lets it pass.
    x, odo = line([(150.0, 3.5)], seed=10)
    assert alarms(det.detect(x, FS, position=odo, track_map=tm)) == []


def _site(runs: list[tuple[float, float]]) -> Site:
    """A one-scale site seen at (speed m/s, log10 peak) on each run."""
    s = Site(0.0)
    for v, y in runs:
        s.add(np.array([y]), v)
    return s


def test_the_spread_a_site_allows_is_wider_where_it_knows_less() -> None:
    from railfbg.detect.trackmap import SLOPE_WEIGHT, SPREAD_PRIOR, SPREAD_PRIOR_WEIGHT

    s = _site([(10.0, 0.0), (20.0, 0.3), (30.0, 0.5), (15.0, 0.2)])
    # Closed form: residual variance of the 2-parameter fit with the prior worth k runs, times
    # 1 + 1/n + (u - mean u)^2 / Sxx (the prediction variance of a regression).
    u = np.log10(np.array([10.0, 20.0, 30.0, 15.0]) / 20.0)
    y = np.array([0.0, 0.3, 0.5, 0.2])
    _, b, rss = s._fit()
    sxx = float(np.sum((u - u.mean()) ** 2)) + SLOPE_WEIGHT
    var = (float(rss[0]) + SPREAD_PRIOR_WEIGHT * SPREAD_PRIOR**2) / (4 - 2 + SPREAD_PRIOR_WEIGHT)
    for v in (20.0, 40.0, 8.0):
        uv = np.log10(v / 20.0)
        want = np.sqrt(var * (1 + 1 / 4 + (uv - u.mean()) ** 2 / sxx))
        np.testing.assert_allclose(s.spread(v, predictive=True), [want], rtol=1e-12)
    assert s.spread(40.0, predictive=True)[0] > s.spread(20.0, predictive=True)[0]
    # The slope is the least-squares one shrunk towards the prior (weights in u^2 units).
    assert abs(float(b[0]) - float(np.polyfit(u, y, 1)[0])) < 0.2


def test_a_noisier_run_is_neither_a_change_nor_unlike() -> None:
    # A site seen on 4 quiet runs: fine scale 0.1 g, coarse 3 g, at 20 m/s.
    s = _site([])
    for _ in range(4):
        s.add(np.log10(np.array([0.1, 3.0])), 20.0)
    s.runs_seen = 4
    # A run with a noise sigma of 0.2 g at the fine scale: the peak there is the noise's.
    peaks = np.log10(np.array([0.6, 3.0]))
    assert s.compare(peaks, 20.0) == "change"  # six times the fine scale's peak, were it real
    assert s.compare(peaks, 20.0, noise=np.log10(np.array([0.2, 0.01]))) == "like"
    # Where the noise is low, the same growth is a change.
    assert s.compare(peaks, 20.0, noise=np.log10(np.array([0.001, 0.01]))) == "change"


def test_a_candidate_carries_the_noise_level_it_was_seen_in() -> None:
    from railfbg.detect.candidates import CandidateConfig, CandidateStream

    rng = np.random.default_rng(4)
    sigma = np.array([0.02, 0.05, 0.1, 0.3])  # per scale, model units
    d = rng.normal(0.0, 1.0, (20000, 4)) * sigma
    d[12000:12006, 0] += 2.0  # one impact on the finest scale
    stream = CandidateStream(4, FS, CandidateConfig())
    out = [c for c in stream.process(d) + stream.flush() if hasattr(c, "end")]
    hit = [c for c in out if abs(c.impact - 12000) < 10]
    assert len(hit) == 1 and hit[0].noise is not None
    np.testing.assert_allclose(hit[0].noise, sigma, rtol=0.25)


def test_a_wheel_flat_is_not_called_where_the_map_saw_nothing() -> None:
    det, tm = vigilant_detector(), TrackMap()
    for seed in (1, 2):  # two quiet runs
        x, odo = line([(50.0, 2.0)], seed=seed)
        det.detect(x, FS, position=odo, track_map=tm)
    # A flat on a wheel of 2.9 m circumference: a strike in the crack band every turn, from
    # 200 m; and one lone strike of the same size at 120 m.
    flat = [(200.0 + 2.9 * k, 3.5) for k in range(6)]
    x, odo = line([(50.0, 2.0), (120.0, 3.5), *flat], seed=3)
    for got in (
        det.detect(x, FS, position=odo, track_map=TrackMap.from_dict(tm.to_dict())),
        _streamed(det, x, odo, TrackMap.from_dict(tm.to_dict())),
    ):
        assert [(round(e.position_m), e.kind) for e in alarms(got)] == [(120, "break")]
    # Two strikes are not yet a series: each could be a defect.
    x, odo = line([(200.0, 3.5), (202.9, 3.5)], seed=4)
    got = det.detect(x, FS, position=odo, track_map=TrackMap.from_dict(tm.to_dict()))
    assert [round(e.position_m, 1) for e in alarms(got)] == [200.0, 202.9]


def _streamed(
    det: Detector, x: npt.NDArray[np.float64], odo: npt.NDArray[np.float64], tm: TrackMap
) -> list[Event]:
    s = det.stream(FS, track_map=tm)
    got = []
    for k in range(0, x.size, 997):
        got += s.process(x[k : k + 997], position=odo[k : k + 997])
    return got + s.flush()


def test_weaker_than_its_site_is_like_it_stronger_is_not() -> None:
    # A frog seen on 4 runs at 10-20 m/s, its peak rising with speed; passed at 30 m/s it rings
    # less than the fit's extrapolation: still the frog. Three spreads above it is not.
    s = _site([(10.0, 0.0), (14.0, 0.2), (17.0, 0.35), (20.0, 0.5)])
    s.runs_seen = 2  # (too few runs for a change: the like band alone decides)
    want = float(s.expected(30.0)[0])
    assert s.compare(np.array([want - 1.0]), 30.0) == "like"
    above = float(3.0 * min(s.spread(30.0, predictive=True)[0], 0.25))
    assert s.compare(np.array([want + above - 0.01]), 30.0) == "like"
    assert s.compare(np.array([want + above + 0.01]), 30.0) == "unlike"


def test_lookups_match_a_scan_of_every_site_as_the_map_changes() -> None:
    rng = np.random.default_rng(7)
    tm = TrackMap(
        Site(float(x), str(rng.choice(["left", "right", ""]))) for x in rng.uniform(0, 500, 300)
    )

    def scan(x: float, rail: str, tol: float) -> set[int]:
        return {
            id(s)
            for s in tm.sites
            if abs(s.chainage_m - x) <= tol and (not rail or not s.rail or s.rail == rail)
        }

    def check() -> None:
        for x in rng.uniform(-5, 505, 200):
            for rail in ("left", ""):
                assert {id(s) for s in tm.within(float(x), rail, 2.0)} == scan(float(x), rail, 2.0)

    check()
    # A run moves learned sites (their place is the mean of their sightings) and adds some.
    obs = [
        Observation(float(s.chainage_m + 0.9), np.zeros(4), "none", s.rail) for s in tm.sites[::3]
    ]
    obs += [Observation(float(x), np.zeros(4), "none", "left") for x in rng.uniform(0, 500, 40)]
    tm.observe(obs, (0.0, 500.0), rails=("left", "right"))
    check()
    tm.mark_repaired(tm.sites[5].chainage_m)  # (no defect there: nothing changes)
    tm.observe([], (0.0, 500.0), alarms=[(250.0, "break", "left")], rails="left")
    assert tm.mark_repaired(250.0, "left") is not None  # removed
    check()
    tm.sites.append(Site(123.4, "left"))  # callers append to the list
    check()
    tm.sites = tm.sites[::2]  # or replace it (the car's merge of the fleet's map)
    check()
    assert tm.passes_at(100.0, "left") == 2 and tm.passes_at(100.0, "right") == 1


def test_a_vigilant_call_at_the_end_of_a_stream_is_not_lost() -> None:
    det, tm = vigilant_detector(), TrackMap()
    for seed in (1, 2):
        x, odo = line([(50.0, 2.0)], seed=seed)
        det.detect(x, FS, position=odo, track_map=tm)
    x, odo = line([(397.0, 3.5)], seed=3)  # 3 m before the end: the run never passes it by 7 m
    s = det.stream(FS, track_map=tm)
    got = s.process(x, position=odo)
    assert alarms(got) == []  # waiting for the strikes a wheel turn on
    s.memory.finish(learn=False)  # (a checkpoint on the car reads the record mid-run)
    got += s.flush()
    assert [(round(e.position_m), e.kind) for e in alarms(got)] == [(397, "break")]
