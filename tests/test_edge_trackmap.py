"""Track memory on the car: ``[track_map]``, the map on disk across runs, what it suppresses and
what it never does, the counts, and ``Alert.known_site_m``.

The captures are real interrogator captures (the forward model's counts at 1 MS/s) of short
bursts, run through the whole edge chain (engine, pipeline, runtime); the classifier is
test_edge's ``_BySize`` (classes by the finest scale's peak), so which burst is a crack, a break
or nothing is known beforehand, and the map is what is under test.
"""

from __future__ import annotations

import io
import itertools
import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from railfbg.detect.config import FeatureConfig
from railfbg.detect.detector import Detector
from railfbg.detect.trackmap import TrackMap, TrackMapError
from railfbg.edge.check import check
from railfbg.edge.config import (
    AlertsSection,
    ConfigError,
    EdgeConfig,
    InterrogatorSection,
    TrackMapSection,
)
from railfbg.edge.pipeline import FixedSpeed, Pipeline
from railfbg.edge.runtime import JsonLog, RunReport, Runtime
from railfbg.ingest.capture import write_capture
from railfbg.sim.interrogator import InterrogatorModel
from test_edge import FS_IN, _AlwaysBreak, _blocks, _BySize

JOINT_SMALL = 0.6  # m/s^2 for 1 ms: a candidate the classifier calls nothing
JOINT_BIG = 1.0  # the same joint hit a little harder: a crack, like its signature
BREAK = 3.0  # a break
DET = Detector(_BySize(), FeatureConfig(kind="event"))


def burst_capture(path: Path, seconds: float, bursts: list[tuple[int, float, float]]) -> Path:
    """A capture at 1 MS/s of 1 ms bursts (engine column, time s, m/s^2) on silence, through
    the interrogator's forward model; its calibration is ``cal.json`` beside it."""
    n = round(seconds * FS_IN)
    acc = np.zeros((n, 6))
    for col, t, amp in bursts:
        k = round(t * FS_IN)
        acc[k : k + 1000, col] += amp
    model = InterrogatorModel(seed=3)
    counts = model.synthesizer(seed=4).counts(acc, np.zeros(n))
    model.calibration().save(path.parent / "cal.json")
    write_capture(
        path, counts, model.calibration().layout(), samples_per_frame=1000,
        t0_ns=1_700_000_000 * 10**9,
    )  # fmt: skip
    return path


def _config(tmp: Path, cap: Path, track_map: TrackMapSection | None) -> EdgeConfig:
    return EdgeConfig(
        fleet="f",
        vehicle="car-1",
        interrogator=InterrogatorSection(source=str(cap), calibration=tmp / "cal.json", pace="max"),
        alerts=None,
        fixed_speed_mps=10.0,
        track_map=track_map,
    )


def _run(tmp: Path, cap: Path, track_map: TrackMapSection | None) -> RunReport:
    rt = Runtime(_config(tmp, cap, track_map), log=JsonLog(io.StringIO()), detector=DET)
    return rt.run()


def _got(rep: RunReport) -> list[tuple[str, str, int]]:
    return [(d.side, d.alert.kind, round(d.alert.position.odometer_m)) for d in rep.detections]


# -- config --------------------------------------------------------------------------------------

BASE = """
fleet = "f"
vehicle = "car-1"
[interrogator]
source = "udp://127.0.0.1:0"
calibration = "cal.json"
[speed]
fixed_mps = 20.0
"""
ALERTS = """
[alerts]
outbox = "outbox.sqlite"
insecure = true
"""


def _load(tmp: Path, body: str) -> EdgeConfig:
    p = tmp / "edge.toml"
    p.write_text(body)
    return EdgeConfig.load(p)


def test_track_map_table_resolves_and_defaults(tmp_path: Path) -> None:
    assert _load(tmp_path, BASE).track_map is None
    cfg = _load(tmp_path, BASE + '[track_map]\npath = "maps/line.json"\n')
    assert cfg.track_map == TrackMapSection(tmp_path / "maps" / "line.json", "left", "right", False)
    cfg = _load(tmp_path, BASE + ALERTS + '[track_map]\npath = "m.json"\nleft_rail = "right"\n'
                'right_rail = "left"\n')  # fmt: skip
    assert cfg.track_map is not None and cfg.track_map.fetch  # a link: fetch by default
    assert (cfg.track_map.left_rail, cfg.track_map.right_rail) == ("right", "left")
    assert cfg.track_map.struck == "all"
    cfg = _load(tmp_path, BASE + '[track_map]\npath = "m.json"\nstruck = "breaks"\n')
    assert cfg.track_map is not None and cfg.track_map.struck == "breaks"


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ('[track_map]\nleft_rail = "left"\n', "track_map.path: missing"),
        ('[track_map]\npath = "m.json"\nleft_rail = "middle"\n', "track_map.left_rail"),
        ('[track_map]\npath = "m.json"\ncolour = 1\n', "track_map.colour"),
        ('[track_map]\npath = "m.json"\nfetch = "yes"\n', "track_map.fetch"),
        ('[track_map]\npath = "m.json"\nfetch = true\n', "track_map.fetch: needs"),
        ("[track_map]\npath = 3\n", "track_map.path"),
        ('[track_map]\npath = "m.json"\nstruck = "some"\n', "track_map.struck: 'some'"),
        ('[track_map]\npath = "m.json"\nstruck = 1\n', "track_map.struck: 1"),
    ],
)
def test_track_map_errors_name_the_field(tmp_path: Path, table: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        _load(tmp_path, BASE + table)


# -- runs against the map on disk ----------------------------------------------------------------


def test_a_joint_learned_on_run_1_raises_nothing_on_run_2_and_a_break_is_reported_again(
    tmp_path: Path,
) -> None:
    path = tmp_path / "line.json"
    tc = TrackMapSection(path, fetch=False)
    # Run 1: the joint at 3 m (the classifier calls it nothing) and a break at 7 m on the left.
    run1 = burst_capture(tmp_path / "r1.rfbg", 1.0, [(2, 0.3, JOINT_SMALL), (2, 0.7, BREAK)])
    rep = _run(tmp_path, run1, tc)
    assert _got(rep) == [("left", "break", 7)]
    assert rep.detections[0].alert.known_site_m is None  # nothing benign near it
    tm = TrackMap.load(path)  # written at the run's end
    assert tm.runs == 1
    sites = {(round(s.chainage_m), s.rail, s.source) for s in tm.sites}
    assert {(3, "left", "learned"), (7, "left", "defect")} <= sites
    # Nothing else is a defect (the right side's start-up candidate is a learned site).
    assert [round(s.chainage_m) for s in tm.defects()] == [7]
    assert rep.track_map == {
        "sites": len(tm), "defects": 1, "runs": 1, "known": 0, "changes": 0,
        "site_parts_queued": 0, "checkpoints": 0, "fleet_version": 0,
    }  # fmt: skip

    # Run 2, harder at the joint (a crack to the classifier) and the break again.
    run2 = burst_capture(tmp_path / "r2.rfbg", 1.0, [(2, 0.3, JOINT_BIG), (2, 0.7, BREAK)])
    # Without the map the joint raises a crack: the map is what takes it away.
    assert _got(_run(tmp_path, run2, None)) == [("left", "crack", 3), ("left", "break", 7)]
    rep = _run(tmp_path, run2, tc)
    assert _got(rep) == [("left", "break", 7)]  # the defect site is reported again
    assert rep.track_map["known"] == 1 and rep.sides["left"]["known"] == 1
    assert TrackMap.load(path).runs == 2

    # Run 3: a break right at the joint, ten times its size, is not like the joint: reported,
    # the joint beside it. (One four times its size is, on a signature of two runs that
    # differed by 1.7 times: railfbg.detect.trackmap.Site.compare.)
    run3 = burst_capture(tmp_path / "r3.rfbg", 1.0, [(2, 0.3, 3 * BREAK)])
    rep = _run(tmp_path, run3, tc)
    assert _got(rep) == [("left", "break", 3)]
    near = rep.detections[0].alert.known_site_m
    assert near is not None and 0 <= near < 0.1
    assert json.loads(rep.detections[0].alert.to_json())["known_site_m"] == near


def test_rails_follow_the_config(tmp_path: Path) -> None:
    # The left axle box runs over the right rail: its sites carry that rail.
    path = tmp_path / "line.json"
    cap = burst_capture(tmp_path / "r.rfbg", 1.0, [(2, 0.3, JOINT_SMALL), (5, 0.6, JOINT_SMALL)])
    _run(tmp_path, cap, TrackMapSection(path, left_rail="right", right_rail="left", fetch=False))
    sites = {(round(s.chainage_m), s.rail) for s in TrackMap.load(path).sites}
    assert {(3, "right"), (6, "left")} <= sites and (3, "left") not in sites


BAD_SITE = {"chainage_m": 5.0, "n": 1, "sy": ["x"], "suy": [0.0], "syy": [0.0]}


@pytest.mark.parametrize(
    "text",
    [
        '{"format": "railfbg.trackmap", "version": 1, "sites": [{"chain',
        json.dumps({"format": "railfbg.trackmap", "version": 1, "runs": 1, "max_sites": 10,
                    "tolerance_m": 1.5, "sites": [BAD_SITE]}),
    ],
    ids=["truncated", "a string in a signature"],
)  # fmt: skip
def test_a_corrupt_map_stops_the_start_and_check_names_it(tmp_path: Path, text: str) -> None:
    path = tmp_path / "line.json"
    path.write_text(text)
    cap = burst_capture(tmp_path / "r.rfbg", 0.2, [])
    cfg = _config(tmp_path, cap, TrackMapSection(path, fetch=False))
    with pytest.raises(TrackMapError, match=str(path)) as e:
        Runtime(cfg, log=JsonLog(io.StringIO()), detector=DET)
    assert "\n" not in str(e.value)
    rep = check(cfg)
    assert any("track_map.path" in p and str(path) in p for p in rep.problems)
    # Through the command: one line, exit 1, no traceback.
    toml = tmp_path / "edge.toml"
    toml.write_text(
        f'fleet = "f"\nvehicle = "c"\n[interrogator]\nsource = "{cap}"\ncalibration = "cal.json"\n'
        f'[speed]\nfixed_mps = 10.0\n[track_map]\npath = "line.json"\n'
    )
    for args in (["--check"], []):
        r = subprocess.run(
            [sys.executable, "-m", "railfbg.cli", "run", str(toml), *args],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert r.returncode == 1 and str(path) in r.stderr and "Traceback" not in r.stderr


def test_without_a_map_nothing_changes(tmp_path: Path) -> None:
    # The first run against an empty map reports exactly what a run without one does, and an
    # alert without a map carries no known_site_m.
    cap = burst_capture(tmp_path / "r.rfbg", 1.0, [(2, 0.3, JOINT_BIG), (5, 0.7, BREAK)])
    plain = _run(tmp_path, cap, None)
    mapped = _run(tmp_path, cap, TrackMapSection(tmp_path / "m.json", fetch=False))

    def key(rep: RunReport) -> list[tuple[object, ...]]:
        return [
            (d.side, d.alert.kind, d.alert.stage, d.alert.position.odometer_m, d.alert.score,
             d.alert.detected_ns, d.alert.excerpt)
            for d in rep.detections
        ]  # fmt: skip

    assert key(plain) == key(mapped) and len(plain.detections) == 2
    assert plain.track_map == {}
    assert all("known_site_m" not in json.loads(d.alert.to_json()) for d in plain.detections)


def test_a_feature_across_both_rails_is_not_made_a_defect_site() -> None:
    # The two-rail pairing sets the joint aside (no alert): the map must not learn it as a
    # defect; the one-rail impact is reported and becomes one.
    det = Detector(_AlwaysBreak(), FeatureConfig(kind="event"))
    rng = np.random.default_rng(0)
    left, right = rng.normal(0, 0.05, 6000), rng.normal(0, 0.05, 6000)
    left[2000] += 5.0
    right[2003] += 4.0
    left[4000] += 5.0
    tm = TrackMap()
    p = Pipeline(det, fleet="f", vehicle="v", columns={"left": 2, "right": 5},
                 odometry=FixedSpeed(10.0), track_map=tm)  # fmt: skip
    found = [d for b in _blocks(left, right) for d in p.process(b)] + p.flush()
    assert [(d.side, round(d.alert.position.odometer_m)) for d in found] == [("left", 40)]
    assert [round(s.chainage_m) for s in tm.defects()] == [40]
    assert sorted((round(s.chainage_m), s.rail) for s in tm.sites if not s.is_defect) == [
        (20, "left"), (20, "right")
    ]  # fmt: skip
    assert tm.runs == 1 and len(p.runs) == 1  # both rails are one run


def test_config_with_alerts_and_map(tmp_path: Path) -> None:
    cfg = EdgeConfig(
        fleet="f", vehicle="car-1",
        interrogator=InterrogatorSection(source="udp://127.0.0.1:0", calibration=tmp_path),
        alerts=AlertsSection(outbox=tmp_path / "o.sqlite", insecure=True),
        track_map=TrackMapSection(tmp_path / "m.json"),
    )  # fmt: skip
    rep = check(cfg)
    assert any("none yet" in n for n in rep.notes)


def test_a_long_run_is_checkpointed_without_changing_what_it_detects(tmp_path: Path) -> None:
    cap = burst_capture(
        tmp_path / "r.rfbg", 1.3, [(2, 0.3, JOINT_SMALL), (2, 0.7, BREAK), (5, 1.0, JOINT_SMALL)]
    )
    whole = _run(tmp_path, cap, TrackMapSection(tmp_path / "a.json", fetch=False))
    tc = TrackMapSection(tmp_path / "b.json", fetch=False, checkpoint_s=0.3)
    parts = Runtime(_config(tmp_path, cap, tc), log=JsonLog(io.StringIO()), detector=DET).run()
    assert _got(parts) == _got(whole) == [("left", "break", 7)]
    assert parts.track_map["checkpoints"] == 4
    a, b = TrackMap.load(tmp_path / "a.json"), TrackMap.load(tmp_path / "b.json")
    assert a.to_dict()["sites"] == b.to_dict()["sites"] and a.runs == b.runs == 1


def test_checkpoints_split_the_record_without_loss_or_repeat() -> None:
    rng = np.random.default_rng(3)
    left, right = rng.normal(0, 0.01, 9000), rng.normal(0, 0.01, 9000)
    for k, amp in ((1500, 0.3), (3500, 5.0), (6000, 0.3)):
        left[k] += amp
    right[4500] += 0.3

    def run(every: int | None) -> tuple[Pipeline, TrackMap]:
        tm = TrackMap()
        p = Pipeline(DET, fleet="f", vehicle="v", columns={"left": 2, "right": 5},
                     odometry=FixedSpeed(10.0), track_map=tm)  # fmt: skip
        for i, blk in enumerate(_blocks(left, right)):
            p.process(blk)
            if every and i % every == every - 1:
                assert p.checkpoint()
        p.flush()
        return p, tm

    one, tm1 = run(None)
    split, tm2 = run(40)  # every 0.8 s
    assert len(one.runs) == 1 and len(split.runs) == 12
    whole = sorted(round(o.position_m, 6) for o in one.runs[0][0])
    pieces = sorted(round(o.position_m, 6) for r in split.runs for o in r[0])
    assert pieces == whole and len(whole) == 4
    assert [a for r in split.runs for a in r[2]] == one.runs[0][2]  # the break, once
    spans = [r[1] for r in split.runs]
    assert spans[0] is not None and spans[0][0] == one.runs[0][1][0]  # type: ignore[index]
    assert spans[-1] is not None and spans[-1][1] == one.runs[0][1][1]  # type: ignore[index]
    assert all(
        x is not None and y is not None and x[1] == y[0] for x, y in itertools.pairwise(spans)
    )
    assert tm1.to_dict() == tm2.to_dict()  # the map learns at the run's end either way


def test_a_stop_by_signal_writes_the_map(tmp_path: Path) -> None:
    cal = burst_capture(tmp_path / "r.rfbg", 0.1, []).parent / "cal.json"
    toml = tmp_path / "edge.toml"
    toml.write_text(
        f'fleet = "f"\nvehicle = "c"\n[interrogator]\nsource = "udp://127.0.0.1:0"\n'
        f'calibration = "{cal}"\n[speed]\nfixed_mps = 10.0\n[track_map]\npath = "line.json"\n'
    )
    p = subprocess.Popen(
        [sys.executable, "-m", "railfbg.cli", "run", str(toml)], stderr=subprocess.PIPE, text=True
    )
    try:
        first = p.stderr.readline() if p.stderr else ""
        assert '"started"' in first, first
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0
    assert TrackMap.load(tmp_path / "line.json").runs == 0  # written, though nothing ran


def test_a_lone_break_near_a_learned_joint_keeps_its_position(tmp_path: Path) -> None:
    tc = TrackMapSection(tmp_path / "m.json", fetch=False)
    _run(tmp_path, burst_capture(tmp_path / "r1.rfbg", 1.0, [(2, 0.3, JOINT_SMALL)]), tc)
    rep = _run(tmp_path, burst_capture(tmp_path / "r2.rfbg", 1.0, [(2, 0.7, BREAK)]), tc)
    assert _got(rep) == [("left", "break", 7)]
