"""Route evaluation: one line run many times, and what a track map makes of the history.

The route corpus (:func:`route_runs`) is one 400 m line with a fixed vertical profile (one
``seed`` and ``irregularity`` for every run) and fixed features (bolted joints every 25 m, two
frogs, two switches), run ``history + tests`` times at random speeds (8-30 m/s), loaded or
empty cars, white-noise SNRs (100, 30, 10) and odometer errors (offset +-3 m, scale +-0.3 %,
applied to the positions passed to the detector). The first ``history`` runs hold no defect; the
test runs that follow hold defects that appear one run and stay (cut rails, cracks), some
3-4 m from a joint or frog and one break at a joint (0.2 m past its gap).

Physics: ``"presets"`` runs every line on the simulator's freight presets (one track, one car,
loaded or empty), the physics the map's rules were worked out on. ``"randomised"`` draws each
line's track and car once from the training corpus's ranges (railfbg.detect.corpus.draw_physics:
rail section, pad and ballast stiffness and damping, sleepers, wheel radius and Hertz constant,
bogie type and suspension, wheel and bolster masses), and each run carries a load on that car
(a loaded car 75-100 % of full, an empty one 0-10 %): held-out physics for the map's rules.

:func:`evaluate_routes` replays, for each number of history runs N (0, 1, 2, 4, 8) and each way
of starting the map, the first N history runs and then every test run, and judges the test
runs on the true positions (from the simulation, not the odometer): an alarm (a final event not
``known``) within 2 m of a defect detects it, one within 3 m of a feature is a feature alarm,
any other is a stray alarm on plain track. The recall of new defects is also split by the load
of the car that first passed them (a parted rail's free ends sag in proportion to the wheel
load: under an empty car a break strikes about as hard as a joint). The map keeps learning
through the test runs (a defect found stays a defect site: the next run reports it again). Maps:

- ``learned``: empty at the start; it learns from the runs alone, and nobody marks anything;
- ``assets``: starts from the line's asset register (every feature's chainage and kind);
- ``learned, inspected`` and ``assets, inspected``: the same, with the maintenance team acting
  on every alarm after each run, history and test runs alike, as the product expects of it: an
  alarm with no defect within 2 m is marked a false alarm (``TrackMap.mark_known``, the
  dashboard's mark); a defect found stays a defect site. Without the team a false alarm makes a
  defect site that is reported again on every run until somebody looks (nothing dangerous is
  learned away), so the maps without it count one false alarm once per later run, those with
  it once.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.detect.dataset import add_noise
from railfbg.detect.detector import Detector
from railfbg.detect.events import Event
from railfbg.detect.trackmap import Site, TrackMap

FloatArray = npt.NDArray[np.float64]

LINE_M = 400.0
FEATURES: tuple[tuple[float, str], ...] = (
    *((12.5 + 25.0 * k, "bolted_joint") for k in range(16) if k not in (5, 11)),
    (137.5, "frog"),
    (287.5, "frog"),
    (200.0, "switch"),
    (330.0, "switch"),
)
"""(chainage m, kind) of the line's features: joints every 25 m, two frogs, two switches."""
DEFECTS: tuple[tuple[int, float, str], ...] = (
    # (first test run holding it, chainage m, kind): some 3-4 m from a joint or frog.
    (0, 53.0, "break"),
    (0, 171.0, "crack"),
    (0, 141.0, "crack"),  # 3.5 m past the frog at 137.5
    (1, 241.0, "break"),  # 3.5 m past the joint at 237.5
    (1, 116.0, "crack"),  # 3.5 m past the joint at 112.5
    (1, 187.7, "break"),  # at the joint at 187.5: the rail breaks beside its gap
    (2, 304.0, "break"),  # near nothing
    (2, 266.0, "break"),  # 3.5 m past the joint at 262.5
    (2, 378.0, "crack"),
)
HISTORY_COUNTS = (0, 1, 2, 4, 8)
MAPS = ("learned", "learned, inspected", "assets", "assets, inspected")
SNRS = (100.0, 30.0, 10.0)
DEFECT_RADIUS_M = 2.0
FEATURE_RADIUS_M = 3.0
PHYSICS = ("presets", "randomised")
LOADED = (0.75, 1.0)
"""A randomised line's loaded car: its load drawn in this range (fraction of full)."""
EMPTY = (0.0, 0.1)
"""... and an empty one's."""


@dataclass(frozen=True)
class Run:
    """One pass over the line: wheel acceleration (m/s^2) at ``fs`` Hz, the true position
    ``x`` (m) and the odometer's ``odometer`` (m) per sample, the defects on the line then,
    and what was drawn."""

    accel: FloatArray
    x: FloatArray
    odometer: FloatArray
    fs: float
    defects: tuple[tuple[float, str], ...]
    speed: float
    snr: float
    offset_m: float
    scale_error: float
    loaded: bool = True
    """A loaded car (False: empty; on the presets a quarter of the wheel load or less, on a
    randomised line :data:`EMPTY` of a full load)."""
    tags: dict[str, Any] = field(default_factory=dict)
    """The line's physics as drawn (railfbg.detect.corpus.draw_physics tags; empty: presets)."""


def _line_items(seed: int) -> list[Any]:
    """The line's features (their sizes drawn once from ``seed``: +-50 % about the simulator's
    defaults, as in the training corpus) and nothing else."""
    from railfbg.sim.scenario import ITEM_KINDS, TrackItem

    rng = np.random.default_rng([seed, 16])
    items = []
    for pos, kind in FEATURES:
        params = {k: float(v * rng.uniform(0.5, 1.5)) for k, v in ITEM_KINDS[kind][1].items()}
        items.append(TrackItem(kind, pos, **params))  # type: ignore[arg-type]
    return items


def _defect_item(pos: float, kind: str, seed: int) -> Any:
    """A defect of the corpus: a cut rail (gap 10-80 mm, a height step half the time) or a
    crack (0.5-2 mm deep, 10-40 mm long), drawn from its chainage (the same on every run)."""
    from railfbg.sim.scenario import TrackItem

    rng = np.random.default_rng([seed, 17, int(pos * 1000)])
    if kind == "break":
        step = float(rng.uniform(-1e-3, 1e-3)) if rng.random() < 0.5 else 0.0
        return TrackItem("break", pos, gap=float(rng.uniform(0.01, 0.08)), step=step)
    depth, length = float(rng.uniform(0.5e-3, 2e-3)), float(rng.uniform(0.01, 0.04))
    return TrackItem("crack", pos, depth=depth, length=length)


def line_physics(seed: int, load: float) -> dict[str, Any]:
    """A randomised line's track and car (drawn once from ``seed``), carrying ``load`` (0
    empty .. 1 fully loaded): what railfbg.detect.corpus.draw_physics returns (the simulator's
    ``overrides`` and the ``tags`` naming what was drawn, among others)."""
    from railfbg.detect.corpus import draw_physics

    return draw_physics(np.random.default_rng([seed, 18]), load=load)


def scenario(
    speed: float,
    loaded: bool,
    defects: Sequence[tuple[float, str]],
    seed: int,
    overrides: dict[str, float] | None = None,
) -> Any:
    """The line as a simulator scenario (railfbg.sim.Scenario) for one pass: on the freight
    presets, or with ``overrides`` (:func:`line_physics`) on the loaded preset's base."""
    from railfbg.sim.scenario import Irregularity, Scenario

    items = _line_items(seed) + [_defect_item(pos, kind, seed) for pos, kind in defects]
    start = 2.0
    preset = "freight_loaded" if loaded or overrides else "freight_empty"
    return Scenario(
        speed=speed,
        preset=preset,
        overrides=dict(overrides or {}),
        track_length=LINE_M + 5.0,
        start_position=start,
        duration=(LINE_M - start) / speed,
        seed=seed + 1,
        items=tuple(sorted(items, key=lambda it: it.position)),
        irregularity=Irregularity(psd="fra", track_class=4),
    )


def route_runs(
    history: int = 8,
    tests: int = 3,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
    physics: str = "presets",
) -> list[Run]:
    """Simulate the route corpus (module doc): ``history`` defect-free runs, then ``tests``
    runs with the defects of :data:`DEFECTS` that have appeared by then, on ``physics`` (one
    of :data:`PHYSICS`: the presets, or a randomised track and car per line)."""
    from railfbg.sim import simulate

    if physics not in PHYSICS:
        raise ValueError(f"physics must be one of {', '.join(PHYSICS)}, got {physics!r}")
    rng = np.random.default_rng([seed, 15])
    out = []
    for r in range(history + tests):
        speed = float(rng.uniform(8.0, 30.0))
        loaded = bool(rng.random() < 0.5)
        snr = float(rng.choice(SNRS))
        offset = float(rng.uniform(-3.0, 3.0))
        scale_err = float(rng.uniform(-0.003, 0.003))
        t = r - history
        defects = tuple((pos, kind) for first, pos, kind in DEFECTS if 0 <= first <= t)
        overrides, tags = None, {}
        if physics == "randomised":
            lrng = np.random.default_rng([seed, 19, r])
            drawn = line_physics(seed, lrng.uniform(*(LOADED if loaded else EMPTY)))
            overrides, tags = drawn["overrides"], drawn["tags"]
        res = simulate(scenario(speed, loaded, defects, seed, overrides))
        a = np.asarray(res.acceleration["wheel"], dtype=np.float64)
        noisy = add_noise(a - a.mean(), snr, np.random.default_rng([seed, r, 1]))
        x = np.asarray(res.x, dtype=np.float64)
        out.append(
            Run(
                noisy,
                x,
                offset + (1 + scale_err) * x,
                res.fs,
                defects,
                speed,
                snr,
                offset,
                scale_err,
                loaded,
                tags,
            )
        )
        if progress is not None:
            progress(r + 1)
    return out


def describe(run: Run) -> str:
    """A run's physics in a few words: "presets", or the rail, support stiffness factor and
    bogie drawn for its line."""
    t = run.tags
    if not t:
        return "presets"
    return f"{t['rail']} x{float(t['stiffness']):.2f} {t['bogie']}"


def asset_map() -> TrackMap:
    """The line's asset register as a map."""
    return TrackMap(Site(pos, "", kind, "asset") for pos, kind in FEATURES)


@dataclass
class Tally:
    """Test-run figures of one (map, history) cell."""

    feature_passes: int = 0
    feature_alarms: int = 0
    plain_m: float = 0.0
    plain_alarms: int = 0
    new: dict[str, list[int]] = field(default_factory=lambda: {"break": [0, 0], "crack": [0, 0]})
    """Per class [detected, passes] on the run where the defect first appears."""
    new_empty: dict[str, list[int]] = field(
        default_factory=lambda: {"break": [0, 0], "crack": [0, 0]}
    )
    """The part of :attr:`new` on runs of an empty car (a parted rail's free ends sag under the
    wheel load: under an empty car a break strikes about as hard as a joint; docs/detection.md)."""
    again: dict[str, list[int]] = field(default_factory=lambda: {"break": [0, 0], "crack": [0, 0]})
    """The same on later runs (a defect site reported again)."""
    known_defects: int = 0
    """Events on a defect marked known (must stay 0)."""

    def add(self, other: Tally) -> None:
        self.feature_passes += other.feature_passes
        self.feature_alarms += other.feature_alarms
        self.plain_m += other.plain_m
        self.plain_alarms += other.plain_alarms
        self.known_defects += other.known_defects
        pairs = (
            (self.new, other.new),
            (self.new_empty, other.new_empty),
            (self.again, other.again),
        )
        for mine, theirs in pairs:
            for k in mine:
                mine[k] = [mine[k][0] + theirs[k][0], mine[k][1] + theirs[k][1]]

    def row(self) -> dict[str, float]:
        def rate(d: list[int]) -> float:
            return d[0] / d[1] if d[1] else math.nan

        def loaded(k: str) -> list[int]:
            return [a - b for a, b in zip(self.new[k], self.new_empty[k], strict=True)]

        return {
            "alarms_per_1000_features": 1000.0 * self.feature_alarms / max(self.feature_passes, 1),
            "stray_per_100km": 100.0 * self.plain_alarms / max(self.plain_m / 1000.0, 1e-9),
            "break_recall_new": rate(self.new["break"]),
            "crack_recall_new": rate(self.new["crack"]),
            "break_recall_new_loaded": rate(loaded("break")),
            "break_recall_new_empty": rate(self.new_empty["break"]),
            "crack_recall_new_loaded": rate(loaded("crack")),
            "crack_recall_new_empty": rate(self.new_empty["crack"]),
            "break_recall_again": rate(self.again["break"]),
            "crack_recall_again": rate(self.again["crack"]),
            "known_defects": float(self.known_defects),
            "feature_passes": float(self.feature_passes),
            "plain_km": self.plain_m / 1000.0,
            "breaks_new": float(self.new["break"][1]),
            "breaks_new_empty": float(self.new_empty["break"][1]),
            "cracks_new": float(self.new["crack"][1]),
        }


def _true_positions(run: Run, events: Sequence[Event]) -> FloatArray:
    t = np.arange(run.x.size) / run.fs
    return np.interp([e.t for e in events], t, run.x)


def judge(
    run: Run, events: Sequence[Event], first_seen: dict[float, int], index: int, tally: Tally
) -> None:
    """Add one test run's outcome to ``tally`` (module doc); ``first_seen`` maps a defect's
    chainage to the index of the run it appeared in."""
    final = [e for e in events if e.stage == "final" and e.kind != "none"]
    pos = _true_positions(run, final)
    alarm = np.array([not e.known for e in final], dtype=bool)
    used = np.zeros(len(final), dtype=bool)
    x0, x1 = float(run.x[0]), float(run.x[-1])
    covered = 0.0
    for p, kind in run.defects:
        near = np.abs(pos - p) <= DEFECT_RADIUS_M if pos.size else np.zeros(0, dtype=bool)
        used |= near
        covered += 2 * DEFECT_RADIUS_M
        cls = "break" if kind == "break" else "crack"
        found = int(bool(np.any(near & alarm)))
        buckets = [tally.again]
        if first_seen.setdefault(p, index) == index:
            buckets = [tally.new] if run.loaded else [tally.new, tally.new_empty]
        for bucket in buckets:
            bucket[cls][1] += 1
            bucket[cls][0] += found
        tally.known_defects += int(np.sum(near & ~alarm))
    for p, _kind in FEATURES:
        if not x0 <= p <= x1:
            continue
        near = (np.abs(pos - p) <= FEATURE_RADIUS_M) & ~used if pos.size else np.zeros(0, bool)
        used |= near
        covered += 2 * FEATURE_RADIUS_M
        tally.feature_passes += 1
        tally.feature_alarms += int(bool(np.any(near & alarm)))
    tally.plain_m += max(x1 - x0 - covered, 0.0)
    tally.plain_alarms += int(np.sum(alarm & ~used))


def _inspect(tm: TrackMap, run: Run, events: Sequence[Event]) -> None:
    """The maintenance team: every alarm with no defect within :data:`DEFECT_RADIUS_M` of where
    the wheel truly was is marked a false alarm."""
    final = [e for e in events if e.stage == "final" and e.kind != "none" and not e.known]
    truth = _true_positions(run, final)
    for e, p in zip(final, truth, strict=True):
        if not any(abs(p - d) <= DEFECT_RADIUS_M for d, _ in run.defects):
            tm.mark_known(e.position_m)


def evaluate_routes(
    det: Detector,
    runs: Sequence[Run],
    history: int,
    counts: Sequence[int] = HISTORY_COUNTS,
    maps: Sequence[str] = MAPS,
    progress: Callable[[str], None] | None = None,
    struck: str = "all",
) -> dict[str, dict[int, Tally]]:
    """Tallies per map and number of history runs (module doc): ``runs[:history]`` are the
    history, the rest the test runs. Also "no map" (the detector alone) under key "none".
    ``struck``: the map's struck-like-a-feature calls (railfbg.detect.memory.STRUCK_FORMS)."""
    tests = runs[history:]
    out: dict[str, dict[int, Tally]] = {}
    tally = Tally()
    seen: dict[float, int] = {}
    for i, run in enumerate(tests):
        judge(run, det.detect(run.accel, run.fs, position=run.odometer), seen, i, tally)
    out["none"] = {0: tally}
    for name in maps:
        out[name] = {}
        for n in counts:
            if n > history:
                continue
            if progress is not None:
                progress(f"{name}, {n} history runs")
            tm = asset_map() if name.startswith("assets") else TrackMap()
            inspected = name.endswith(", inspected")
            for run in runs[:n]:
                ev = det.detect(
                    run.accel, run.fs, position=run.odometer, track_map=tm, struck=struck
                )
                if inspected:
                    _inspect(tm, run, ev)
            tally, seen = Tally(), {}
            for i, run in enumerate(tests):
                ev = det.detect(
                    run.accel, run.fs, position=run.odometer, track_map=tm, struck=struck
                )
                judge(run, ev, seen, i, tally)
                if inspected:
                    _inspect(tm, run, ev)
            out[name][n] = tally
    return out


def combine(lines: Sequence[dict[str, dict[int, Tally]]]) -> dict[str, dict[str, dict[str, float]]]:
    """The figures of several lines' tallies summed: map -> history runs -> figures."""
    total: dict[str, dict[int, Tally]] = {}
    for line in lines:
        for name, cells in line.items():
            for n, t in cells.items():
                total.setdefault(name, {}).setdefault(n, Tally()).add(t)
    return {name: {str(n): t.row() for n, t in cells.items()} for name, cells in total.items()}


def _fmt(v: float, pct: bool = False) -> str:
    if not math.isfinite(v):
        return "-"
    return f"{100 * v:.1f} %" if pct else f"{v:.0f}"


def report(result: dict[str, dict[str, dict[str, float]]], what: str) -> str:
    """The Markdown report of :func:`combine`'s figures."""
    base = result["none"]["0"]
    lines = [
        "# Route evaluation: track memory",
        "",
        f"Corpus: {what} (railfbg.detect.routes; `railfbg evaluate-routes`). Test runs: "
        f"{base['feature_passes']:.0f} feature passes, {base['plain_km']:.2f} km of plain "
        f"track, {base['breaks_new']:.0f} new breaks ({base['breaks_new_empty']:.0f} of them "
        f"first passed by an empty car) and {base['cracks_new']:.0f} new cracks "
        '(on the run they appear; "again": the same defects on later runs).',
        "",
        "An alarm is a final event that is not `known`. Without a map (the detector alone): "
        f"{_fmt(base['alarms_per_1000_features'])} alarms per 1000 feature passes, "
        f"{_fmt(base['stray_per_100km'])} stray alarms per 100 km, break recall "
        f"{_fmt(base['break_recall_new'], True)} (loaded car "
        f"{_fmt(base['break_recall_new_loaded'], True)}, empty "
        f"{_fmt(base['break_recall_new_empty'], True)}), crack recall "
        f"{_fmt(base['crack_recall_new'], True)}.",
        "",
        "| map | history runs | alarms / 1000 feature passes | stray / 100 km | break recall "
        "(new) | new breaks: loaded / empty car | crack recall (new) | break recall (again) | "
        "crack recall (again) | known defects |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, cells in result.items():
        if name == "none":
            continue
        for n, r in sorted(cells.items(), key=lambda kv: int(kv[0])):
            lines.append(
                f"| {name} | {n} | {_fmt(r['alarms_per_1000_features'])} | "
                f"{_fmt(r['stray_per_100km'])} | {_fmt(r['break_recall_new'], True)} | "
                f"{_fmt(r['break_recall_new_loaded'], True)} / "
                f"{_fmt(r['break_recall_new_empty'], True)} | "
                f"{_fmt(r['crack_recall_new'], True)} | {_fmt(r['break_recall_again'], True)} | "
                f"{_fmt(r['crack_recall_again'], True)} | {r['known_defects']:.0f} |"
            )
    lines += ["", "![alarms per 1000 feature passes against history runs](routes.png)", ""]
    return "\n".join(lines)


def plot(result: dict[str, dict[str, dict[str, float]]], path: Any) -> None:
    """Alarms per 1000 feature passes and break/crack recall against history runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    base = result["none"]["0"]
    ax.axhline(base["alarms_per_1000_features"], color="grey", ls=":", label="no map")
    for name, cells in result.items():
        if name == "none":
            continue
        ns = sorted(int(n) for n in cells)
        ax.plot(ns, [cells[str(n)]["alarms_per_1000_features"] for n in ns], "o-", label=name)
        bx.plot(
            ns, [100 * cells[str(n)]["break_recall_new"] for n in ns], "o-", label=f"{name}: breaks"
        )
        bx.plot(
            ns,
            [100 * cells[str(n)]["crack_recall_new"] for n in ns],
            "s--",
            label=f"{name}: cracks",
        )
    ticks = sorted({int(n) for cells in result.values() for n in cells})
    for axis in (ax, bx):
        axis.set_xlabel("history runs")
        axis.set_xscale("symlog", linthresh=1)
        axis.set_xticks(ticks, [str(t) for t in ticks])
    ax.set_ylabel("alarms per 1000 feature passes (test runs)")
    ax.legend()
    bx.set_ylabel("recall of new defects (%)")
    bx.set_ylim(-5, 105)
    bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
