"""railfbg sweep when passes fail: recorded, not fatal; exit 1; a rerun retries only them; a
worker killed mid-shard costs only its shard."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from railfbg.cli import main
from railfbg.detect.corpus import read_passes
from railfbg.sim.sweep import Sweep, run_sweep, summary

# Pass 1 validates (override keys and values are in range) but its track has no stiffness
# worth the name under it: the static Newton solve diverges and simulate raises RuntimeError.
BAD = '{"track.pad_k0" = 1e-30, "track.ballast_k0" = 1e-30}'
SWEEP = """
passes_per_shard = 3

[base]
track_length = 6.0
start_position = 2.0
duration = 0.03

[grid]
overrides = [{}, BAD, {}, {}]
"""


def _manifest(out: Path) -> dict[str, Any]:
    return dict(json.loads((out / "manifest.json").read_text()))


def test_failed_pass_is_recorded_the_rest_written_and_a_rerun_retries_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "sweep.toml"
    f.write_text(SWEEP.replace("BAD", BAD))
    out = tmp_path / "out"
    assert main(["sweep", str(f), "-o", str(out), "-j", "2"]) == 1
    said = capsys.readouterr().out
    assert "3/4 passes" in said and "1 passes failed in 1 shards" in said
    assert str(out / "manifest.json") in said

    m = _manifest(out)
    assert m["n_failed"] == 1 and m["failed_shards"] == ["shard_00000.npz"]
    entry = m["shards"]["shard_00000.npz"]
    assert entry["done"] and entry["passes"] == [0, 1, 2]
    [fail] = entry["failed"]
    assert fail["pass"] == 1
    assert fail["error"].startswith("RuntimeError: static equilibrium")
    assert "failed" not in m["shards"]["shard_00001.npz"]
    with np.load(out / "shard_00000.npz", allow_pickle=False) as z:
        meta = json.loads(str(z["passes_json"]))
        assert meta[1]["error"] == fail["error"] and "items" not in meta[1]
        assert "p1/t" not in z.files and z["p2/wheel_acceleration"].size == 31
        p0 = z["p0/wheel_acceleration"].copy()
    # The corpus reader skips the failed pass and reads the others in order.
    assert [p.scenario["seed"] for p in read_passes(out)] == [0, 2, 3]

    # A rerun retries the failed pass only: the clean shard is not touched, the good passes of
    # the other are kept from its file; the pass fails again (same value), so exit 1 again.
    stamp = (out / "shard_00001.npz").stat().st_mtime_ns
    assert main(["sweep", str(f), "-o", str(out), "-j", "1"]) == 1
    assert (out / "shard_00001.npz").stat().st_mtime_ns == stamp
    assert _manifest(out)["n_failed"] == 1

    # Fixed in the sweep file: the rerun simulates pass 1, keeps the rest, exits 0.
    f.write_text(SWEEP.replace("BAD", "{}"))
    assert main(["sweep", str(f), "-o", str(out)]) == 0
    assert "4/4 passes" in capsys.readouterr().out
    m = _manifest(out)
    assert m["n_failed"] == 0 and m["failed_shards"] == []
    assert "failed" not in m["shards"]["shard_00000.npz"]
    assert (out / "shard_00001.npz").stat().st_mtime_ns == stamp
    with np.load(out / "shard_00000.npz", allow_pickle=False) as z:
        np.testing.assert_array_equal(z["p0/wheel_acceleration"], p0)
        assert z["p1/wheel_acceleration"].size == 31
    assert [p.scenario["seed"] for p in read_passes(out)] == [0, 1, 2, 3]


def test_every_pass_of_a_shard_failing_still_writes_it(tmp_path: Path) -> None:
    bad = {"track_length": 6.0, "start_position": 2.0, "duration": 0.03,
           "overrides": {"vehicle.k9": 1.0}}  # fmt: skip
    m = run_sweep(Sweep([bad, bad], 2), tmp_path, workers=1)
    assert m["n_failed"] == 2
    errors = [f["error"] for f in m["shards"]["shard_00000.npz"]["failed"]]
    assert errors == ["ValueError: overrides: 'vehicle.k9' is not a field (known: "
                      "['bolster_mass', 'c1', 'c2', 'carbody_mass', 'hertz_constant', 'k1', "
                      "'k2', 'wheel_mass', 'wheel_radius'])"] * 2  # fmt: skip
    assert list(read_passes(tmp_path)) == []


def test_a_killed_worker_costs_only_its_shard_and_a_rerun_runs_it(tmp_path: Path) -> None:
    short = {"track_length": 6.0, "start_position": 2.0, "duration": 0.03}
    # Long enough (a few tenths of a second) to be caught by the marker poll below.
    long = {"track_length": 40.0, "start_position": 2.0, "duration": 6.0, "speed": 5.0}
    sweep = Sweep([long, long, short, short], 1)
    out = tmp_path / "out"
    out.mkdir()
    # A marker left by an earlier run that was killed outright is not taken for this one's.
    (out / "shard_00003.npz.running").write_text("999999")
    box: list[dict[str, Any]] = []
    th = threading.Thread(target=lambda: box.append(run_sweep(sweep, out, workers=2)))
    th.start()
    deadline = time.monotonic() + 60

    def pid_of(k: int) -> str:
        try:
            return (out / f"shard_{k:05d}.npz.running").read_text().strip()
        except OSError:
            return ""

    # Both long shards running, one on each worker: kill the first one's worker. The pool
    # then terminates the other worker (its shard goes to a fresh pool, not reported lost).
    while not (pid_of(0) and pid_of(1)):
        assert time.monotonic() < deadline, "the long shards never started"
        time.sleep(0.002)
    pid = pid_of(0)
    os.kill(int(pid), signal.SIGKILL)
    th.join(120)
    assert not th.is_alive()
    [m] = box
    lost = m["shards"]["shard_00000.npz"]
    assert not lost["done"] and lost["passes"] == [0]
    assert f"pid {pid}" in lost["error"] and "died" in lost["error"]
    assert all(m["shards"][f"shard_{k:05d}.npz"]["done"] for k in (1, 2, 3))
    assert m["n_failed"] == 1 and m["failed_shards"] == ["shard_00000.npz"]
    assert "lost to a dead worker: shard_00000.npz" in summary(m, out)
    assert not list(out.glob("*.running"))
    assert _manifest(out)["failed_shards"] == ["shard_00000.npz"]
    assert [p.scenario["duration"] for p in read_passes(out)] == [6.0, 0.03, 0.03]

    stamp = (out / "shard_00001.npz").stat().st_mtime_ns
    m = run_sweep(sweep, out, workers=1)
    assert m["n_failed"] == 0 and m["shards"]["shard_00000.npz"]["done"]
    assert (out / "shard_00001.npz").stat().st_mtime_ns == stamp
    assert len(list(read_passes(out))) == 4


def test_a_submitter_reports_a_lost_shard_and_old_style_results(tmp_path: Path) -> None:
    # What a remote scheduler (dask_submitter) yields: a lost shard, and (path, n) results of
    # submitters written before failures were recorded.
    from railfbg.sim.sweep import ShardLost, run_shard

    short = {"track_length": 6.0, "start_position": 2.0, "duration": 0.03}
    sweep = Sweep([short, short, short], 1)

    def submit(todo: list[Any]) -> Any:
        path, n, _ = run_shard(*todo[0])
        yield path, n
        yield ShardLost(todo[1][1], "KilledWorker: worker tcp://10.0.0.7 died")
        yield run_shard(*todo[2])

    m = run_sweep(sweep, tmp_path, submit=submit)
    assert [m["shards"][f"shard_{k:05d}.npz"]["done"] for k in range(3)] == [True, False, True]
    assert m["shards"]["shard_00001.npz"]["error"].startswith("KilledWorker")
    assert m["n_failed"] == 1
    assert "1 passes failed in 1 shards" in summary(m, tmp_path)


def test_a_pass_that_diverges_to_nan_is_a_failure_not_a_record_of_nans(tmp_path: Path) -> None:
    # A spring nest of 1e300 N/m validates (overrides only need to be finite and >= 0) but
    # the integration overflows; NaN passes every convergence test, so simulate checks.
    from railfbg.sim import Scenario, simulate

    scen = {"track_length": 6.0, "start_position": 2.0, "duration": 0.03,
            "overrides": {"vehicle.k1": 1e300}}  # fmt: skip
    with pytest.raises(RuntimeError, match=r"not finite from step \d+ \(t = "):
        simulate(Scenario.from_dict(scen))
    m = run_sweep(Sweep([scen], 1), tmp_path, workers=1)
    [fail] = m["shards"]["shard_00000.npz"]["failed"]
    assert fail["error"].startswith("RuntimeError: simulate: the solution is not finite")
