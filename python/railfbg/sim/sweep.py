"""Sweeps: many labelled passes over a parameter grid or random draws, sharded and resumable.

A sweep file (TOML or JSON)::

    passes_per_shard = 50

    [base]                     # a scenario (see railfbg.sim.scenario)
    track_length = 30.0
    start_position = 2.0
    duration = 1.0
    items = [{kind = "squat", position = 15.0}]

    [grid]                     # cartesian product; keys are scenario fields or items.<i>.<field>
    speed = [10.0, 20.0, 30.0]
    preset = ["freight_loaded", "freight_empty"]

    [random]                   # n draws; [lo, hi] = uniform, {choices = [...]} = pick one
    n = 100
    seed = 1
    "items.0.depth" = [0.2e-3, 2.0e-3]

Passes are numbered in a fixed order (grid first, then each random draw for every grid point),
and pass i gets ``seed = base.seed + i`` unless the sweep sets the seed. Each shard is one
``shard_NNNNN.npz`` (arrays ``p<j>/<name>`` for each pass j of the shard, plus the scenarios as
JSON; an uncompressed npz, which ``np.load`` reads like the deflated ones of earlier runs),
written atomically; ``manifest.json`` lists the finished shards, so a rerun skips them.

A pass that raises does not stop the sweep: its shard is written with the other passes (the
failed one has no arrays, and ``{"scenario", "error"}`` in ``passes_json``), the manifest lists
it under the shard's ``failed`` and counts it in ``n_failed``, and a rerun simulates only the
failed passes again. A shard whose worker process died is ``done: false`` with an ``error``;
a rerun runs it again (see :mod:`railfbg.sim.sweep_pool`). One shard's work is
:mod:`railfbg.sim.shard`.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from railfbg.progress import bar
from railfbg.sim.scenario import Scenario
from railfbg.sim.shard import (
    MANIFEST_VERSION,
    Failure,
    ShardDone,
    ShardLost,
    ShardTask,
    describe_error,
    run_shard,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# Seconds between manifest writes while a sweep runs (it is always written at the end).
MANIFEST_WRITE_INTERVAL = 1.0


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep: the scenario dicts of every pass, in order."""

    passes: list[dict[str, Any]]
    passes_per_shard: int

    @property
    def n_shards(self) -> int:
        return math.ceil(len(self.passes) / self.passes_per_shard)

    def shard(self, k: int) -> list[dict[str, Any]]:
        return self.passes[k * self.passes_per_shard : (k + 1) * self.passes_per_shard]

    @classmethod
    def load(cls, path: str | Path) -> Sweep:
        p = Path(path)
        text = p.read_text()
        data = json.loads(text) if p.suffix.lower() == ".json" else tomllib.loads(text)
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Sweep:
        unknown = sorted(set(data) - {"base", "grid", "random", "passes_per_shard"})
        if unknown:
            raise ValueError(f"sweep: unknown field(s) {unknown}")
        base = dict(data.get("base", {}))
        per_shard = data.get("passes_per_shard", 50)
        if not isinstance(per_shard, int) or per_shard < 1:
            raise ValueError(f"passes_per_shard must be an integer >= 1, got {per_shard!r}")
        grid = dict(data.get("grid", {}))
        for key, values in grid.items():
            if not isinstance(values, list) or not values:
                raise ValueError(f"grid.{key} must be a non-empty list, got {values!r}")
        rnd = dict(data.get("random", {}))
        n_draws = rnd.pop("n", 1 if not rnd else None)
        if n_draws is None or not isinstance(n_draws, int) or n_draws < 1:
            raise ValueError(f"random.n must be an integer >= 1, got {n_draws!r}")
        rng = np.random.default_rng(rnd.pop("seed", 0))
        keys = list(grid)
        passes = []
        for combo in itertools.product(*(grid[k] for k in keys)):
            for _ in range(n_draws):
                scen = json.loads(json.dumps(base))
                for key, value in zip(keys, combo, strict=True):
                    _set(scen, key, value)
                for key, spec in rnd.items():
                    _set(scen, key, _draw(key, spec, rng))
                passes.append(scen)
        base_seed = int(base.get("seed", 0))
        for i, scen in enumerate(passes):
            if "seed" not in grid and "seed" not in rnd:
                scen["seed"] = base_seed + i
            try:
                Scenario.from_dict(scen)
            except ValueError as exc:
                raise ValueError(f"pass {i}: {exc}") from None
        return cls(passes, per_shard)


def _draw(key: str, spec: Any, rng: np.random.Generator) -> Any:
    if isinstance(spec, list) and len(spec) == 2 and all(isinstance(v, (int, float)) for v in spec):
        return float(rng.uniform(spec[0], spec[1]))
    if isinstance(spec, dict) and isinstance(spec.get("choices"), list) and spec["choices"]:
        return spec["choices"][int(rng.integers(len(spec["choices"])))]
    raise ValueError(f"random.{key} must be [lo, hi] or {{choices = [...]}}, got {spec!r}")


def _set(scen: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    target: Any = scen
    for i, part in enumerate(parts[:-1]):
        nxt = parts[i + 1]
        if part.isdigit():
            target = target[int(part)]
        else:
            target = target.setdefault(part, [] if nxt.isdigit() else {})
    last = parts[-1]
    if last.isdigit():
        target[int(last)] = value
    else:
        target[last] = value


Submitter = Callable[[list[ShardTask]], Iterator[ShardDone | tuple[str, int] | ShardLost]]
"""Runs shard tasks somewhere and yields each as it ends: a finished shard (a 2-tuple (path, n)
is read as no failures) or a :class:`ShardLost`."""


def _shard_index(name: str) -> int:
    return int(name[6:11])


def _count_failed(manifest: dict[str, Any]) -> tuple[int, list[str]]:
    n, names = 0, []
    for name, e in manifest["shards"].items():
        if e.get("failed") or e.get("error"):
            names.append(name)
            n += len(e["failed"]) if e.get("done") else len(e.get("passes", []))
    return n, sorted(names)


def run_sweep(
    sweep: Sweep,
    out_dir: str | Path,
    workers: int | None = None,
    submit: Submitter | None = None,
) -> dict[str, Any]:
    """Run every unfinished shard (all local cores by default); returns the manifest.

    Finished shards are skipped; a shard with failed passes is run again for those passes only
    (the good ones are kept from its file); a shard lost to a dead worker is run again whole.
    The manifest records per shard ``passes`` (its pass indices), ``failed`` (``[{"pass": i,
    "error": "Type: message"}]``) or, for a lost shard, ``done: false`` and ``error``; at the
    top ``n_failed`` (failed passes, a lost shard's passes included) and ``failed_shards``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    manifest: dict[str, Any] = {"format_version": MANIFEST_VERSION, "shards": {}}
    if manifest_path.exists():
        manifest = json.loads(manifest_path.read_text())
    manifest["n_passes"] = len(sweep.passes)
    manifest["passes_per_shard"] = sweep.passes_per_shard
    todo: list[ShardTask] = []
    for k in range(sweep.n_shards):
        name = f"shard_{k:05d}.npz"
        entry = manifest["shards"].get(name)
        passes = sweep.shard(k)
        if entry and entry.get("done") and (out / name).exists():
            failed = entry.get("failed") or []
            if not failed:
                continue
            first = k * sweep.passes_per_shard
            only = [int(f["pass"]) - first for f in failed]
            todo.append(
                (passes, str(out / name), only if all(0 <= j < len(passes) for j in only) else None)
            )
        else:
            todo.append((passes, str(out / name), None))
    total = sum(len(p) if only is None else len(only) for p, _, only in todo)
    retried = {path: only for _, path, only in todo}
    done = 0
    t0 = time.perf_counter()
    show = bar(total, "passes")
    last_write = -math.inf
    unwritten = False

    def write_manifest() -> None:
        nonlocal last_write, unwritten
        manifest["n_failed"], manifest["failed_shards"] = _count_failed(manifest)
        tmp = manifest_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(manifest, indent=1))
        os.replace(tmp, manifest_path)
        last_write = time.perf_counter()
        unwritten = False

    def record(item: ShardDone | tuple[str, int]) -> None:
        nonlocal done, unwritten
        path, n = item[0], item[1]
        failed: list[Failure] = list(item[2]) if len(item) > 2 else []
        only = retried.get(path)
        done += n if only is None else len(only)
        name = Path(path).name
        first = _shard_index(name) * sweep.passes_per_shard
        entry: dict[str, Any] = {"done": True, "passes": [first + j for j in range(n)]}
        if failed:
            entry["failed"] = [{"pass": first + j, "error": err} for j, err in failed]
        manifest["shards"][name] = entry
        unwritten = True
        # At most once a second (a manifest of thousands of shards takes 0.1-0.2 s to write,
        # which once per shard would keep the parent busy beside the workers); a shard done
        # but not yet in the manifest is only simulated again by a rerun.
        if time.perf_counter() - last_write >= MANIFEST_WRITE_INTERVAL:
            write_manifest()
        show(done)

    def lost(exc: ShardLost) -> None:
        nonlocal unwritten
        name = Path(exc.path).name
        k = _shard_index(name)
        n = len(sweep.shard(k))
        first = k * sweep.passes_per_shard
        old = manifest["shards"].get(name)
        if old and old.get("done") and (out / name).exists():
            # A retry of some passes died: the file still holds the earlier good passes.
            old = dict(old, failed=[
                {"pass": int(f["pass"]), "error": f"ShardLost: {exc.reason}"}
                for f in old.get("failed", [])
            ])  # fmt: skip
            manifest["shards"][name] = old
        else:
            manifest["shards"][name] = {
                "done": False,
                "passes": [first + j for j in range(n)],
                "error": exc.reason,
            }
        unwritten = True

    try:
        if submit is not None:
            results: Iterator[ShardDone | tuple[str, int] | ShardLost] = submit(todo)
        elif (workers or os.cpu_count() or 1) == 1 or len(todo) <= 1:
            results = (run_shard(*task) for task in todo)
        else:
            from railfbg.sim.sweep_pool import run_pool

            _warm_before_fork()
            results = run_pool(todo, workers or os.cpu_count() or 1)
        for item in results:
            if isinstance(item, ShardLost):
                lost(item)
            else:
                record(item)
    finally:
        if unwritten or not manifest_path.exists():
            write_manifest()
    manifest["seconds"] = time.perf_counter() - t0
    return manifest


def _warm_before_fork() -> None:
    """Where workers are forked, import the solver and load its compiled code here, once: each
    worker inherits it instead of paying ~1 s of imports and numba cache loading itself."""
    import multiprocessing

    if multiprocessing.get_start_method(allow_none=False) != "fork":
        return
    from railfbg.sim.solver import simulate

    simulate(Scenario(track_length=8.0, start_position=2.0, duration=0.005))


def summary(manifest: dict[str, Any], out_dir: str | Path) -> str:
    """One or two lines for the end of a sweep: passes done, and the failures if any."""
    shards = manifest["shards"]
    n_ok = sum(
        len(e["passes"]) - len(e.get("failed", [])) for e in shards.values() if e.get("done")
    )
    n_failed, names = _count_failed(manifest)
    text = (
        f"{out_dir}: {n_ok}/{manifest['n_passes']} passes in {len(shards)} shards "
        f"({manifest.get('seconds', 0.0):.1f} s this run)"
    )
    if n_failed:
        lost = [n for n in names if not shards[n].get("done")]
        text += (
            f"\n{n_failed} passes failed in {len(names)} shards"
            + (f" ({len(lost)} lost to a dead worker: {', '.join(lost[:5])})" if lost else "")
            + f"; the errors are listed in {Path(out_dir) / 'manifest.json'} "
            f"(shards.<name>.failed / .error); run the sweep again to retry them"
        )
        shown = 0
        for name in names:
            e = shards[name]
            errs = [(f"pass {f['pass']}", f["error"]) for f in e.get("failed", [])]
            if not e.get("done"):
                errs = [("all passes", str(e.get("error")))]
            for what, err in errs[: 3 - shown]:
                text += f"\n  {name} {what}: {err}"
                shown += 1
            if shown >= 3:
                break
    return text


def dask_submitter(address: str, connect_timeout: float = 10.0) -> Submitter:
    """Run shards on a Dask cluster (optional extra ``dask``: the ``distributed`` package);
    files land where the workers write them, so the output directory must be shared.

    The scheduler is reached once here, within ``connect_timeout`` seconds, so a wrong address
    fails before any work is planned (RuntimeError naming it)."""
    try:
        from dask.distributed import Client
        from dask.distributed import as_completed as dask_completed
    except ImportError as exc:
        raise RuntimeError(
            "--scheduler needs the optional 'distributed' package "
            "(pip install 'railfbg[dask]' or pip install distributed)"
        ) from exc
    try:
        with Client(address, timeout=connect_timeout):
            pass
    except (OSError, TimeoutError, ValueError) as exc:
        raise RuntimeError(
            f"--scheduler {address}: cannot reach the Dask scheduler within "
            f"{connect_timeout:g} s ({type(exc).__name__}: {exc})"
        ) from None

    def submit(todo: list[ShardTask]) -> Iterator[ShardDone | ShardLost]:
        client = Client(address)
        try:
            futures = {
                client.submit(run_shard, passes, path, only, pure=False): path
                for passes, path, only in todo
            }
            for fut in dask_completed(futures):
                try:
                    result: ShardDone = fut.result()
                except Exception as exc:  # a lost worker or a failed task: this shard only
                    yield ShardLost(futures[fut], describe_error(exc))
                    continue
                yield result
        finally:
            client.close()

    return submit
