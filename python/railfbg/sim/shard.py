"""One shard of a sweep: simulate its passes and write them to one ``.npz``, atomically.

Shared by the sweep (:mod:`railfbg.sim.sweep`, which plans shards and keeps the manifest) and
the pool that runs shards on forked workers (:mod:`railfbg.sim.sweep_pool`); neither imports the
other's module at load time through this one.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from typing import Any

import numpy as np

from railfbg.sim.result import BODIES
from railfbg.sim.scenario import Scenario

MANIFEST_VERSION = 1
"""Format version of the shard files and the manifest."""


ShardTask = tuple[list[dict[str, Any]], str, list[int] | None]
"""One shard to run: its scenario dicts, the shard path, and the local indices to simulate
(None = all; a list = retry those passes and keep the others from the existing file)."""

Failure = tuple[int, str]
"""A pass that raised: its index within the shard and ``"Type: first line of the message"``."""

ShardDone = tuple[str, int, list[Failure]]
"""What a finished shard reports: (path, passes in the shard, failed passes)."""


def describe_error(exc: BaseException) -> str:
    """``"Type: first line of the message"`` (what the manifest records for a failure)."""
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def _pass_arrays(arrays: dict[str, Any], pre: str, r: Any) -> None:
    arrays[pre + "t"] = r.t
    arrays[pre + "x"] = r.x
    arrays[pre + "contact_force"] = r.contact_force
    arrays[pre + "rail_deflection"] = r.rail_deflection
    arrays[pre + "labels"] = r.labels
    for body in BODIES:
        arrays[pre + f"{body}_displacement"] = r.displacement[body]
        arrays[pre + f"{body}_velocity"] = r.velocity[body]
        arrays[pre + f"{body}_acceleration"] = r.acceleration[body]


def _kept_passes(path: str, n: int, only: list[int]) -> tuple[dict[str, Any], list[Any]] | None:
    """The arrays and metadata of the passes of an existing shard that are not retried, or
    None when the file is missing or does not match (then the whole shard is simulated)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["passes_json"]))
            if len(meta) != n:
                return None
            retry = set(only)
            keep = [j for j in range(n) if j not in retry]
            if any("error" in meta[j] for j in keep):
                return None
            arrays = {k: z[k] for k in z.files if k.split("/", 1)[0] in {f"p{j}" for j in keep}}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None
    return arrays, meta


def run_shard(passes: list[dict[str, Any]], path: str, only: list[int] | None = None) -> ShardDone:
    """Simulate the passes of one shard and write it atomically; returns (path, passes, failed).

    A pass that raises is recorded, not fatal: the shard is written with the good passes
    (arrays ``p<j>/...``) and an ``{"scenario", "error"}`` entry in ``passes_json`` for each
    failed one, which has no arrays. ``only`` retries those local indices of an existing shard
    and keeps the other passes from the file (all are simulated if it is missing or
    different).
    """
    from railfbg.sim.profile import LABELS
    from railfbg.sim.solver import simulate

    arrays: dict[str, Any] = {"format_version": np.array(MANIFEST_VERSION)}
    meta: list[Any] = [None] * len(passes)
    todo: list[int] = list(range(len(passes)))
    if only is not None:
        kept = _kept_passes(path, len(passes), only)
        if kept is not None:
            arrays.update(kept[0])
            meta = kept[1]
            todo = sorted(set(only))
    failed: list[Failure] = []
    for j in todo:
        scen = passes[j]
        try:
            r = simulate(Scenario.from_dict(scen))
        except Exception as exc:  # one bad pass must not stop a sweep of thousands
            err = describe_error(exc)
            failed.append((j, err))
            meta[j] = {"scenario": scen, "error": err}
            continue
        _pass_arrays(arrays, f"p{j}/", r)
        meta[j] = {"scenario": scen, "items": r.items, "info": r.info}
    arrays["label_names"] = np.array(LABELS)
    arrays["passes_json"] = np.array(json.dumps(meta))
    tmp = path + ".tmp.npz"
    # Stored, not deflated: the float records shrink by only ~15 % and zlib cost 10-25 ms a
    # pass, a tenth of the simulation. np.load reads either.
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return path, len(passes), failed


@dataclass(frozen=True)
class ShardLost:
    """A shard that produced no file: its worker died, or its task raised outside the passes."""

    path: str
    reason: str
