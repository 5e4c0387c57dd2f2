"""``railfbg demo``: a simulated trip end to end, every part real and on this machine.

simulated trip (wheel/rail simulator, both rails) -> interrogator forward model -> UDP datagrams
at 1 MS/s on loopback, CAN speed on a python-can virtual bus -> engine (Rust threads) -> detector
on both axle boxes -> alerts through the durable outbox -> zenoh -> a wayside collector (SQLite).
Then truth against detections (class, position error, latency from the datagram that carried
the impact to the alert stored and acknowledged at the wayside) and plots, in the output folder.

A car runs the same line every day: before the trip the demo learns the line's track map from
``history`` earlier runs of it without its defects (railfbg.testbed.history), and the edge
uses that map (``[track_map]``): the joints, the frog and the switch are known and raise no
alarm, the crack and the break are new. ``history=0``: the car meets the line for the first
time. The table is "all ok" when every defect is called what it is and nothing else alarms.

Latency is measured on the wall clock from when that datagram went on the wire, not from its
timestamp: on a loaded machine the simulated interrogator falls behind its own clock (the
simulator cannot keep up), and the trip clock would count that lag as the car's.
"""

from __future__ import annotations

import math
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.alerts.collector import Collector, CollectorConfig
from railfbg.alerts.link import LinkConfig
from railfbg.edge.config import AlertsSection, EdgeConfig, InterrogatorSection, TrackMapSection
from railfbg.edge.engine import FeatureBlock
from railfbg.edge.pipeline import Detection, outcomes
from railfbg.edge.runtime import JsonLog, Runtime
from railfbg.errors import RailfbgError
from railfbg.sim.interrogator import InterrogatorModel
from railfbg.testbed.trip import Trip, TripItem
from railfbg.vehicle.config import VehicleConfig

FloatArray = npt.NDArray[np.float64]
DEFECT_CLASS = {"crack": "crack", "squat": "crack", "break": "break"}
MATCH_M = 3.0


class DemoError(RailfbgError, RuntimeError):
    """The demo could not run (a port, a part that failed to start)."""


def demo_trip(length: float = 2000.0, speed: float = 25.0, seed: int = 7) -> Trip:
    """The demo's track: a crack, a break, bolted joints on both rails, a frog, a switch."""
    f = length / 2000.0
    items = (
        TripItem("bolted_joint", 250.0 * f, "both"),
        TripItem("crack", 480.0 * f, "left", depth=1.5e-3, length=0.02),
        TripItem("frog", 820.0 * f, "left"),
        TripItem("bolted_joint", 1000.0 * f, "both"),
        TripItem("break", 1300.0 * f, "right", gap=0.05),
        TripItem("switch", 1600.0 * f, "right"),
        TripItem("bolted_joint", 1800.0 * f, "both"),
    )
    return Trip(length=length, speed=speed, preset="freight_loaded", items=items, seed=seed)


@dataclass
class Recording:
    """The decimated vertical acceleration and the cascade's details of both sides, for plots."""

    t0_ns: int | None = None
    z: dict[str, list[FloatArray]] = field(default_factory=lambda: {"left": [], "right": []})
    y: dict[str, list[FloatArray]] = field(default_factory=lambda: {"left": [], "right": []})

    def add(self, block: FeatureBlock, columns: dict[str, int]) -> None:
        if self.t0_ns is None:
            self.t0_ns = block.t0_ns
        for side, col in columns.items():
            self.z[side].append(block.acceleration[:, col].copy())
            self.y[side].append(block.details[col].copy())


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def match(truth: list[dict[str, Any]], found: list[Detection]) -> list[dict[str, Any]]:
    """One row per truth item (and per unmatched detection): what was detected there."""
    used: set[int] = set()
    rows = []
    for item in truth:
        sides = ("left", "right") if item["rail"] == "both" else (item["rail"],)
        cands = [
            (i, d)
            for i, d in enumerate(found)
            if d.side in sides
            and item["position_m"] - MATCH_M
            <= d.alert.position.odometer_m
            <= item["end_m"] + MATCH_M
        ]
        used |= {i for i, _ in cands}
        best = max(cands, key=lambda c: c[1].alert.score)[1] if cands else None
        rows.append(
            {
                "item": item["kind"],
                "rail": item["rail"],
                "position_m": item["position_m"],
                "truth": DEFECT_CLASS.get(item["kind"], "none"),
                "detected": best.alert.kind if best else "none",
                "side": best.side if best else "",
                "error_m": best.alert.position.odometer_m - item["position_m"]
                if best
                else math.nan,
                "detection": best,
            }
        )
    for i, d in enumerate(found):
        if i not in used:
            rows.append(
                {
                    "item": "(plain track)",
                    "rail": d.side,
                    "position_m": d.alert.position.odometer_m,
                    "truth": "none",
                    "detected": d.alert.kind,
                    "side": d.side,
                    "error_m": math.nan,
                    "detection": d,
                }
            )
    return rows


def run_demo(
    out: Path,
    *,
    speed: float = 25.0,
    length: float = 2000.0,
    loss: float = 0.0,
    seed: int = 7,
    history: int = 3,
    quiet: bool = False,
) -> int:
    """Run the demo into folder ``out``; returns the exit status (0: the table is all ok:
    every defect found as what it is, nothing else alarmed)."""
    from railfbg.testbed.history import history_speeds, learn_line
    from railfbg.testbed.interrogator_sim import PlayReport, play

    out.mkdir(parents=True, exist_ok=True)
    for stale in ("outbox.sqlite", "wayside.sqlite"):
        for suffix in ("", "-wal", "-shm"):
            (out / (stale + suffix)).unlink(missing_ok=True)
    map_path = out / "trackmap.json"
    map_path.unlink(missing_ok=True)
    say = (lambda *a: None) if quiet else print
    trip = demo_trip(length, speed, seed)
    track_map = None
    if history > 0:
        speeds = history_speeds(history)
        say(
            f"railfbg demo: learning the line from {history} earlier runs without its defects "
            f"(at {', '.join(f'{trip.speed * f:.1f}' for f in speeds)} m/s) ..."
        )
        tm = learn_line(trip, speeds=speeds, seed=seed)
        tm.save(map_path)
        say(f"  track map: {len(tm)} sites on both rails -> {map_path}")
        track_map = TrackMapSection(map_path, fetch=False)
    model = InterrogatorModel(seed=trip.interrogator_seed)
    cal_path = out / "calibration.json"
    model.calibration().save(cal_path)
    port = _free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        collector = Collector(
            CollectorConfig(db_path=out / "wayside.sqlite", link=LinkConfig(listen=[endpoint]))
        )
    except Exception as exc:
        raise DemoError(f"the wayside collector did not start on {endpoint}: {exc}") from exc
    channel = f"railfbg-demo-{os.getpid()}"
    cfg = EdgeConfig(
        fleet="demo",
        vehicle="car-1",
        interrogator=InterrogatorSection(source="udp://127.0.0.1:0", calibration=cal_path),
        alerts=AlertsSection(outbox=out / "outbox.sqlite", link=LinkConfig(connect=[endpoint])),
        vehicle_bus=VehicleConfig(interface="virtual", channel=channel, stale_s=1.0, clock="bus"),
        source_file="demo",
        track_map=track_map,
    )
    log_file = (out / "edge.log").open("w")
    rt = Runtime(cfg, log=JsonLog(log_file))
    acked: dict[str, float] = {}
    sent_at: dict[int, float] = {}  # datagram sequence -> wall time it went out
    rec = Recording()
    report: dict[str, PlayReport] = {}
    failure: list[BaseException] = []
    try:
        rt.start()
        assert rt.engine is not None and rt.publisher is not None
        rt.publisher.on_ack = lambda ids: acked.update({i: time.time() for i in ids})
        addr = rt.engine.info.local_addr
        say(
            f"railfbg demo: {length / 1000:.1f} km at {speed:.1f} m/s "
            f"({trip.duration:.0f} s), {len(trip.items)} items; "
            f"interrogator -> udp://{addr} -> engine -> detector -> zenoh {endpoint}"
        )
        player_stop = threading.Event()

        def player() -> None:
            try:
                report["play"] = play(
                    trip,
                    to=f"udp://{addr}",
                    can=f"virtual:{channel}",
                    loss=loss,
                    model=model,
                    stop=player_stop,
                    truth_out=out / "truth.json",
                    samples_per_datagram=1000,
                    on_datagram=sent_at.__setitem__,
                )
            except BaseException as exc:  # reported after the run
                failure.append(exc)
            finally:
                time.sleep(0.5)  # the last datagrams through the engine
                rt.stop_event.set()

        th = threading.Thread(target=player, name="railfbg-demo-player", daemon=True)
        th.start()
        state: dict[str, Any] = {"next": 0.0, "last": None}
        # On a terminal one status line rewritten twice a second; into a file or a pipe (a CI
        # log) a line of its own every 10 s, at each detection and at the end, not a megabyte
        # of carriage returns.
        tty = sys.stdout.isatty()

        def on_block(block: FeatureBlock, found: list[Detection]) -> None:
            rec.add(block, rt.pipeline.columns)
            now = time.monotonic()
            if quiet:
                return
            if now < state["next"] and not found:
                state["last"] = block
                return
            state["next"], state["last"] = now + (0.5 if tty else 10.0), None
            status(block)

        def status(block: FeatureBlock) -> None:
            eng = rt.engine.counters() if rt.engine else None
            # Where the stream is: its own samples (the block's end), not a wall clock that
            # also counts the simulator's start-up; the trip ends at its length.
            x = (block.first_sample + block.n) / rt.pipeline.fs
            n = sum(sum(s.events.values()) for s in rt.pipeline.stats.values())
            line = (
                f"  t {x:5.1f} s  at {min(x * speed, length):7.1f} m  "
                f"datagrams {eng.datagrams if eng else 0:7d}  gaps {eng.gaps if eng else 0:3d}  "
                f"detections {n:2d}  acked {len(acked):2d}"
            )
            sys.stdout.write("\r" + line if tty else line + "\n")
            sys.stdout.flush()

        run = rt.run(on_block=on_block, drain_s=10.0)
        th.join(timeout=30)
        if state["last"] is not None:
            status(state["last"])  # where the stream ended
        if tty:
            say("")  # end the status line
        if failure:
            raise DemoError(f"the simulated interrogator failed: {failure[0]}")
        time.sleep(0.5)
        stored = collector.store.count()
    finally:
        if rt.engine is not None:
            rt.engine.stop()
        collector.close()
        log_file.close()
    play_report = report.get("play")
    truth: list[dict[str, Any]] = trip.truth(play_report.t0_ns if play_report else 0)["items"]
    rows = match(truth, outcomes(run.detections))
    _print_table(rows, lambda d: _latency(d, acked, sent_at, play_report), say)
    eng = run.engine
    cpu = ((eng.get("cpu_acquire_ns") or 0) + (eng.get("cpu_dsp_ns") or 0)) / 1e9
    signal_s = play_report.samples / play_report.sample_rate_hz if play_report else 0.0
    say(
        f"wayside: {stored} alerts stored, {len(acked)} acknowledged; outbox left "
        f"{run.outbox_depth}; engine CPU {100 * cpu / max(signal_s, 1e-9):.0f} % of one core"
    )
    if play_report:
        say(
            f"interrogator: {play_report.datagrams} datagrams, {play_report.lost} lost, "
            f"{play_report.samples / 1e6:.1f} M samples; engine gaps {eng.get('gaps')}, "
            f"malformed {sum((eng.get('malformed') or {}).values())}"
        )
    plots = _plots(rec, rows, trip, out, rt.pipeline.fs)
    say(f"plots: {', '.join(str(p) for p in plots)}")
    wrong = [r for r in rows if r["truth"] != r["detected"]]
    say("table: all ok" if not wrong else f"table: {len(wrong)} of {len(rows)} rows not ok")
    return 0 if not wrong else 1


def _latency(d: Detection, acked: dict[str, float], sent_at: dict[int, float], play: Any) -> float:
    """Seconds from the datagram that carried the impact going out to the first alert about it
    (the early one when it was sent) acknowledged by the wayside; NaN when either is unknown."""
    first = d.early or d.alert
    if play is None or first.id not in acked:
        return math.nan
    sample = round((d.t_s * 1e9 - play.t0_ns) * play.sample_rate_hz / 1e9)
    sent = sent_at.get(sample // play.samples_per_datagram)
    return math.nan if sent is None else acked[first.id] - sent


def _print_table(
    rows: list[dict[str, Any]], latency: Callable[[Detection], float], say: Any
) -> None:
    say(
        f"  {'item':15} {'rail':6} {'at (m)':>8} {'truth':6} {'detected':9} {'side':6} "
        f"{'error (m)':>9} {'latency (s)':>11}"
    )
    for r in rows:
        d: Detection | None = r["detection"]
        lat = latency(d) if d is not None else math.nan
        err = "" if math.isnan(r["error_m"]) else f"{r['error_m']:+.2f}"
        lat_s = "" if math.isnan(lat) else f"{lat:.3f}" + ("e" if d and d.early else " ")
        ok = r["truth"] == r["detected"]
        mark = "ok" if ok else ("MISSED" if r["detected"] == "none" else "WRONG")
        say(
            f"  {r['item']:15} {r['rail']:6} {r['position_m']:8.1f} {r['truth']:6} "
            f"{r['detected']:9} {r['side']:6} {err:>9} {lat_s:>11}  {mark}"
        )
    say(
        "  latency: the datagram carrying the impact sent to the first alert about it "
        "acknowledged by the wayside; e = an early alert (20 ms after the impact; its "
        "conclusion followed)"
    )


def _plots(
    rec: Recording, rows: list[dict[str, Any]], trip: Trip, out: Path, fs: float
) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rec.z["left"]:
        return []
    paths = []
    fig, axes = plt.subplots(4, 1, figsize=(13, 10), sharex=True)
    for k, side in enumerate(("left", "right")):
        z = np.concatenate(rec.z[side])
        y = np.concatenate(rec.y[side], axis=1)
        x = np.arange(z.size) / fs * trip.speed
        axes[2 * k].plot(x, z, lw=0.5)
        axes[2 * k].set_ylabel(f"{side} z (m/s^2)")
        # Each scale in units of its own median magnitude, stacked: what stands out of the
        # running noise is what the candidate stage sees.
        for j in range(y.shape[0]):
            a = np.abs(y[j])
            u = np.minimum(a / (10.0 * np.median(a) + 1e-12), 1.0)
            axes[2 * k + 1].plot(x, u + j, lw=0.5, label=f"scale {j + 1}")
        axes[2 * k + 1].set_ylabel(f"{side} |d_j| / 10 median")
        axes[2 * k + 1].set_yticks(range(y.shape[0]))
        axes[2 * k + 1].legend(fontsize=7, loc="upper right")
    for r in rows:
        for ax in axes:
            if r["truth"] != "none" or r["item"] != "(plain track)":
                ax.axvline(r["position_m"], color="0.7", lw=0.8, ls=":")
        d: Detection | None = r["detection"]
        if d is not None:
            k = 0 if d.side == "left" else 2
            color = "red" if d.alert.kind == "break" else "orange"
            axes[k].axvline(d.alert.position.odometer_m, color=color, lw=1.2)
            axes[k].text(d.alert.position.odometer_m, axes[k].get_ylim()[1] * 0.9, d.alert.kind,
                         color=color, fontsize=8)  # fmt: skip
    axes[0].set_title("railfbg demo: vertical axle-box acceleration and its db3 scales; "
                      "dotted: truth, solid: detections")  # fmt: skip
    axes[-1].set_xlabel("position along the trip (m)")
    fig.tight_layout()
    p = out / "trip.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    paths.append(p)
    # A close look at each defect.
    defects = [r for r in rows if r["truth"] != "none"]
    if defects:
        fig, axes2 = plt.subplots(len(defects), 1, figsize=(10, 3 * len(defects)), squeeze=False)
        for ax, r in zip(axes2[:, 0], defects, strict=True):
            side = r["rail"] if r["rail"] != "both" else "left"
            z = np.concatenate(rec.z[side])
            x = np.arange(z.size) / fs * trip.speed
            on = (x > r["position_m"] - 10) & (x < r["position_m"] + 10)
            ax.plot(x[on], z[on], lw=0.7)
            ax.axvline(r["position_m"], color="0.5", ls=":")
            d2: Detection | None = r["detection"]
            if d2 is not None:
                ax.axvline(d2.alert.position.odometer_m, color="red", lw=1.2)
            ax.set_title(f"{r['item']} on the {side} rail at {r['position_m']:.0f} m: "
                         f"detected {r['detected']}")  # fmt: skip
            ax.set_ylabel("z (m/s^2)")
        axes2[-1, 0].set_xlabel("position (m)")
        fig.tight_layout()
        p = out / "defects.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths
