"""The held-out physics report: Markdown tables and PNG plots (railfbg.detect.heldout's results).

Every figure is on test passes (other seeds, speeds and sizes than training); "held out" means
the physics region too was never trained on (one fold each, pooled over the folds for the goals).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.detect.calibrate import zones
from railfbg.detect.detector import Detector
from railfbg.detect.evaluate import Outcome, Summary, summarise
from railfbg.detect.table import Table

MIN_GAP_M = 0.010
"""The goals' breaks: gaps of 10 mm or more."""


def _pct(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{100 * v:.1f} %"


def _num(v: float, fmt: str = ".1f") -> str:
    return "n/a" if not math.isfinite(v) else format(v, fmt)


def _snr(v: float) -> str:
    return "clean" if math.isinf(v) else f"{v:g}"


def white(outs: Sequence[Outcome]) -> list[Outcome]:
    return [o for o in outs if o.variant == "white"]


def break_recall(outs: Sequence[Outcome], min_gap: float = MIN_GAP_M) -> float:
    """Share of breaks of ``min_gap`` or more called a break."""
    on = [o for o in outs if o.truth == "break" and not o.size_m < min_gap]
    return sum(o.predicted == "break" for o in on) / len(on) if on else math.nan


def crack_recall(outs: Sequence[Outcome], min_snr: float = 10.0) -> float:
    """Share of cracks and squats at SNR >= ``min_snr`` called a crack or a break (found)."""
    on = [o for o in outs if o.truth == "crack" and o.snr >= min_snr]
    return sum(o.predicted != "none" for o in on) / len(on) if on else math.nan


def by_snr(outs: Sequence[Outcome]) -> dict[float, list[Outcome]]:
    snrs = sorted({o.snr for o in outs}, reverse=True)
    return {s: [o for o in outs if o.snr == s] for s in snrs}


def goal_rows(outs: Sequence[Outcome]) -> list[tuple[str, str, bool]]:
    """(goal, reached, met) of issue 14's goals on white-noise outcomes ``outs``."""
    w = white(outs)
    s = summarise(w)
    per = by_snr(w)
    recalls = [break_recall(v) for v in per.values()]  # cleanest first
    monotone = all(
        not (math.isfinite(a) and math.isfinite(b)) or a >= b - 1e-12
        for a, b in itertools.pairwise(recalls)
    )
    br, cr = break_recall(w), crack_recall(w)
    return [
        ("breaks >= 10 mm called a break >= 99.5 %", _pct(br), br >= 0.995),
        ("cracks found >= 95 % at SNR >= 10", _pct(cr), cr >= 0.95),
        (
            "break recall never lower on cleaner signals",
            " / ".join(f"{_snr(k)}: {_pct(r)}" for k, r in zip(per, recalls, strict=True)),
            monotone,
        ),
        (
            "<= 50 alarms per 1000 track features",
            _num(s.feature_alarms_per_1000, ".0f"),
            s.feature_alarms_per_1000 <= 50,
        ),
        (
            "<= 10 stray alarms per 100 km of plain track",
            _num(s.plain_alarms_per_100km),
            s.plain_alarms_per_100km <= 10,
        ),
        ("localisation <= 1 m p95", _num(s.loc_p95_m, ".2f") + " m", s.loc_p95_m <= 1.0),
    ]


def _goal_table(title: str, outs: Sequence[Outcome]) -> list[str]:
    rows = [f"| {g} | {r} | {'yes' if m else '**no**'} |" for g, r, m in goal_rows(outs)]
    return [f"## {title}", "", "| goal | reached | met |", "| --- | --- | --- |", *rows, ""]


def _row(name: str, outs: Sequence[Outcome], extra: str = "") -> str:
    s: Summary = summarise(outs)
    return (
        f"| {name} | {len({o.pass_index for o in outs})} | {_pct(break_recall(outs))} "
        f"| {_pct(crack_recall(outs))} | {_num(s.feature_alarms_per_1000, '.0f')} "
        f"| {_num(s.plain_alarms_per_100km)} | {_num(s.loc_p95_m, '.2f')} |{extra}"
    )


HEAD = (
    "| {what} | test passes | breaks >= 10 mm called break | cracks found (SNR >= 10) "
    "| alarms / 1000 features | stray alarms / 100 km | loc. p95 (m) |{extra}"
)


def write(
    inside: Sequence[Outcome],
    folds: Mapping[str, tuple[Sequence[Outcome], Mapping[str, Any], Mapping[str, Any]]],
    model_meta: Mapping[str, Any],
    out_dir: str | Path,
    notes: Sequence[str] = (),
    fold_notes: Mapping[str, str] | None = None,
    train: Table | None = None,
    model: Detector | None = None,
    test: Table | None = None,
) -> Path:
    """Write ``report.md`` and its plots into ``out_dir``: ``inside`` are the shipped model's
    outcomes on the whole test corpus, ``folds`` each fold's (outcomes, calibration scores,
    calibration reached) from :func:`railfbg.detect.heldout.run_folds`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pooled = [o for outs, _, _ in folds.values() for o in outs]
    lines = ["# Detector evaluation", "", *notes, ""]
    lines += _goal_table(
        "Goals, on physics held out from training (all folds pooled, white noise)", pooled
    )
    lines += _goal_table(
        "The same goals in distribution (the shipped model, every test pass)", inside
    )
    lines += [
        "",
        "## Held-out folds",
        "",
        "Each fold's model is trained (networks, calibration, operating points) without the "
        "region it is judged on. White noise, all SNRs together.",
        "",
        HEAD.format(what="fold", extra=" Brier (calibrated / raw argmax) |"),
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, (outs, sc, _) in folds.items():
        b = f" {_num(sc.get('brier', math.nan), '.3f')} / {_num(sc.get('brier_raw_argmax', math.nan), '.3f')} |"
        lines.append(_row(name, white(outs), b))
    lines.append(_row("**all folds**", white(pooled), " |"))
    lines.append(_row("in distribution", white(inside), " |"))
    if fold_notes:
        lines += ["", *[f"- {k}: {v}" for k, v in fold_notes.items()]]
    lines += [
        "",
        "## By SNR (held out, pooled)",
        "",
        HEAD.format(what="SNR", extra=""),
        "|" + " --- |" * 7,
    ]
    for snr, outs in by_snr(white(pooled)).items():
        lines.append(_row(_snr(snr), outs))
    sensor = [o for o in pooled if o.variant == "sensor"]
    if sensor:
        lines += [
            "",
            "## Real sensors (held out, pooled): gain +-20 %, coloured noise, spikes",
            "",
            HEAD.format(what="SNR", extra=""),
            "|" + " --- |" * 7,
        ]
        for snr, outs in by_snr(sensor).items():
            lines.append(_row(_snr(snr), outs))
    lines += [
        "",
        "## Alarms per track feature kind (held out, pooled, white noise)",
        "",
        "| feature | passes | alarms | per 1000 |",
        "| --- | --- | --- | --- |",
    ]
    for k in sorted({o.feature_kind for o in pooled if o.feature_kind}):
        on = [o for o in white(pooled) if o.feature_kind == k]
        n = sum(o.feature_alarm for o in on)
        lines.append(f"| {k} | {len(on)} | {n} | {1000 * n / max(len(on), 1):.0f} |")
    lines += ["", "## Breaks by gap and speed (held out, pooled, white noise)", ""]
    lines += _break_grid(white(pooled))
    early = [o for o in white(pooled) if o.truth == "break" and not o.size_m < MIN_GAP_M]
    s = summarise(white(pooled))
    if math.isfinite(s.early_break_recall):
        lines += [
            "",
            "## Early alerts (held out, pooled)",
            "",
            f"Breaks >= 10 mm with an early alert: "
            f"{_pct(sum(o.early_predicted == 'break' for o in early) / max(len(early), 1))}; "
            f"early alarms {_num(s.early_feature_alarms_per_1000, '.0f')} per 1000 features and "
            f"{_num(s.early_plain_alarms_per_100km)} per 100 km of plain track.",
        ]
    cal = model_meta.get("calibration", {})
    if cal:
        lines += [
            "",
            "## The shipped model's operating points",
            "",
            f"Chosen on {cal.get('passes')} calibration passes held back from its networks "
            f"({cal.get('rows')} candidates): the lowest probability thresholds whose alarms "
            "stay within the budget (railfbg.detect.calibrate).",
            "",
            "| network | budget | reached on the calibration passes |",
            "| --- | --- | --- |",
        ]
        for which in ("final", "early"):
            r = cal.get(which)
            if not r:
                continue
            b = r["budget"]
            lines.append(
                f"| {which} | break {b['break_per_1000_features']:g}/1000 features, "
                f"{b['break_per_100km']:g}/100 km; crack {b['crack_per_1000_features']:g}, "
                f"{b['crack_per_100km']:g} | break {r['break_per_1000_features']}/1000, "
                f"{r['break_per_100km']}/100 km; crack {r['crack_per_1000_features']}/1000, "
                f"{r['crack_per_100km']}/100 km ({r['feature_passes']} feature passes, "
                f"{r['plain_km']} km) |"
            )
    if model is not None and test is not None:
        lines += [
            "",
            "## Other operating points (in distribution, white noise, cracks not called)",
            "",
            "The break threshold is one number in the model file; this is what other values "
            "give on the same test passes: the price of recall in alarms.",
            "",
            *tradeoff(model, test),
        ]
    _plots(inside, folds, out)
    if train is not None:
        lines += ["", *feature_section(train, out)]
    lines += [
        "",
        "## Plots",
        "",
        "![break recall against SNR, per fold](recall_snr.png)",
        "",
        "![reliability of the calibrated probabilities on held-out physics](reliability.png)",
        "",
    ]
    md = out / "report.md"
    md.write_text("\n".join(lines) + "\n")
    return md


def feature_names(levels: int, features: int) -> list[str]:
    """Names of feature set 2, 3 or 4's inputs (railfbg.detect.candidates._features_v2)."""
    from railfbg.detect.candidates import ENERGY_WINDOWS, relative_inputs

    names = []
    for what in ("peak/level", "peak g", "energy share", "ring-down", "lag"):
        names += [f"{what} d{j}" for j in range(1, levels + 1)]
    names += ["length", "impacts", "coarse symmetry", "impact interval", "coarse before"]
    if features >= 3:
        for lo, hi in ENERGY_WINDOWS:
            names += [f"map {lo}..{hi} d{j}" for j in range(1, levels + 1)]
    if features == 4:
        drop = set(relative_inputs(levels))
        names = [n for i, n in enumerate(names) if i not in drop]
    return names


def _groups(table: Table) -> dict[str, npt.NDArray[np.bool_]]:
    """Candidate masks: plain track, joints, frogs and switches, wheel flats, cracks, breaks."""
    z = zones(table)
    kind_of_row = np.array([""] * table.run.size, dtype=object)
    for run, rows in zip(table.runs, table.run_rows(), strict=True):
        for item in run["items"]:
            near = (table.position[rows] >= item["start"] - 3) & (
                table.position[rows] <= item["end"] + 3
            )
            kind_of_row[rows[near]] = item["kind"]
    joint = np.isin(kind_of_row, ["bolted_joint", "battered_joint", "dipped_joint"])
    return {
        "plain track": z.zone == 0,
        "joints": (z.zone == 1) & joint,
        "frogs, switches": (z.zone == 1) & np.isin(kind_of_row, ["frog", "switch"]),
        "wheel flats": (z.zone == 1) & (kind_of_row == "wheel_flat"),
        "cracks, squats": table.label == 1,
        "breaks": table.label == 2,
    }


def feature_section(table: Table, out: Path, top: int = 8) -> list[str]:
    """Which feature separates what, measured on a candidate table (the Fisher ratio of two
    groups: the squared difference of their means over the mean of their variances), and
    ``features.png`` with the distributions of the strongest ones."""
    fc = table.meta.get("features", {}).get("candidates", {})
    levels = int(table.meta.get("features", {}).get("levels", 4))
    names = feature_names(levels, int(fc.get("features", 3)))
    if len(names) != table.x.shape[1]:
        return []
    g = _groups(table)
    pairs = [
        ("breaks", "joints"),
        ("breaks", "frogs, switches"),
        ("breaks", "wheel flats"),
        ("breaks", "plain track"),
        ("cracks, squats", "plain track"),
        ("cracks, squats", "joints"),
    ]
    lines = [
        "## Which feature separates what",
        "",
        "Fisher ratio (squared difference of the two groups' means over the mean of their "
        "variances) of each input on the training table's candidates; the strongest three per "
        "pair. Peak g is absolute (model units); the shares and the map are free of the gain.",
        "",
        "| pair | strongest inputs (Fisher ratio) |",
        "| --- | --- |",
    ]
    best: list[int] = []
    for a, b in pairs:
        xa, xb = table.x[g[a]], table.x[g[b]]
        if xa.shape[0] < 2 or xb.shape[0] < 2:
            continue
        f = (xa.mean(0) - xb.mean(0)) ** 2 / (0.5 * (xa.var(0) + xb.var(0)) + 1e-12)
        order = np.argsort(-f)[:3]
        best += [int(i) for i in order]
        lines.append(
            f"| {a} / {b} | " + ", ".join(f"{names[i]} ({f[i]:.2f})" for i in order) + " |"
        )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    show = list(dict.fromkeys(best))[:top]
    fig, axes = plt.subplots(2, (len(show) + 1) // 2, figsize=(3.2 * ((len(show) + 1) // 2), 6))
    for ax, i in zip(np.ravel(axes), show, strict=False):
        lo, hi = np.percentile(table.x[:, i], [1, 99])
        bins = np.linspace(lo, hi + 1e-9, 40)
        for name, m in g.items():
            if m.sum() > 10:
                ax.hist(table.x[m, i], bins=bins, density=True, histtype="step", label=name)
        ax.set_title(names[i], fontsize=9)
    np.ravel(axes)[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "features.png", dpi=100)
    plt.close(fig)
    return [*lines, "", "![distributions of the strongest inputs per group](features.png)", ""]


def tradeoff(
    det: Detector,
    test: Table,
    thresholds: Sequence[float] = (0.9, 0.7, 0.5, 0.4, 0.3, 0.2, 0.1, 0.05, 0.02),
) -> list[str]:
    """What other break operating points would give on ``test`` (white noise): break recall
    against alarms, the break threshold swept with cracks off (table rows)."""
    from railfbg.detect import heldout
    from railfbg.detect.classes import Decision, OperatingPoint

    if det.decision.calibration is None:
        return []
    rows = [
        "| p(break) threshold | breaks >= 10 mm called break | alarms / 1000 features "
        "| stray alarms / 100 km |",
        "| --- | --- | --- | --- |",
    ]
    for t in thresholds:
        d = dataclasses.replace(
            det, decision=Decision(det.decision.calibration, OperatingPoint(t, 1.0))
        )
        outs = white(heldout.outcomes(d, test))
        s = summarise(outs)
        rows.append(
            f"| {t:g} | {_pct(break_recall(outs))} | {_num(s.feature_alarms_per_1000, '.0f')} "
            f"| {_num(s.plain_alarms_per_100km)} |"
        )
    return rows


def _break_grid(outs: Sequence[Outcome]) -> list[str]:
    gaps = [(0.005, 0.010), (0.010, 0.030), (0.030, 0.070), (0.070, 0.151)]
    speeds = [(0, 10), (10, 20), (20, 30), (30, 46)]
    head = "| gap \\ speed (m/s) | " + " | ".join(f"{a}-{b}" for a, b in speeds) + " |"
    rows = [head, "| --- |" + " --- |" * len(speeds)]
    for g0, g1 in gaps:
        cells = []
        for v0, v1 in speeds:
            on = [
                o for o in outs if o.truth == "break" and g0 <= o.size_m < g1 and v0 <= o.speed < v1
            ]
            hit = sum(o.predicted == "break" for o in on)
            cells.append(f"{hit}/{len(on)}" if on else "-")
        rows.append(f"| {1000 * g0:.0f}-{1000 * g1:.0f} mm | " + " | ".join(cells) + " |")
    return rows


def _plots(
    inside: Sequence[Outcome],
    folds: Mapping[str, tuple[Sequence[Outcome], Mapping[str, Any], Mapping[str, Any]]],
    out: Path,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name, outs in [("in distribution", inside), *[(k, v[0]) for k, v in folds.items()]]:
        per = by_snr(white(outs))
        xs = [min(s, 3000.0) for s in per]
        axes[0].plot(xs, [break_recall(v) for v in per.values()], "o-", label=name)
        axes[1].plot(xs, [crack_recall(v, 0.0) for v in per.values()], "o-", label=name)
    for ax, what in zip(axes, ("breaks >= 10 mm called a break", "cracks found"), strict=True):
        ax.set_xscale("log")
        ax.set_xlabel("SNR (power ratio; clean drawn at 3000)")
        ax.set_title(what)
        ax.set_ylim(0, 1.02)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "recall_snr.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for name, (_, sc, _) in folds.items():
        for ax, key in zip(axes, ("reliability_break", "reliability_crack"), strict=True):
            curve = np.array(sc.get(key, []), dtype=np.float64)
            if curve.size:
                ax.plot(curve[:, 0], curve[:, 1], "o-", label=name, ms=3)
    for ax, what in zip(axes, ("p(break)", "p(crack)"), strict=True):
        ax.plot([0, 1], [0, 1], "k--", lw=0.8)
        ax.set_xlabel(f"predicted {what}")
        ax.set_ylabel("observed frequency")
        ax.set_title(f"reliability of {what}, held-out folds")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "reliability.png", dpi=110)
    plt.close(fig)
