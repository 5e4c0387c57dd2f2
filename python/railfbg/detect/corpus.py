"""Corpora of simulated passes for training and evaluating detectors, as simulator sweeps.

A corpus is a list of scenario dicts (``railfbg.sim.Scenario.from_dict``), generated from a seed,
and simulated by ``railfbg.sim.sweep.run_sweep`` into shards (resumable). Each pass runs
``duration`` s at one speed and holds at most one defect or track feature, placed so that the wheel
meets it about mid-pass, over a random vertical profile; a share of passes hold nothing (plain
track). The ranges below are physical, not fitted to any result:

- crack: a short deep surface crack, 0.2-2 mm deep, 10-40 mm long;
- squat: 0.2-1.5 mm deep, 20-80 mm long;
- break: gap 5-150 mm (the range the issue names);
- joints, frogs, switches, corrugation: their simulator defaults spread by +-50 %.

``split="train"`` draws speeds on a 5 m/s grid from 5 to 40 m/s and ``split="test"`` anywhere in
between (never on the grid), with other seeds, so an evaluation sees speeds, sizes and
combinations the model never saw.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.sim.scenario import ITEM_KINDS

FloatArray = npt.NDArray[np.float64]

DEFECT_RANGES: Mapping[str, Mapping[str, tuple[float, float]]] = {
    "crack": {"depth": (0.2e-3, 2.0e-3), "length": (0.01, 0.04)},
    "squat": {"depth": (0.2e-3, 1.5e-3), "length": (0.02, 0.08)},
    "break": {"gap": (0.005, 0.150)},
}
FEATURES = ("bolted_joint", "battered_joint", "dipped_joint", "frog", "switch", "corrugation")
TRAIN_SPEEDS = tuple(float(v) for v in range(5, 41, 5))
PROFILES: Sequence[Mapping[str, Any]] = (
    {"psd": "fra", "track_class": 3},
    {"psd": "fra", "track_class": 4},
    {"psd": "fra", "track_class": 5},
    {"psd": "fra", "track_class": 6},
    {"psd": "ore", "grade": "low"},
    {"psd": "ore", "grade": "high"},
    {"psd": "chinese", "grade": "left"},
)

# Share of passes per content: defects are the rare class on real track but the one to learn.
MIX: Mapping[str, float] = {
    "crack": 0.2,
    "squat": 0.1,
    "break": 0.2,
    "feature": 0.35,
    "plain": 0.15,
}


def _item(kind: str, position: float, rng: np.random.Generator) -> dict[str, Any]:
    item: dict[str, Any] = {"kind": kind, "position": position}
    if kind in DEFECT_RANGES:
        for name, (lo, hi) in DEFECT_RANGES[kind].items():
            item[name] = float(rng.uniform(lo, hi))
    else:
        for name, value in ITEM_KINDS[kind][1].items():
            item[name] = float(value * rng.uniform(0.5, 1.5))
    return item


def passes(
    n: int,
    seed: int,
    *,
    split: str = "train",
    duration: float = 2.0,
    mix: Mapping[str, float] = MIX,
    output_rate: float = 1000.0,
) -> list[dict[str, Any]]:
    """``n`` scenario dicts for a corpus ``split`` ("train" or "test"), reproducible from ``seed``."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', not {split!r}")
    if n < 0 or not duration > 0:
        raise ValueError("n must be >= 0 and duration > 0")
    rng = np.random.default_rng([seed, 0 if split == "train" else 1])
    kinds = list(mix)
    p = np.array([mix[k] for k in kinds], dtype=np.float64)
    p /= p.sum()
    out = []
    for i in range(n):
        if split == "train":
            speed = float(rng.choice(TRAIN_SPEEDS))
        else:  # strictly between grid speeds
            speed = float(rng.choice(TRAIN_SPEEDS[:-1]) + rng.uniform(0.5, 4.5))
        start = 2.0
        length = start + speed * duration + 2.0
        content = kinds[int(rng.choice(len(kinds), p=p))]
        where = start + speed * duration * float(rng.uniform(0.35, 0.65))
        items = []
        if content == "feature":
            items.append(_item(str(rng.choice(FEATURES)), where, rng))
        elif content != "plain":
            items.append(_item(content, where, rng))
        scen: dict[str, Any] = {
            "speed": speed,
            "preset": str(rng.choice(["freight_loaded", "freight_empty"])),
            "track_length": length,
            "start_position": start,
            "duration": duration,
            "output_rate": output_rate,
            "seed": int(rng.integers(2**31)) + i,
            "items": items,
            "irregularity": dict(PROFILES[int(rng.integers(len(PROFILES)))]),
        }
        out.append(scen)
    return out


@dataclass(frozen=True)
class Pass:
    """One simulated pass read back from a sweep shard: wheel acceleration (m/s^2, up), wheel
    position x (m) per sample at ``fs`` Hz, the items under it, and its scenario dict."""

    accel: FloatArray
    x: FloatArray
    fs: float
    items: list[dict[str, Any]]
    scenario: dict[str, Any]

    @property
    def speed(self) -> float:
        return float(self.scenario["speed"])


def read_passes(directory: str | Path) -> Iterator[Pass]:
    """Every pass of a sweep directory's finished shards, in pass order, up to the manifest's
    ``n_passes`` (a directory grown by a larger run and reused by a smaller one reads the same
    passes as the smaller run made)."""
    d = Path(directory)
    manifest_path = d / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text())
        n_max = int(manifest.get("n_passes", 1 << 62))
        shards = sorted(
            name
            for name, e in manifest["shards"].items()
            if e.get("done") and min(e.get("passes", [0])) < n_max
        )
    except (OSError, ValueError, KeyError, AttributeError) as exc:
        raise ValueError(f"{manifest_path}: not a sweep manifest ({exc})") from None
    for name in shards:
        path = d / name
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["passes_json"]))
                first = int(manifest["shards"][name].get("passes", [0])[0])
                for j, m in enumerate(meta):
                    if first + j >= n_max:
                        break
                    if "error" in m:  # a pass that failed in the sweep: no arrays
                        continue
                    t = z[f"p{j}/t"]
                    fs = 1.0 / float(t[1] - t[0]) if t.size > 1 else float("nan")
                    yield Pass(
                        z[f"p{j}/wheel_acceleration"].astype(np.float64),
                        z[f"p{j}/x"].astype(np.float64),
                        round(fs, 6),
                        list(m["items"]),
                        dict(m["scenario"]),
                    )
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: unreadable shard ({exc})") from None
