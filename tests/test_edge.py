"""The edge runtime: config validation, the two-rail pairing, a capture through the whole chain
to a real wayside collector over zenoh, ``railfbg replay`` / ``run`` / ``demo``."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from railfbg.alerts.collector import Collector, CollectorConfig
from railfbg.alerts.link import LinkConfig
from railfbg.alerts.store import HistoryFilter
from railfbg.detect import heldout_report
from railfbg.detect.config import FeatureConfig
from railfbg.detect.detector import Detector
from railfbg.dsp import WaveletCascade
from railfbg.edge.config import (
    AlertsSection,
    ConfigError,
    DetectorSection,
    EdgeConfig,
    InterrogatorSection,
)
from railfbg.edge.engine import FeatureBlock
from railfbg.edge.pipeline import FixedSpeed, Pipeline, outcomes
from railfbg.edge.runtime import JsonLog, Runtime
from railfbg.ingest.capture import write_capture
from railfbg.sim import Scenario, TrackItem, simulate
from railfbg.sim.interrogator import InterrogatorModel

FS_IN = 1_000_000


def _cli(*args: str | Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "railfbg.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


# -- config ------------------------------------------------------------------------------------


def _toml(tmp: Path, body: str) -> Path:
    p = tmp / "edge.toml"
    p.write_text(body)
    return p


GOOD = """
fleet = "f"
vehicle = "car-1"
[interrogator]
source = "udp://127.0.0.1:0"
calibration = "cal.json"
[alerts]
outbox = "outbox.sqlite"
insecure = true
[alerts.link]
mode = "peer"
connect = ["tcp/127.0.0.1:7447"]
[speed]
fixed_mps = 20.0
"""


def test_config_loads_and_resolves_paths(tmp_path: Path) -> None:
    cfg = EdgeConfig.load(_toml(tmp_path, GOOD))
    assert cfg.interrogator.calibration == tmp_path / "cal.json"
    assert cfg.alerts is not None and cfg.alerts.outbox == tmp_path / "outbox.sqlite"
    assert cfg.fixed_speed_mps == 20.0 and cfg.vehicle_bus is None


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (('fleet = "f"', ""), "fleet: missing"),
        (('source = "udp://127.0.0.1:0"', 'source = "udp://127.0.0.1:0"\npace = "fast"'), "pace"),
        (("[speed]", "[speed]\nbogus = 1"), "speed"),
        (("fixed_mps = 20.0", "fixed_mps = 400.0"), "speed.fixed_mps"),
        (('mode = "peer"', 'mode = "peer"\ncolour = "red"'), "alerts.link.colour"),
        (('mode = "peer"', 'mode = "sideways"'), "alerts.link"),
        (("[speed]", "[detector]\nleft_column = -1\n[speed]"), "detector.left_column"),
        (("[speed]", "[detector]\nearly_alerts = 1\n[speed]"), "detector.early_alerts"),
        (("[speed]", "[vehicle_can]\ninterface = 3\n[speed]"), "interface"),
        (("[speed]", "[nonsense]\n[speed]"), "nonsense"),
    ],
)
def test_config_errors_name_the_field(
    tmp_path: Path, change: tuple[str, str], message: str
) -> None:
    body = GOOD.replace(*change)
    with pytest.raises(ConfigError, match=message):
        EdgeConfig.load(_toml(tmp_path, body))


def test_run_check_validates_the_config(tmp_path: Path) -> None:
    # --check loads the calibration (tests/test_edge_check.py: every other part)
    cal = Path(__file__).resolve().parents[1] / "fixtures" / "ingest-calibration.json"
    (tmp_path / "cal.json").write_text(cal.read_text())
    r = _cli("run", _toml(tmp_path, GOOD), "--check")
    assert r.returncode == 0 and "ok" in r.stdout
    r = _cli("run", _toml(tmp_path, GOOD.replace("fixed_mps = 20.0", "fixed_mps = -1")), "--check")
    assert r.returncode == 1 and "speed.fixed_mps" in r.stderr


# -- pairing -----------------------------------------------------------------------------------


class _AlwaysBreak:
    """A classifier that calls every candidate a break: the pairing is what is under test."""

    n_inputs = FeatureConfig(kind="event").n_features

    def predict(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros((np.asarray(x).shape[0], 3))
        out[:, 2] = 1.0
        return out


def _blocks(left: np.ndarray, right: np.ndarray, n: int = 20) -> list[FeatureBlock]:
    """Engine-like blocks at 1 kHz: the two vertical columns and their db3 cascade (input scale
    1, the default FeatureConfig's), computed by the same streaming cascade the engine runs."""
    acc = np.zeros((left.size, 6))
    acc[:, 2], acc[:, 5] = left, right
    cascades = [WaveletCascade("db3", 4) for _ in range(6)]
    out = []
    for i in range(0, left.size, n):
        a = acc[i : i + n]
        det = np.stack(
            [c.process(np.ascontiguousarray(a[:, k])).details for k, c in enumerate(cascades)]
        )
        out.append(
            FeatureBlock(i // n, 10**18 + i * 10**6, i, a, det, det, np.ones((a.shape[0], 6), bool))
        )
    return out


def test_an_event_on_both_rails_at_once_is_a_feature_and_one_rail_is_reported() -> None:
    det = Detector(_AlwaysBreak(), FeatureConfig(kind="event"))
    rng = np.random.default_rng(0)
    left = rng.normal(0, 0.05, 6000)
    right = rng.normal(0, 0.05, 6000)
    left[2000] += 5.0
    right[2003] += 4.0  # the same joint, 3 ms later and a little weaker: a pair
    left[4000] += 5.0  # one rail only
    right[5000] += 6.0
    left[5002] += 0.5  # felt through the axle, 12x weaker: not a pair
    p = Pipeline(
        det, fleet="f", vehicle="v", columns={"left": 2, "right": 5},
        odometry=FixedSpeed(10.0),
    )  # fmt: skip
    found = []
    for b in _blocks(left, right):
        found += p.process(b)
    found += p.flush()
    got = sorted((d.side, round(d.alert.position.odometer_m)) for d in found)
    assert ("left", 40) in got and ("right", 50) in got
    assert not any(abs(pos - 20) <= 1 for _, pos in got)
    assert p.stats["left"].paired == 1 and p.stats["right"].paired == 1
    # Without pairing every impact is reported.
    q = Pipeline(
        det, fleet="f", vehicle="v", columns={"left": 2, "right": 5},
        odometry=FixedSpeed(10.0), pair_ratio=0.0,
    )  # fmt: skip
    n = sum(len(q.process(b)) for b in _blocks(left, right)) + len(q.flush())
    assert n >= 5


PEAK_G_D1 = heldout_report.feature_names(4, 4).index("peak g d1")


class _BySize:
    """Final classes by the finest scale's peak (feature set 4's input 0, log10 model units):
    > 1.5 a break, > 0.4 a crack, else none."""

    n_inputs = FeatureConfig(kind="event").n_features

    def predict(self, x: np.ndarray) -> np.ndarray:
        peak = 10.0 ** np.asarray(x)[:, PEAK_G_D1]
        k = np.where(peak > 1.5, 2, np.where(peak > 0.4, 1, 0))
        return np.eye(3)[k]


def test_early_alerts_are_sent_at_once_and_concluded_once() -> None:
    det = Detector(_BySize(), FeatureConfig(kind="event"), early_network=_AlwaysBreak())
    rng = np.random.default_rng(1)
    left = rng.normal(0, 0.01, 7000)
    right = rng.normal(0, 0.01, 7000)
    left[1000] += 5.0  # a break: early, then confirmed
    left[3000] += 0.8  # a crack: early (the early net calls all breaks), then reclassified
    left[4500] += 0.25  # nothing much: early, then withdrawn
    left[6000] += 5.0
    right[6002] += 4.5  # a joint across both rails: no early alert, and no final one
    p = Pipeline(
        det, fleet="f", vehicle="v", columns={"left": 2, "right": 5},
        odometry=FixedSpeed(10.0),
    )  # fmt: skip
    found: list[tuple[int, object]] = []
    for i, b in enumerate(_blocks(left, right)):
        found += [(i, d) for d in p.process(b)]
    found += [(10**6, d) for d in p.flush()]
    early = [(i, d) for i, d in found if d.alert.stage == "early"]
    assert [round(d.alert.position.odometer_m) for _, d in early] == [10, 30, 45]
    for i, d in early:
        # Sent in the block holding the first impact + 20 ms (+ the cascade's 45 ms lag).
        assert i * 20 <= d.event.t * 1000 + 20 + 45 + 3 < (i + 1) * 20 + 20
    concl = {d.alert.revises: (i, d) for i, d in found if d.alert.revises is not None}
    assert set(concl) == {d.alert.id for _, d in early}  # exactly one conclusion each
    got = [(concl[d.alert.id][1].alert.stage, concl[d.alert.id][1].alert.kind) for _, d in early]
    assert got == [("final", "break"), ("final", "crack"), ("withdrawn", "break")]
    assert all(concl[d.alert.id][0] > i for i, d in early)  # conclusions come later
    plain = [d for _, d in found if d.alert.stage == "final" and d.alert.revises is None]
    assert plain == []  # the joint raised nothing
    st = p.stats["left"].early
    assert (st["sent"], st["confirmed"], st["reclassified"], st["withdrawn"]) == (3, 1, 1, 1)
    assert st["paired"] == 1 and p.stats["right"].early["paired"] == 1
    out = outcomes([d for _, d in found])
    assert sorted((d.alert.kind, round(d.alert.position.odometer_m)) for d in out) == [
        ("break", 10), ("crack", 30)
    ]  # fmt: skip


# -- a capture through the whole chain ---------------------------------------------------------


def sim_capture(path: Path, seconds: float, left: Scenario, right: Scenario) -> tuple[Path, Path]:
    """A capture at 1 MS/s of two simulated wheels (the left on column 2, the right on 5)
    through the interrogator's forward model, and its calibration: ``path`` and cal.json."""
    n = round(seconds * FS_IN)
    t = np.arange(n) / FS_IN
    acc = np.zeros((n, 6))
    for col, scen in ((2, left), (5, right)):
        r = simulate(scen)
        a = r.acceleration["wheel"]
        acc[:, col] = np.interp(t, r.t - r.t[0], a - a.mean())
    model = InterrogatorModel(seed=3)
    counts = model.synthesizer(seed=4).counts(acc, np.zeros(n))
    cal = model.calibration()
    cal_path = path.parent / "cal.json"
    cal.save(cal_path)
    write_capture(path, counts, cal.layout(), samples_per_frame=1000, t0_ns=1_700_000_000 * 10**9)
    return path, cal_path


def argmax_decisions(det: Detector) -> Detector:
    """The same networks deciding by raw argmax, the early look and the final one: for tests of
    the plumbing, which need events whatever the shipped operating points call on one signal
    (they call about half the breaks: docs/detection/report.md)."""
    import dataclasses

    from railfbg.detect.classes import Decision

    return dataclasses.replace(det, decision=Decision(), early_decision=Decision())


@pytest.fixture(scope="module")
def break_capture(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """1.2 s at 1 MS/s: a 40 mm break on the left rail 4 m in, plain track on the right."""
    d = tmp_path_factory.mktemp("capture")
    sc = dict(speed=10.0, track_length=20.0, start_position=2.0, duration=1.2, output_rate=10_000.0)
    left = Scenario(**sc, items=(TrackItem("break", 6.0, gap=0.04),), seed=1)
    return sim_capture(d / "break.rfbg", 1.2, left, Scenario(**sc, seed=2))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def eager_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped networks deciding by raw argmax (:func:`argmax_decisions`), as a model file:
    the early-alert lifecycle through the whole chain is under test with it."""
    path = tmp_path_factory.mktemp("model") / "eager.npz"
    argmax_decisions(Detector.load()).save(path)
    return path


def test_capture_to_wayside_collector(
    break_capture: tuple[Path, Path], eager_model: Path, tmp_path: Path
) -> None:
    cap, cal = break_capture
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    collector = Collector(
        CollectorConfig(db_path=tmp_path / "wayside.sqlite", link=LinkConfig(listen=[endpoint]))
    )
    try:
        cfg = EdgeConfig(
            fleet="f",
            vehicle="car-1",
            interrogator=InterrogatorSection(source=str(cap), calibration=cal, pace="max"),
            alerts=AlertsSection(
                outbox=tmp_path / "outbox.sqlite", link=LinkConfig(connect=[endpoint])
            ),
            detector=DetectorSection(model=str(eager_model)),
            fixed_speed_mps=10.0,
        )
        lines: list[str] = []

        class Sink:
            def write(self, s: str) -> None:
                lines.append(s)

            def flush(self) -> None:
                pass

        rt = Runtime(cfg, log=JsonLog(Sink()))  # type: ignore[arg-type]
        rep = rt.run(drain_s=10.0)
        assert rep.drained and rep.outbox_depth == 0
        breaks = [d for d in rep.detections if d.alert.kind == "break"]
        assert breaks and all(d.side == "left" for d in breaks)
        # The wheel meets the gap 4 m after the capture's first sample.
        assert min(abs(d.alert.position.odometer_m - 4.0) for d in breaks) < 0.5
        time.sleep(0.3)
        assert set(collector.store.ids()) == {d.alert.id for d in rep.detections}
        # The break went out early and was concluded once; the wayside links the two and its
        # current view holds the conclusion only.
        early = [d for d in breaks if d.alert.stage == "early"]
        assert len(early) == 1
        concl = [d for d in rep.detections if d.alert.revises == early[0].alert.id]
        assert len(concl) == 1 and concl[0].alert.stage == "final"
        assert concl[0].reported_s > early[0].reported_s
        rows = {h.alert.id: h for h in collector.store.history(HistoryFilter())}
        assert rows[early[0].alert.id].revised_by == concl[0].alert.id
        now = collector.store.history(HistoryFilter(current=True))
        assert early[0].alert.id not in {h.alert.id for h in now}
        assert concl[0].alert.id in {h.alert.id for h in now}
        assert rep.engine["samples"] == round(1.2 * FS_IN) and rep.engine["gaps"] == 0
        events = [json.loads(s)["event"] for s in lines]
        assert events[0] == "started" and events[-1] == "stopped" and "detection" in events
    finally:
        collector.close()


def test_replay_reports_what_and_where(break_capture: tuple[Path, Path], eager_model: Path) -> None:
    cap, cal = break_capture
    r = _cli(
        "replay", cap, "--calibration", cal, "--speed-mps", "10", "--json", "--model", eager_model
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["signal_s"] == pytest.approx(1.2, abs=0.01)
    kinds = {(d["side"], d["kind"]) for d in out["detections"]}
    assert ("left", "break") in kinds
    r = _cli("replay", cap.with_suffix(".nope"), "--calibration", cal)
    assert r.returncode == 1 and "no such capture" in r.stderr


def test_run_stops_cleanly_on_sigterm(break_capture: tuple[Path, Path], tmp_path: Path) -> None:
    _, cal = break_capture
    cfg = _toml(
        tmp_path,
        f"""
fleet = "f"
vehicle = "car-1"
[interrogator]
source = "udp://127.0.0.1:0"
calibration = "{cal}"
[speed]
fixed_mps = 10.0
""",
    )
    p = subprocess.Popen(
        [sys.executable, "-m", "railfbg.cli", "run", str(cfg)],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.time() + 60
        first = p.stderr.readline() if p.stderr else ""
        assert '"started"' in first, first
        assert time.time() < deadline
        os.kill(p.pid, signal.SIGTERM)
        rest = p.communicate(timeout=30)[1]
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0
    assert '"stopped"' in rest


def test_demo_runs_end_to_end(tmp_path: Path) -> None:
    r = _cli("demo", "-o", tmp_path, "--length", "300", timeout=400)
    assert r.returncode in (0, 1), r.stderr
    assert "wayside:" in r.stdout and "crack" in r.stdout
    # The car knows its line: the map learned from 3 earlier runs (one per rail each: detect
    # runs one axle box), then this run (the car's pipeline: both axle boxes, one run).
    assert "learning the line from 3 earlier runs" in r.stdout and "table: " in r.stdout
    from railfbg.detect import TrackMap

    tm = TrackMap.load(tmp_path / "trackmap.json")
    assert {s.rail for s in tm.sites} == {"left", "right"} and tm.runs == 2 * 3 + 1
    # The progress line follows the stream's own samples: it ends at the trip's end, not past.
    at = [float(m) for m in re.findall(r"\bat +([0-9.]+) m ", r.stdout)]
    assert at and at == sorted(at) and 250.0 < at[-1] <= 300.0
    # Not a terminal: a line of its own every 10 s, at detections and at the end; no "\r".
    assert "\r" not in r.stdout and len(at) <= 10
    assert (tmp_path / "trip.png").stat().st_size > 10_000
    truth = json.loads((tmp_path / "truth.json").read_text())
    assert len(truth["items"]) == 7
