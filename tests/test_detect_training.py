"""Threshold calibration, baselines, event matching, and train -> evaluate through the CLI on a
small real simulated corpus."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import pywt

from railfbg.detect import baselines, evaluate
from railfbg.detect.config import FeatureConfig, ThresholdBands
from railfbg.detect.corpus import Pass, passes, read_passes
from railfbg.detect.detector import Detector
from railfbg.detect.events import Event
from railfbg.detect.rbf import ModelFileError
from railfbg.detect.thresholds import calibrate
from railfbg.sim.sweep import Sweep, run_sweep

G = 9.80665


def _noise_pass(speed: float, sigma: float, seed: int, items: list | None = None) -> Pass:
    rng = np.random.default_rng(seed)
    n = 4000
    return Pass(
        rng.normal(0.0, sigma, n),
        np.arange(n) * speed / 1000.0,
        1000.0,
        items or [],
        {"speed": speed},
    )


def test_calibrated_thresholds_are_k_times_the_mad_of_the_swt_details() -> None:
    fc = FeatureConfig(input_scale=1.0 / G)
    ps = [_noise_pass(v, 0.5 * v, s) for s, v in enumerate((5.0, 6.0, 7.0, 25.0, 26.0, 27.0))]
    ps.append(_noise_pass(6.0, 100.0, 99, [{"kind": "break", "start": 1, "end": 1.1}]))  # skipped
    bands, report = calibrate(ps, fc, edges=(0.0, 10.0, 30.0))
    k = math.sqrt(2 * math.log(1000.0))
    assert report["passes_per_band"] == [3, 3]
    for band, group in ((0, ps[0:3]), (1, ps[3:6])):
        ref = []
        for p in group:
            swt = pywt.swt(p.accel[:4000] / G, "db3", level=4, norm=False, trim_approx=True)
            ref.append([np.median(np.abs(swt[-1 - j][200:-200])) / 0.6745 for j in range(4)])
        np.testing.assert_allclose(bands.thresholds[band], k * np.median(ref, axis=0), rtol=0.03)
    assert bands.thresholds[1][0] > 3 * bands.thresholds[0][0]  # noise grew with speed


def test_bands_lookup_and_fallback() -> None:
    b = ThresholdBands((0.0, 10.0, 20.0), ((1, 1, 1, 1), (2, 2, 2, 2)), (9, 9, 9, 9))
    t = b.lookup(np.array([3.0, 10.0, 19.9, 35.0, np.nan]), 5)
    np.testing.assert_array_equal(t[:, 0], [1, 2, 2, 2, 9])
    np.testing.assert_array_equal(b.lookup(None, 2)[:, 0], [9, 9])
    with pytest.raises(ValueError, match="increasing"):
        ThresholdBands((0.0, 0.0), ((1, 1, 1, 1),), (1, 1, 1, 1))
    with pytest.raises(ValueError, match="bad threshold row"):
        ThresholdBands((0.0, 1.0), ((1, -1, 1, 1),), (1, 1, 1, 1))


def test_fixed_threshold_baseline_levels() -> None:
    scorer = baselines.FixedThreshold(crack_g=2.0, break_g=10.0)
    rows = np.zeros((4, 5))
    rows[:, 0] = [0.5, -2.5, 11.0, 9.9]
    np.testing.assert_array_equal(scorer.predict(rows), [0.0, 0.7, 1.0, 0.7])
    only = baselines.ThresholdsOnly()
    r = np.array([[0, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0, 1, 1, 1, 1.0]])
    np.testing.assert_array_equal(only.predict(r), [0.0, 0.7, 1.0])


def test_judge_matches_events_to_items() -> None:
    p = Pass(
        np.zeros(2000),
        np.linspace(0.0, 40.0, 2000),
        1000.0,
        [
            {"kind": "break", "start": 10.0, "end": 10.05, "params": {"gap": 0.05}},
            {"kind": "frog", "start": 30.0, "end": 30.45, "params": {}},
        ],
        {"speed": 20.0},
    )
    events = [
        Event(t=0.5, position_m=10.4, kind="break", score=0.9),  # the break, 0.4 m off
        Event(t=0.6, position_m=11.0, kind="crack", score=0.5),  # same break, weaker
        Event(t=1.5, position_m=30.2, kind="crack", score=0.6),  # on the frog
        Event(t=1.0, position_m=20.0, kind="crack", score=0.6),  # plain track
    ]
    o = evaluate.judge(p, events, 0, 10.0, 3.0, [0.6, 0.7, 1.6, 1.1])
    assert (o.truth, o.predicted, o.item_kind) == ("break", "break", "break")
    assert math.isclose(o.loc_error_m, 0.4)
    assert o.feature_kind == "frog" and o.feature_alarm
    assert o.plain_alarms == 1
    assert math.isclose(o.plain_m, 40.0 - (6.05 + 6.45))
    t_meet = 10.0 / 40.0 * 1999 / 1000.0
    assert math.isclose(o.latency_s, 0.6 - t_meet, rel_tol=1e-6)
    s = evaluate.summarise([o])
    assert s.recall["break"] == 1.0 and s.feature_alarms_per_1000 == 1000.0


def test_corpus_passes_are_reproducible_and_split() -> None:
    a, b = passes(20, 3, physics="presets"), passes(20, 3, physics="presets")
    assert a == b
    test = passes(20, 3, split="test", physics="presets")
    assert all(p["speed"] % 5 == 0 for p in a)
    assert all(p["speed"] % 5 != 0 for p in test)
    with pytest.raises(ValueError, match="split"):
        passes(1, 0, split="validation")
    with pytest.raises(ValueError, match="physics"):
        passes(1, 0, physics="lucky")


def test_randomised_corpus_spans_the_physics_and_simulates() -> None:
    from railfbg.sim import simulate
    from railfbg.sim.params import RAIL_SECTIONS, jenkins_hertz_constant
    from railfbg.sim.scenario import Scenario

    ps = passes(400, 5)
    assert ps == passes(400, 5) and ps != passes(400, 5, split="test")
    tags = [p["tags"] for p in ps]
    assert {t["rail"] for t in tags} == set(RAIL_SECTIONS)
    assert {t["bogie"] for t in tags} == {"three_piece", "heavy_haul", "primary"}
    stiff = np.array([t["stiffness"] for t in tags])
    assert stiff.min() < 0.6 and stiff.max() > 1.7  # x0.4..x2.5 per support, geometric mean
    speeds = np.array([p["speed"] for p in ps])
    assert speeds.min() < 6 and speeds.max() > 42
    for p in ps:  # the Hertz constant follows the wheel radius drawn
        o = p["overrides"]
        assert o["vehicle.hertz_constant"] == jenkins_hertz_constant(o["vehicle.wheel_radius"])
    kinds = [it["kind"] for p in ps for it in p["items"]]
    assert "wheel_flat" in kinds
    breaks = [it for p in ps for it in p["items"] if it["kind"] == "break"]
    assert any(b.get("held") for b in breaks) and any(not b.get("held") for b in breaks)
    assert all(b["gap"] >= 0.03 for b in breaks if b.get("held"))
    # Every kind of pass is a valid scenario; a held break and a flat simulate.
    for p in ps:
        Scenario.from_dict(p)
    flat = next(p for p in ps if p["items"] and p["items"][0]["kind"] == "wheel_flat")
    r = simulate(Scenario.from_dict({**flat, "duration": 0.3}))
    assert np.all(np.isfinite(r.acceleration["wheel"]))


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    """Twelve short real passes: cracks, breaks, joints, a frog and plain track."""
    out = tmp_path_factory.mktemp("corpus")
    scen = []
    kinds = ["crack", "break", "bolted_joint", None, "squat", "break", "frog", "crack"] * 2
    for i, kind in enumerate(kinds[:12]):
        v = (10.0, 20.0)[i % 2]
        items = [{"kind": kind, "position": 2.0 + 0.5 * v}] if kind else []
        if kind == "break":
            items[0]["gap"] = 0.04
        scen.append(
            {
                "speed": v,
                "track_length": 4.0 + v,
                "start_position": 2.0,
                "duration": 1.0,
                "seed": i,
                "items": items,
                "irregularity": {"psd": "fra", "track_class": 5},
            }
        )
    run_sweep(Sweep(scen, 6), out, workers=1)
    return out


def _cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "railfbg.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_train_evaluate_and_inspect_through_the_cli(corpus: Path, tmp_path: Path) -> None:
    assert len(list(read_passes(corpus))) == 12
    model = tmp_path / "m.npz"
    # A dozen passes cannot measure a false-alarm budget: uncalibrated argmax here (the
    # calibration and operating points are tested in test_detect_calibrate.py).
    r = _cli(
        "train", corpus, "-o", model, "--hidden", "9", "--calibration-share", "0",
        "--descent-epochs", "3",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    det = Detector.load(model)
    assert det.meta["passes"] == 12 and det.meta["rows_break"] > 0
    assert det.meta["config"]["descent"]["epochs"] == 3
    assert det.network.meta["descent"]["epochs"] == 3  # type: ignore[union-attr]
    info = json.loads(_cli("model-info", model).stdout)
    assert info["format"] == "railfbg.detector" and info["features"]["kind"] == "event"
    assert info["training"]["environment"]["packages"]["numpy"] == np.__version__
    th = tmp_path / "t.json"
    r = _cli("calibrate-thresholds", corpus, "-o", th, "--snr", "30", "--edges", "0,15,150")
    assert r.returncode == 0, r.stderr
    bands = ThresholdBands.from_dict(json.loads(th.read_text())["bands"])
    assert len(bands.thresholds) == 2
    rep = tmp_path / "report"
    r = _cli(
        "evaluate", "--test", corpus, "--train", corpus, "--model", model, "-o", rep, "--snr", "30"
    )
    assert r.returncode == 0, r.stderr
    md = (rep / "report.md").read_text()
    assert "| m | 30 |" in md and "fixed acceleration threshold" in md
    assert (rep / "recall_snr.png").stat().st_size > 1000
    # On its own training passes at a high SNR the model finds the breaks.
    outs = evaluate.run(det, list(read_passes(corpus)), (1000.0,))
    assert evaluate.summarise(outs).detected["break"] >= 0.75


def test_cli_errors_name_what_is_wrong(tmp_path: Path) -> None:
    r = _cli("train", tmp_path / "nowhere", "-o", tmp_path / "m.npz")
    assert r.returncode == 1 and "manifest.json" in r.stderr
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    r = _cli("model-info", bad)
    assert r.returncode == 1 and "bad.npz" in r.stderr
    r = _cli("evaluate", "--test", tmp_path, "--train", tmp_path, "-o", tmp_path, "--snr", "x")
    assert r.returncode == 2 and "--snr" in r.stderr
    r = _cli("train", tmp_path, "-o", tmp_path / "m.npz", "--descent-epochs", "-1")
    assert r.returncode == 2 and "--descent-epochs" in r.stderr


def test_training_is_reproducible_from_the_seed(corpus: Path) -> None:
    from railfbg.detect.training import TrainConfig, train

    ps = list(read_passes(corpus))
    a = train(ps, TrainConfig(n_hidden=9, seed=4))
    b = train(ps, TrainConfig(n_hidden=9, seed=4))
    for name, arr in a.network.arrays().items():  # type: ignore[attr-defined]
        np.testing.assert_array_equal(arr, b.network.arrays()[name])  # type: ignore[attr-defined]
    assert a.meta["corpus_sha256"] == b.meta["corpus_sha256"]


def test_table_rows_called_a_defect_are_the_detectors_events(corpus: Path) -> None:
    """Classifying a candidate table's rows gives exactly the events Detector.detect gives on
    the same noisy signal: positions, kinds and scores (what held-out evaluation relies on)."""
    from railfbg.detect import heldout, table
    from railfbg.detect.classes import CLASSES
    from railfbg.detect.dataset import SensorNoise
    from railfbg.detect.training import TrainConfig, train_table

    ps = list(read_passes(corpus))
    variants = [table.Variant(30.0), table.Variant(10.0, SensorNoise(1.1, "pink", 2.0, 8.0))]
    cfg = TrainConfig(n_hidden=9, members=2, member_rows=400, calibration_share=0.0)
    tab = table.build(ps, cfg.features, variants, seed=4, workers=2)
    assert tab.x.shape == (tab.label.size, cfg.features.n_features)
    assert {r["variant"] for r in tab.runs} == {0, 1} and len(tab.runs) == 2 * len(ps)
    det = train_table(tab, cfg)
    kind, score = heldout.final_calls(det, tab)  # with the wheel-flat set-aside
    compared = 0
    for r, run in enumerate(tab.runs):
        p = ps[run["pass"]]
        rng = table.variant_rng(4, run["pass"], run["variant"])
        _, noisy = table.run_candidates(p, cfg.features, variants[run["variant"]], rng)
        events = [e for e in det.detect(noisy, p.fs, position=p.x) if e.kind != "none"]
        rows = np.flatnonzero((tab.run == r) & (kind > 0))
        assert [e.kind for e in events] == [CLASSES[k] for k in kind[rows]]
        np.testing.assert_allclose([e.position_m for e in events], tab.position[rows], atol=1e-9)
        np.testing.assert_allclose([e.score for e in events], score[rows], rtol=1e-12)
        compared += len(events)
    assert compared > 0
    # The table judges like the streamed evaluation on these runs.
    outs = heldout.outcomes(det, tab)
    assert len(outs) == len(tab.runs) and {o.variant for o in outs} == {"white", "sensor"}
    # With passes held back: calibrated, a default point within the budget, and a vigilant
    # point (plain-track budget alone) never above it, both in the manifest.
    cal = train_table(tab, dataclasses.replace(cfg, calibration_share=0.3, n_hidden=3, members=1))
    d = cal.decision
    assert d.calibration is not None and d.vigilant is not None
    assert d.vigilant.break_min <= d.point.break_min
    reached = cal.meta["calibration"]["final"]
    assert reached["break_per_1000_features"] <= cfg.budget.break_per_1000_features
    assert reached["vigilant"]["budget"]["break_per_1000_features"] == 1000.0
    # The vigilant point is chosen on the runs of the sensor without spikes (variant 0) alone:
    # the same point as choosing on a table of those runs, and another than on every run.
    from railfbg.detect.calibrate import VIGILANT_BUDGET, choose_point, plain_rate, zones
    from railfbg.detect.classes import OperatingPoint
    from railfbg.detect.training import calibration_passes

    assert reached["vigilant"]["sensors"] == "without spikes"
    share, seed = 0.3, cfg.seed
    held = calibration_passes(np.array([r["pass"] for r in tab.runs]), share, seed)
    held_tab = tab.select_mask(held)
    probs = d.calibration.probabilities(cal.network.predict(held_tab.x))
    quiet = np.array([r["variant"] == 0 for r in held_tab.runs])
    q = held_tab.select_mask(quiet)
    chosen, _ = choose_point(probs[quiet[held_tab.run]], zones(q), VIGILANT_BUDGET)

    def never_stricter(p: OperatingPoint) -> OperatingPoint:
        return OperatingPoint(
            min(p.break_min, d.point.break_min), min(p.crack_min, d.point.crack_min)
        )

    want = never_stricter(chosen)
    assert d.vigilant == want
    loud = held_tab.select_mask(~quiet)
    spiky = plain_rate(probs[~quiet[held_tab.run]], zones(loud), want)
    assert reached["vigilant"]["spiky_plain_per_100km"] == round(spiky, 2)
    every = train_table(
        tab,
        dataclasses.replace(
            cfg, calibration_share=0.3, n_hidden=3, members=1, vigilant_spike_free=False
        ),
    )
    assert every.meta["calibration"]["final"]["vigilant"]["sensors"] == "all"
    on_all = choose_point(probs, zones(held_tab), VIGILANT_BUDGET)[0]
    assert every.decision.vigilant == never_stricter(on_all)
    assert on_all != chosen  # the spiky runs move it on this table


def test_a_committee_round_trips_and_votes(tmp_path: Path) -> None:
    from railfbg.detect.rbf import Committee

    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, 4))
    y = np.eye(3)[(x[:, 0] > 0).astype(int) + (x[:, 1] > 1).astype(int)]
    c = Committee.fit(x, y, members=3, seed=2, n_hidden=12, balance=True)
    np.testing.assert_allclose(c.predict(x), np.mean([m.predict(x) for m in c.members], axis=0))
    det = Detector(c, FeatureConfig(kind="paper", levels=3))
    det.save(tmp_path / "c.npz")
    back = Detector.load(tmp_path / "c.npz")
    assert isinstance(back.network, Committee) and len(back.network.members) == 3
    np.testing.assert_array_equal(back.network.predict(x), c.predict(x))
    # A member missing from the file is named.
    z = dict(np.load(tmp_path / "c.npz", allow_pickle=False))
    del z["m2/centres"]
    np.savez(tmp_path / "bad.npz", **z)
    with pytest.raises(ModelFileError, match="member 2"):
        Detector.load(tmp_path / "bad.npz")


def test_a_cached_table_is_reused_only_for_its_own_corpus(corpus: Path, tmp_path: Path) -> None:
    import shutil

    from railfbg.detect import table
    from railfbg.detect.training import TrainConfig

    fc = TrainConfig().features
    variants = [table.Variant(30.0)]
    cache = tmp_path / "t.npz"
    first = table.from_corpus(corpus, fc, variants, cache=cache, seed=1, workers=1)
    t = table.Table.load(cache)
    t.meta["marker"] = "cached"
    t.save(cache)
    assert table.from_corpus(corpus, fc, variants, cache=cache, seed=1).meta.get("marker")
    # Another corpus (here: the same shards, fewer passes) rebuilds it.
    other = tmp_path / "other"
    shutil.copytree(corpus, other)
    m = json.loads((other / "manifest.json").read_text())
    m["n_passes"] = 6
    (other / "manifest.json").write_text(json.dumps(m))
    again = table.from_corpus(other, fc, variants, cache=cache, seed=1, workers=1)
    assert "marker" not in again.meta and len(again.runs) == 6 < len(first.runs)


def test_evaluate_heldout_writes_the_report_on_held_out_physics(tmp_path: Path) -> None:
    """A tiny randomised corpus through railfbg evaluate-heldout: every fold trains without its
    region and is judged inside it; the report has the goals, the folds and the plots."""
    from railfbg.detect import heldout, table

    def corpus(n: int, seed: int, split: str) -> Path:
        scen = [{**p, "duration": 0.8} for p in passes(n, seed, split=split)]
        for p in scen:  # every item inside the shorter pass
            p["items"] = [it for it in p["items"] if it["kind"] != "wheel_flat"]
            for it in p["items"]:
                it["position"] = 2.0 + 0.4 * p["speed"]
        d = tmp_path / split
        run_sweep(Sweep(scen, 8), d, workers=1)
        return d

    train, test = corpus(40, 21, "train"), corpus(16, 22, "test")
    out = tmp_path / "report"
    r = _cli(
        "evaluate-heldout", "--train", train, "--test", test, "-o", out, "--tables",
        tmp_path / "tables", "--hidden", "6", "--members", "2", "--p-nearest", "2",
        "--snr", "30", "-j", "1",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    md = (out / "report.md").read_text()
    assert "## Goals, on physics held out from training" in md and "## Held-out folds" in md
    assert (out / "recall_snr.png").stat().st_size > 1000
    assert (out / "reliability.png").stat().st_size > 1000
    # A fold's training table holds none of its region, its test table nothing else.
    tr = table.Table.load(tmp_path / "tables" / "train.npz")
    te = table.Table.load(tmp_path / "tables" / "test.npz")
    for fold in heldout.FOLDS:
        a, b = heldout.fold_tables(tr, te, fold)
        assert not any(fold.holds(run["tags"]) for run in a.runs)
        assert all(fold.holds(run["tags"]) for run in b.runs)
        assert len(a.runs) + sum(fold.holds(run["tags"]) for run in tr.runs) == len(tr.runs)
