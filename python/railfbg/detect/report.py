"""The evaluation report: Markdown tables and PNG plots of every detector's outcomes."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from railfbg.detect.evaluate import CLASSES, Outcome, Summary, summarise

GOALS = (
    "rail-break recall >= 99.5 %",
    "crack recall >= 95 % at SNR >= 10",
    "<= 1 false alarm per 1000 joints/frogs/switches",
    "localisation <= 1 m at the 95th percentile",
)


def _pct(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{100 * v:.1f} %"


def _num(v: float, fmt: str = ".2f") -> str:
    return "n/a" if not math.isfinite(v) else format(v, fmt)


def by_snr(outcomes: Sequence[Outcome]) -> dict[float, Summary]:
    snrs = sorted({o.snr for o in outcomes}, reverse=True)
    return {s: summarise([o for o in outcomes if o.snr == s]) for s in snrs}


def goals(outcomes: Sequence[Outcome]) -> list[tuple[str, str, bool]]:
    """(goal, reached, met) for the headline goals."""
    every = summarise(outcomes)
    high = summarise([o for o in outcomes if o.snr >= 10])
    return [
        (GOALS[0], _pct(every.recall["break"]), every.recall["break"] >= 0.995),
        (GOALS[1], _pct(high.recall["crack"]), high.recall["crack"] >= 0.95),
        (GOALS[2], _num(every.feature_alarms_per_1000, ".0f"), every.feature_alarms_per_1000 <= 1),
        (GOALS[3], _num(every.loc_p95_m) + " m", every.loc_p95_m <= 1.0),
    ]


def write(
    results: Mapping[str, Sequence[Outcome]],
    out_dir: str | Path,
    title: str = "Detector evaluation",
    notes: Sequence[str] = (),
) -> Path:
    """Write ``report.md`` and its PNGs into ``out_dir``; returns the Markdown path. The first
    detector in ``results`` is the one under test, the others are compared with it."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = list(results)
    main = names[0]
    lines = [f"# {title}", ""]
    lines += [*list(notes), ""] if notes else []
    first = results[main]
    n_pass = len({o.pass_index for o in first})
    lines += [
        f"{n_pass} test passes x {len({o.snr for o in first})} SNRs = {len(first)} runs per "
        "detector.",
        "",
        f"## Goals ({main})",
        "",
        "| goal | reached | met |",
        "| --- | --- | --- |",
    ]
    lines += [f"| {g} | {r} | {'yes' if m else 'no'} |" for g, r, m in goals(first)]
    lines += ["", "## Per SNR", ""]
    lines += [
        "| detector | SNR | break recall | crack recall | break precision | crack precision "
        "| false alarms / 1000 features | false alarms / 100 km plain | loc. p95 (m) "
        "| latency p99 (s) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name in names:
        for snr, s in by_snr(results[name]).items():
            lines.append(
                f"| {name} | {snr:g} | {_pct(s.recall['break'])} | {_pct(s.recall['crack'])} "
                f"| {_pct(s.precision['break'])} | {_pct(s.precision['crack'])} "
                f"| {_num(s.feature_alarms_per_1000, '.0f')} "
                f"| {_num(s.plain_alarms_per_100km, '.0f')} | {_num(s.loc_p95_m)} "
                f"| {_num(s.latency_p99_s, '.3f')} |"
            )
    early_by_snr = by_snr(first)
    if any(math.isfinite(s.early_break_recall) for s in early_by_snr.values()):
        lines += [
            "",
            f"## Early alerts ({main})",
            "",
            "The early events alone: what the edge sends 20 ms after an impact, before the "
            "candidate closes (each is concluded later: confirmed, reclassified or withdrawn).",
            "",
            "| SNR | breaks with an early alert | early alarms / 1000 features "
            "| early alarms / 100 km plain | early latency p99 (s) |",
            "| --- | --- | --- | --- | --- |",
        ]
        for snr, s in early_by_snr.items():
            lines.append(
                f"| {snr:g} | {_pct(s.early_break_recall)} "
                f"| {_num(s.early_feature_alarms_per_1000, '.0f')} "
                f"| {_num(s.early_plain_alarms_per_100km, '.0f')} "
                f"| {_num(s.early_latency_p99_s, '.3f')} |"
            )
    lines += ["", f"## Confusion ({main}, all SNRs; rows truth, columns detected)", ""]
    conf = summarise(first).confusion
    lines += ["| | " + " | ".join(CLASSES) + " |", "| --- |" + " --- |" * len(CLASSES)]
    lines += [
        f"| {c} | " + " | ".join(str(v) for v in row) + " |"
        for c, row in zip(CLASSES, conf, strict=False)
    ]
    lines += ["", f"## False alarms per feature kind ({main}, all SNRs)", ""]
    kinds = sorted({o.feature_kind for o in first if o.feature_kind})
    lines += ["| feature | passes | alarms |", "| --- | --- | --- |"]
    for k in kinds:
        on = [o for o in first if o.feature_kind == k]
        lines.append(f"| {k} | {len(on)} | {sum(o.feature_alarm for o in on)} |")
    s_all = summarise(first)
    lines += ["", f"Plain track covered: {s_all.plain_km:.1f} km (all SNRs together).", ""]
    _plots(results, out)
    lines += [
        "## Plots",
        "",
        "![recall against SNR](recall_snr.png)",
        "",
        "![detection rate against defect size](recall_size.png)",
        "",
        "![false alarms against SNR](false_alarms.png)",
        "",
    ]
    md = out / "report.md"
    md.write_text("\n".join(lines) + "\n")
    return md


def _plots(results: Mapping[str, Sequence[Outcome]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for name, outs in results.items():
        table = by_snr(outs)
        snrs = list(table)
        for ax, cls in zip(axes, ("break", "crack"), strict=True):
            ax.plot(snrs, [table[s].recall[cls] for s in snrs], "o-", label=name)
            ax.set_title(f"{cls} recall")
            ax.set_xscale("log")
            ax.set_xlabel("SNR (power ratio)")
    axes[0].set_ylabel("recall (detected, right class)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "recall_snr.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    bins = {"break": np.linspace(0.0, 0.15, 7), "crack": np.linspace(0.0, 2.0e-3, 6)}
    for name, outs in results.items():
        for ax, cls in zip(axes, ("break", "crack"), strict=True):
            on = [o for o in outs if o.truth == cls and o.snr >= 10]
            size = np.array([o.size_m for o in on])
            hit = np.array([o.predicted != "none" for o in on])
            edges = bins[cls]
            mids, rate = [], []
            for lo, hi in itertools.pairwise(edges):
                sel = (size >= lo) & (size < hi)
                if sel.any():
                    mids.append(1e3 * (lo + hi) / 2)
                    rate.append(hit[sel].mean())
            ax.plot(mids, rate, "o-", label=name)
            ax.set_title(f"{cls}: detected (any class), SNR >= 10")
            ax.set_xlabel("gap (mm)" if cls == "break" else "depth (mm)")
    axes[0].set_ylabel("detection rate")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "recall_size.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, outs in results.items():
        table = by_snr(outs)
        snrs = list(table)
        ax.plot(snrs, [table[s].feature_alarms_per_1000 for s in snrs], "o-", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("SNR (power ratio)")
    ax.set_ylabel("false alarms per 1000 track features")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "false_alarms.png", dpi=110)
    plt.close(fig)
