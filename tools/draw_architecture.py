#!/usr/bin/env python3
"""Draw docs/architecture.png: the floors of railfbg and what flows between them.

    .venv/bin/python tools/draw_architecture.py [OUT.png]

The picture is drawn from the tables below (boxes per floor, arrows for data), so that a change
of the house is one edit here and a rerun; docs/architecture.md explains it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

ROOT = Path(__file__).resolve().parent.parent

# Floors, bottom to top: (title, colour, boxes as (key, label, x, width)).
FLOORS: list[tuple[str, str, list[tuple[str, str, float, float]]]] = [
    (
        "Rust crates: the hot path (crates/)",
        "#f3d9c4",
        [
            ("ingest_rs", "ingest\nframes, captures,\ncounts -> m/s^2", 0.5, 2.3),
            ("ring", "ring\nSPSC u16", 3.1, 1.5),
            ("decimate", "decimate\n1 MS/s -> 1 kHz", 4.9, 2.0),
            ("wavelet", "wavelet\ndb3 cascade", 7.2, 1.9),
            (
                "engine",
                "engine\nacquisition + DSP threads\nChain: convert, decimate,\nx input_scale, cascade",
                9.4,
                3.4,
            ),
        ],
    ),
    (
        "Bindings (crates/py -> railfbg._core): converts only; one error mapping",
        "#e6e6e6",
        [
            (
                "core",
                "railfbg._core  (Engine, Chain, Decimator, WaveletCascade, Converter, ...)",
                0.5,
                12.3,
            )
        ],
    ),
    (
        "On the car (railfbg run): imports nothing above this floor",
        "#cfe3f5",
        [
            ("ingest_py", "ingest", 0.5, 1.2),
            ("dsp", "dsp", 1.9, 1.0),
            ("vehicle", "vehicle\nCAN speed,\nodometry", 3.1, 1.5),
            ("edge", "edge\nengine, pipeline,\nruntime, config", 4.9, 2.3),
            ("detect", "detect\nback end: candidates,\nnetworks, events", 7.5, 2.3),
            ("alerts_car", "alerts\noutbox, publisher", 10.1, 2.7),
        ],
    ),
    (
        "Wayside (railfbg collect, railfbg dashboard)",
        "#d5ecd4",
        [
            ("collector", "alerts\ncollector, store,\nhistory rules, sites", 9.6, 1.9),
            ("dashboard", "dashboard\nweb page,\nJSON API", 11.7, 1.3),
        ],
    ),
    (
        "Offline and the bench: never imported by the car",
        "#f5e6b8",
        [
            ("testbed", "testbed\ntrips, simulated\ninterrogator, demo", 0.5, 2.6),
            ("sim", "sim\nwheel/rail simulator,\ninterrogator model", 3.4, 2.6),
            ("train", "detect (offline)\nfront end, corpus,\ntraining, evaluation", 6.3, 2.7),
        ],
    ),
]

# Data flows: (from, to, label).
FLOWS: list[tuple[str, str, str]] = [
    ("ingest_rs", "ring", ""),
    ("ring", "decimate", ""),
    ("decimate", "wavelet", ""),
    ("wavelet", "engine", ""),
    ("engine", "core", "feature blocks"),
    ("core", "edge", ""),
    ("edge", "detect", "accel x scale, details"),
    ("vehicle", "edge", ""),
    ("detect", "alerts_car", "events -> alerts"),
    ("alerts_car", "collector", "zenoh"),
    ("collector", "dashboard", "SQLite"),
    ("sim", "testbed", ""),
    ("testbed", "edge", "UDP datagrams, CAN frames"),
    ("sim", "train", "labelled passes"),
    ("train", "detect", "model .npz"),
]

ROW_H = 1.5
GAP = 0.55


def main(out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(14, 10.5))
    centres: dict[str, tuple[float, float, float, float]] = {}
    y = 0.2
    for title, colour, boxes in FLOORS:
        ax.add_patch(
            FancyBboxPatch(
                (0.2, y - 0.4),
                12.9,
                ROW_H + 0.8,
                boxstyle="round,pad=0.02",
                fc=colour,
                ec="none",
                alpha=0.55,
                zorder=0,
            )
        )
        ax.text(0.35, y + ROW_H + 0.22, title, fontsize=10, weight="bold", va="center")
        for key, label, x, w in boxes:
            ax.add_patch(
                FancyBboxPatch(
                    (x, y),
                    w,
                    ROW_H - 0.25,
                    boxstyle="round,pad=0.03",
                    fc="white",
                    ec="0.3",
                    lw=1.0,
                    zorder=2,
                )
            )
            ax.text(
                x + w / 2,
                y + (ROW_H - 0.25) / 2,
                label,
                ha="center",
                va="center",
                fontsize=8.5,
                zorder=3,
            )
            centres[key] = (x, y, w, ROW_H - 0.25)
        y += ROW_H + GAP + 0.6
    for a, b, label in FLOWS:
        xa, ya, wa, ha = centres[a]
        xb, yb, wb, hb = centres[b]
        if abs(ya - yb) < 1e-6:  # same floor: side to side
            start = (xa + wa, ya + ha / 2) if xa < xb else (xa, ya + ha / 2)
            end = (xb, yb + hb / 2) if xa < xb else (xb + wb, yb + hb / 2)
        else:
            up = yb > ya
            ca = min(max(xb + wb / 2, xa + 0.2), xa + wa - 0.2)
            cb = min(max(xa + wa / 2, xb + 0.2), xb + wb - 0.2)
            start = (ca, ya + ha if up else ya)
            end = (cb, yb if up else yb + hb)
        ax.add_patch(
            FancyArrowPatch(
                start, end, arrowstyle="-|>", mutation_scale=12, lw=1.3, color="#1f4e79", zorder=4
            )
        )
        if label:
            mx, my = (start[0] + end[0]) / 2, (start[1] + end[1]) / 2
            if abs(ya - yb) < 1e-6:  # under the boxes, where the floor has room
                ax.text(
                    mx,
                    ya - 0.2,
                    label,
                    fontsize=7.5,
                    color="#1f4e79",
                    ha="center",
                    va="center",
                    zorder=5,
                )
            else:
                ax.text(
                    mx + 0.08,
                    my,
                    label,
                    fontsize=7.5,
                    color="#1f4e79",
                    zorder=5,
                    bbox=dict(fc="white", ec="none", alpha=0.8, pad=0.5),
                )
    ax.text(
        mx + 0.08,
        my,
        label,
        fontsize=7.5,
        color="#1f4e79",
        zorder=5,
        bbox=dict(fc="white", ec="none", alpha=0.8, pad=0.5),
    )
    ax.text(
        0.3,
        y + 0.05,
        "railfbg: the floors and what flows between them (arrows: data; "
        "imports go down or sideways, never up: tests/test_architecture.py)",
        fontsize=11,
    )
    ax.set_xlim(0, 13.3)
    ax.set_ylim(0, y + 0.4)
    ax.axis("off")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "docs" / "architecture.png"
    print(main(target))
