"""railfbg sweep --scheduler: the same sweep on a real Dask cluster (a scheduler and two
worker processes on loopback) gives the local sweep's passes bit for bit, records a failing
pass the same way, resumes, and names an unreachable scheduler."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from railfbg.cli import main

distributed = pytest.importorskip("distributed")

SWEEP = """
passes_per_shard = 2

[base]
track_length = 6.0
start_position = 2.0
duration = 0.03

[grid]
speed = [10.0, 20.0, 30.0]
overrides = [{}, {"track.pad_k0" = 1e-30, "track.ballast_k0" = 1e-30}]
"""


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
        scheduler_port=0, dashboard_address=None,
    ) as cluster:  # fmt: skip
        yield str(cluster.scheduler_address)


def _arrays(out: Path) -> dict[str, np.ndarray]:
    found: dict[str, np.ndarray] = {}
    for shard in sorted(out.glob("shard_*.npz")):
        with np.load(shard, allow_pickle=False) as z:
            found.update({f"{shard.name}/{k}": z[k] for k in z.files})
    return found


def test_dask_sweep_matches_the_local_one_and_records_failures(
    tmp_path: Path, scheduler: str, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "sweep.toml"
    f.write_text(SWEEP)
    local, remote = tmp_path / "local", tmp_path / "remote"
    # Three of the six passes sit on a track without stiffness: their static solve diverges.
    assert main(["sweep", str(f), "-o", str(local), "-j", "2"]) == 1
    assert main(["sweep", str(f), "-o", str(remote), "--scheduler", scheduler]) == 1
    said = capsys.readouterr().out
    assert "3/6 passes" in said and "3 passes failed" in said
    a, b = _arrays(local), _arrays(remote)
    assert a.keys() == b.keys() and len(a) > 0
    for key in a:
        if key.endswith("passes_json"):
            # The same scenarios, results and errors; only the wall-clock timing differs.
            ja, jb = json.loads(str(a[key])), json.loads(str(b[key]))
            for entry in ja + jb:
                entry.get("info", {}).pop("integrate_seconds", None)
            assert ja == jb
        else:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    m = json.loads((remote / "manifest.json").read_text())
    assert m["n_failed"] == 3
    failed = sorted(p["pass"] for s in m["shards"].values() for p in s.get("failed", []))
    assert failed == [1, 3, 5]

    # Resuming on the cluster: the good passes are kept, only the failures are tried again.
    stamp = {p.name: p.stat().st_mtime_ns for p in remote.glob("shard_*.npz")}
    assert main(["sweep", str(f), "-o", str(remote), "--scheduler", scheduler]) == 1
    assert "3/6 passes" in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in remote.glob("shard_*.npz")}.keys() == stamp.keys()
    np.testing.assert_array_equal(
        _arrays(remote)["shard_00000.npz/p0/t"], b["shard_00000.npz/p0/t"]
    )


def test_unreachable_scheduler_is_named() -> None:
    from railfbg.sim.sweep import dask_submitter

    address = "tcp://127.0.0.1:9"  # the discard port: nothing listens
    with pytest.raises(RuntimeError, match="cannot reach the Dask scheduler") as err:
        dask_submitter(address, connect_timeout=1.0)
    assert address in str(err.value)


def test_malformed_scheduler_address_fails_through_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "sweep.toml"
    f.write_text(SWEEP)
    assert main(["sweep", str(f), "-o", str(tmp_path / "o"), "--scheduler", "nonsense://x"]) == 1
    err = capsys.readouterr().err
    assert "nonsense://x" in err and "scheduler" in err
    assert not (tmp_path / "o").exists()
