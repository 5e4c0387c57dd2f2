#!/usr/bin/env python3
"""Vehicle-bus decode speed, one core, against cantools alone in the same run.

Figures (one JSON line each, see tools/bench), in thousands of frames per second:
- VehicleCodec.decode on the configured frames (CCVS1, VDHR, TCO1 in their bus proportions)
  vs cantools ``Database.decode_message`` on the same frames (every signal, scaled, choices);
- Odometer.feed on a whole bus (those plus unrelated EEC1 engine frames: decode, plausibility,
  odometry) vs cantools decoding the same stream (a dict lookup skipping unknown identifiers);
- read_log of a candump .log file vs python-can's LogReader iterating the file alone.

A saturated 1 Mbit/s bus carries about 7 k frames/s of 29-bit 8-byte frames; the goal is ten
times that on one core. BENCH_VEHICLE_SECONDS sets the simulated run length (default 600 s).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import can
import cantools
from benchrow import best_rate, row

from railfbg.vehicle import DEFAULT_DBC, Odometer, VehicleCodec, read_log
from railfbg.vehicle.sample import Profile, sample_run, write_log

SECONDS = float(os.environ.get("BENCH_VEHICLE_SECONDS", "600"))
GOAL = ">= 70 k frames/s (10x a saturated 1 Mbit/s bus)"


def main() -> int:
    cruise_s = max(1.0, SECONDS - 80.0)
    frames = sample_run(Profile(cruise_s=cruise_s), damaged_every=0)
    ours = [m for m in frames if m.arbitration_id != 0x0CF00400]
    db = cantools.database.load_file(str(DEFAULT_DBC))
    codec = VehicleCodec()
    pairs = [(m.arbitration_id, bytes(m.data)) for m in ours]

    def decode_ours() -> None:
        for m in ours:
            codec.decode(m)

    def decode_cantools() -> None:
        for aid, data in pairs:
            db.decode_message(aid, data)

    rate = best_rate(len(ours), decode_ours)
    base = best_rate(len(ours), decode_cantools, repeat=3)
    row("vehicle decode CCVS1/VDHR/TCO1", rate, "k frames/s", "cantools decode_message", base, GOAL)

    known = {m.frame_id for m in db.messages}
    everything = [(m.arbitration_id, bytes(m.data)) for m in frames]

    def feed() -> None:
        odo = Odometer(codec=codec)
        for m in frames:
            odo.feed(m)

    def cantools_stream() -> None:
        for aid, data in everything:
            if aid in known:
                db.decode_message(aid, data)

    rate = best_rate(len(frames), feed)
    base = best_rate(len(frames), cantools_stream, repeat=3)
    row("vehicle odometer feed (whole bus)", rate, "k frames/s", "cantools decode", base, GOAL)

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.log"
        write_log(str(path), frames)

        def reader_only() -> None:
            for _ in can.LogReader(str(path)):
                pass

        rate = best_rate(len(frames), lambda: read_log(path), repeat=3)
        base = best_rate(len(frames), reader_only, repeat=3)
        row("vehicle read_log candump .log", rate, "k frames/s", "python-can LogReader", base, "")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
