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

``physics="randomised"`` (the default; domain randomisation) draws every pass's track and vehicle
too (:func:`draw_physics`): the rail section, pad and ballast stiffness and damping (x0.4 to x2.5,
log-uniform), sleeper spacing and mass, the wheel radius and its Hertz constant, the car's payload
(empty to loaded), its suspension and wheel mass, and speeds from 3 to 45 m/s; breaks get height
steps and a third are held in line (no free ends); wheel flats join the track features. Every
pass records what was drawn in ``scenario["tags"]`` (tags for held-out evaluation:
railfbg.detect.folds). ``physics="presets"`` is the earlier corpus: the two freight presets.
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

from railfbg.sim.params import PRESETS, RAIL_SECTIONS, jenkins_hertz_constant
from railfbg.sim.scenario import ITEM_KINDS

FloatArray = npt.NDArray[np.float64]

DEFECT_RANGES: Mapping[str, Mapping[str, tuple[float, float]]] = {
    "crack": {"depth": (0.2e-3, 2.0e-3), "length": (0.01, 0.04)},
    "squat": {"depth": (0.2e-3, 1.5e-3), "length": (0.02, 0.08)},
    "break": {"gap": (0.005, 0.150)},
}
FEATURES = ("bolted_joint", "battered_joint", "dipped_joint", "frog", "switch", "corrugation")
RANDOM_FEATURES = (*FEATURES, "wheel_flat")
TRAIN_SPEEDS = tuple(float(v) for v in range(5, 41, 5))
SPEED_RANGE = (3.0, 45.0)
"""Speeds (m/s) of the randomised corpus: from shunting to the fastest freight."""
# FRA maximum freight speeds (m/s) per track class 1-6 (10, 25, 40, 60, 80, 110 mph): a car at
# speed runs on track kept to a class that allows it.
FRA_FREIGHT_LIMITS = (4.5, 11.2, 17.9, 26.8, 35.8, 49.2)
PHYSICS = ("randomised", "presets")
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


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def draw_physics(rng: np.random.Generator, load: float | None = None) -> dict[str, Any]:
    """One random track and vehicle: ``{"preset", "payload", "overrides", "tags"}``. The tags
    name what held-out evaluation splits on: the rail section, the support stiffness factor
    (geometric mean of the pad's and the ballast's), the car's load and its bogie type.
    ``load`` (0 empty .. 1 fully loaded) replaces the drawn load, every other draw unchanged:
    the same track and car from the same ``rng`` state, carrying another load."""
    rail = str(rng.choice(sorted(RAIL_SECTIONS)))
    base = PRESETS["freight_loaded"]
    t, v = base.track, base.vehicle
    kp, kb = _log_uniform(rng, 0.4, 2.5), _log_uniform(rng, 0.4, 2.5)
    radius = float(rng.uniform(0.36, 0.48))  # 28-38 in freight wheels, new to worn
    # Bogie types: a three-piece bogie's spring nest (the presets'), a stiffer heavy-haul nest,
    # or a primary-suspended bogie (Y25-like: softer, less friction damping).
    bogie = str(rng.choice(["three_piece", "heavy_haul", "primary"]))
    k1, c1 = {
        "three_piece": (4.52e6, 5.5e4),
        "heavy_haul": (7.0e6, 8.0e4),
        "primary": (1.6e6, 1.5e4),
    }[bogie]
    drawn = float(rng.uniform(0.0, 1.0))  # 0 empty .. 1 fully loaded
    load = drawn if load is None else float(load)
    carbody = 2.0e3 + load * 14.0e3  # per wheel, kg
    overrides = {
        **RAIL_SECTIONS[rail].overrides(),
        "track.pad_k0": t.pad_k0 * kp,
        "track.pad_k2": t.pad_k2 * kp,
        "track.pad_c": t.pad_c * _log_uniform(rng, 0.4, 2.5),
        "track.ballast_k0": t.ballast_k0 * kb,
        "track.ballast_k2": t.ballast_k2 * kb,
        "track.ballast_c": t.ballast_c * _log_uniform(rng, 0.4, 2.5),
        "track.sleeper_spacing": float(rng.uniform(0.5, 0.75)),
        "track.sleeper_mass": float(rng.uniform(25.0, 160.0)),
        "vehicle.carbody_mass": carbody,
        "vehicle.wheel_mass": float(rng.uniform(800.0, 1400.0)),
        "vehicle.bolster_mass": float(rng.uniform(150.0, 400.0)),
        # Spring nests are specified for the load they carry: the rate scales with it.
        "vehicle.k1": k1 * (0.5 + 0.5 * load) * _log_uniform(rng, 0.7, 1.4),
        "vehicle.c1": c1 * (0.4 + 0.6 * load) * _log_uniform(rng, 0.6, 1.6),
        "vehicle.k2": v.k2 * _log_uniform(rng, 0.5, 2.0),
        "vehicle.wheel_radius": radius,
        "vehicle.hertz_constant": jenkins_hertz_constant(radius),
    }
    tags = {
        "rail": rail,
        "stiffness": round(float(np.sqrt(kp * kb)), 4),
        "load": round(load, 4),
        "bogie": bogie,
    }
    return {"preset": "freight_loaded", "payload": 0.0, "overrides": overrides, "tags": tags}


def _profile_for(speed: float, rng: np.random.Generator) -> dict[str, Any] | None:
    """A random vertical profile: one pass in ten a smooth (newly ground) rail with none, else
    three times in four an FRA class that allows ``speed`` and otherwise any of PROFILES."""
    u = rng.random()
    if u < 0.1:
        return None
    if u < 0.1 + 0.9 * 0.2:
        return dict(PROFILES[int(rng.integers(len(PROFILES)))])
    lowest = next((c for c, lim in enumerate(FRA_FREIGHT_LIMITS, 1) if speed <= lim), 6)
    return {"psd": "fra", "track_class": int(rng.integers(lowest, 7))}


def passes(
    n: int,
    seed: int,
    *,
    split: str = "train",
    duration: float = 2.0,
    mix: Mapping[str, float] = MIX,
    output_rate: float = 1000.0,
    physics: str = "randomised",
) -> list[dict[str, Any]]:
    """``n`` scenario dicts for a corpus ``split`` ("train" or "test"), reproducible from ``seed``;
    ``physics`` "randomised" or "presets" (module doc)."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', not {split!r}")
    if physics not in PHYSICS:
        raise ValueError(f"physics must be one of {PHYSICS}, not {physics!r}")
    if n < 0 or not duration > 0:
        raise ValueError("n must be >= 0 and duration > 0")
    if physics == "randomised":
        return _randomised(n, seed, split, duration, mix, output_rate)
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


def _randomised(
    n: int,
    seed: int,
    split: str,
    duration: float,
    mix: Mapping[str, float],
    output_rate: float,
) -> list[dict[str, Any]]:
    rng = np.random.default_rng([seed, 2 if split == "train" else 3])
    kinds = list(mix)
    p = np.array([mix[k] for k in kinds], dtype=np.float64)
    p /= p.sum()
    out = []
    for i in range(n):
        speed = float(rng.uniform(*SPEED_RANGE))
        phys = draw_physics(rng)
        start = 2.0
        length = start + speed * duration + 2.0
        content = kinds[int(rng.choice(len(kinds), p=p))]
        where = start + speed * duration * float(rng.uniform(0.35, 0.65))
        items = []
        if content == "feature":
            kind = str(rng.choice(RANDOM_FEATURES))
            if kind == "wheel_flat":
                items.append(_flat(phys, start, speed * duration, rng))
            else:
                items.append(_item(kind, where, rng))
        elif content == "break":
            items.append(_break(where, rng))
        elif content != "plain":
            items.append(_item(content, where, rng))
        scen: dict[str, Any] = {
            "speed": speed,
            "preset": phys["preset"],
            "payload": phys["payload"],
            "overrides": phys["overrides"],
            "track_length": length,
            "start_position": start,
            "duration": duration,
            "output_rate": output_rate,
            "seed": int(rng.integers(2**31)) + i,
            "items": items,
        }
        profile = _profile_for(speed, rng)
        if profile is not None:
            scen["irregularity"] = profile
        out.append({"scenario": scen, "tags": {**phys["tags"], "smooth": profile is None}})
    return [_tagged(d["scenario"], d["tags"]) for d in out]


def _tagged(scen: dict[str, Any], tags: dict[str, Any]) -> dict[str, Any]:
    # A sweep stores the scenario dict as given, so the tags come back with every pass.
    return {**scen, "tags": tags}


def _break(where: float, rng: np.random.Generator) -> dict[str, Any]:
    """A break: free ends two times in three, else held in line (then wide enough to be felt:
    a wheel drops only g^2 / 8r into a gap, 0.03 mm for 10 mm); a height step half the time."""
    held = bool(rng.random() < 1 / 3)
    gap = float(rng.uniform(0.03, 0.15) if held else rng.uniform(0.005, 0.15))
    step = float(rng.uniform(-1.5e-3, 1.5e-3)) if rng.random() < 0.5 else 0.0
    item: dict[str, Any] = {"kind": "break", "position": where, "gap": gap, "step": step}
    if held:
        item["held"] = True
    return item


def _flat(
    phys: dict[str, Any], start: float, run: float, rng: np.random.Generator
) -> dict[str, Any]:
    """A wheel flat of 20-100 mm chord, worn to 30-100 % of its geometric depth L^2 / 16 r,
    striking the rail every turn over the whole pass."""
    radius = float(phys["overrides"]["vehicle.wheel_radius"])
    length = float(rng.uniform(0.02, 0.10))
    turn = 2 * np.pi * radius
    first = start + float(rng.uniform(0.0, turn))
    return {
        "kind": "wheel_flat",
        "position": first,
        "length": length,
        "depth": length**2 / (16 * radius) * float(rng.uniform(0.3, 1.0)),
        "circumference": turn,
        "count": float(max(1, int((start + run - first) / turn) + 1)),
    }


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
